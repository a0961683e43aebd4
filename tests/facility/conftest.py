"""The bluesky extra's tests (documents, Tiled, devices, plans): each module skips, saying
why, where it is not installed
(``pytest.importorskip`` at its top); nothing here imports the extra."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest


class Arrivals:
    """A sink noting, for each document, how many points the store held when it arrived."""

    def __init__(self) -> None:
        self.store: Any = None
        self.seen: list[tuple[str, dict[str, Any], int]] = []

    def __call__(self, name: str, doc: dict[str, Any]) -> None:
        self.seen.append((name, doc, len(self.store.points("acquire"))))


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Arrivals]:
    """The demo on the twin as ``run --publish jsonl`` makes it (RUN_DIR/documents.jsonl),
    with an :class:`Arrivals` sink beside the file."""
    from bsdf_instrument.facility.publish import attach, open_sinks
    from sequences.runner import execute, prepare_new

    run = tmp_path_factory.mktemp("facility") / "run"
    arrivals = Arrivals()
    sinks = open_sinks(["jsonl"])
    prepared = prepare_new("demo", None, run, 3)
    arrivals.store = prepared.store
    pub = attach(prepared, [*sinks, arrivals])
    try:
        assert execute(prepared, console=None).state == "finished"
    finally:
        pub.close()
    return run, arrivals


@pytest.fixture(scope="session")
def twin_run(live: tuple[Path, Arrivals]) -> Path:
    return live[0]


@pytest.fixture(scope="module")
def RE():  # type: ignore[no-untyped-def]
    from bluesky import RunEngine

    engine = RunEngine({}, call_returns_result=True)
    yield engine
    if engine.state != "idle":
        engine.halt()
