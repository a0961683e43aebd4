"""The bluesky extra's tests: skipped, saying why, where it is not installed."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("event_model", reason="the bluesky extra is not installed (event-model): "
                                          "pip install '.[bluesky]'")


@pytest.fixture(scope="session")
def twin_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo on the twin, its documents published live to RUN_DIR/documents.jsonl."""
    from bsdf_instrument.cli.main import main

    run = tmp_path_factory.mktemp("facility") / "run"
    assert main(["run", "demo", "--out", str(run), "--seed", "3", "--quiet",
                 "--publish", "jsonl"]) == 0
    return run
