"""Fixtures of the reliability tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from sequences import runner

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]):  # type: ignore[no-untyped-def]
    """Run ``bsdf-bench ARGS`` in-process; returns (exit code, stdout, stderr). A usage error
    (argparse's SystemExit) is its exit code."""
    from bsdf_instrument.cli.main import main

    def run(*args: object) -> tuple[int, str, str]:
        capsys.readouterr()
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:
            rc = int(exc.code or 0)
        out, err = capsys.readouterr()
        return rc, out, err

    return run


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished demo run on the twin (seed 1), once per session (per xdist worker): the tests
    only read it; copy it to change it."""
    from bsdf_instrument.cli.main import main

    out = tmp_path_factory.mktemp("finished") / "run"
    assert main(["run", "demo", "--out", str(out), "--quiet", "--seed", "1"]) == 0
    return out


@pytest.fixture(scope="session")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A calibrate-only run on the twin (config 1, seed 1): a table within the bound, once per
    session; the tests only read or lend it (copy it to change it)."""
    out = tmp_path_factory.mktemp("cal") / "cal1"
    outcome = runner.execute(runner.prepare_new("calibrate-only", None, out, seed=1),
                             console=None)
    assert outcome.state == "finished"
    return out


@pytest.fixture(scope="session")
def warm(tmp_path_factory: pytest.TempPathFactory):  # type: ignore[no-untyped-def]
    """A warm interpreter that forks the tests' child processes, one per session (per xdist
    worker), one child at a time (see :mod:`.warm`)."""
    import os

    from .warm import Warm, child_env

    if not hasattr(os, "fork"):
        pytest.skip("needs os.fork")
    server = Warm(tmp_path_factory.mktemp("warm"), REPO, child_env(REPO))
    yield server
    server.close()


@pytest.fixture
def killed_run(warm):  # type: ignore[no-untyped-def]
    """``make(run_dir)``: a demo run (seed 4) SIGKILLed just after the 6th store transaction of
    its acquire phase, a few points in: its latest data is in run.sqlite-wal. Returns the
    points it stored."""
    import signal

    from sequences.soak import run_child

    from .helpers import db_points

    def make(run_dir: Path) -> int:
        rc = run_child(run_dir, "demo", None, 4, {}, 6, "after_commit", kill_phase="acquire",
                       launch=warm.soak_child)
        assert rc == -signal.SIGKILL
        assert (run_dir / "run.sqlite-wal").exists()
        stored = db_points(run_dir)[0]
        assert 0 < stored < 16  # the demo's 16 fields
        return stored

    return make
