"""Resume at field granularity in every phase: the demo interrupted in characterise, calibrate or
acquire (in-process, at a chosen store transaction of that phase: inside it before its COMMIT,
or just after it, then nothing more runs — no safing, no close, as after a SIGKILL) and resumed
in-process: nothing lost or duplicated, and the resume re-measures at most what was in progress
— total robot moves ≤ what the stored measurements stand for + the reference run's other moves
+ 2 per interruption. The SIGKILL version on full-bsdf is ``test_resume_soak.py`` (``-m soak``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from bsdf_instrument import store as store_mod
from sequences.runner import execute, prepare_new, prepare_resume

from .helpers import check_complete, log_events, measurement_moves, robot_moves

SEED = 1
FIELDS = {"calibrate": 6, "acquire": 16}  # the demo's


class SimulatedKill(BaseException):
    """Not an Exception: the sequencer does not catch it, so nothing runs after it (no safing,
    no status, the store left open), as when the process is killed."""


def _phase_now() -> str | None:
    return structlog.contextvars.get_contextvars().get("phase")


def _hook(mp: pytest.MonkeyPatch, *, count: Counter[str] | None = None, phase: str = "",
          nth: int = 0, after_commit: bool = False) -> None:
    """Count the store transactions of each phase into ``count``, or die at the ``nth`` of
    ``phase`` (rolled back, or just after its COMMIT)."""
    original = store_mod._Transaction.__exit__
    seen = {"n": 0}

    def exit_hook(self: Any, exc_type: Any, exc: Any, tb: Any) -> None:
        now = _phase_now()
        if exc_type is None and count is not None and now is not None:
            count[now] += 1
        if exc_type is None and now == phase and nth:
            seen["n"] += 1
            if seen["n"] == nth:
                if after_commit:
                    original(self, None, None, None)
                else:  # the transaction dies with the process: rolled back
                    original(self, SimulatedKill, SimulatedKill(), None)
                raise SimulatedKill(f"{phase} transaction {nth}")
        original(self, exc_type, exc, tb)

    mp.setattr(store_mod._Transaction, "__exit__", exit_hook)


def _phase_moves(run_dir: Path, event: str, phase: str) -> int:
    return sum(d.get("phase") == phase for d in log_events(run_dir, event))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The demo without interruption: its transactions per phase and its moves."""
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    count: Counter[str] = Counter()
    with pytest.MonkeyPatch.context() as mp:
        _hook(mp, count=count)
        assert execute(prepare_new("demo", None, run_dir, seed=SEED), console=None).state \
            == "finished"
    moves = robot_moves(run_dir)
    yield {"transactions": count, "moves": moves,
           "other_moves": moves - measurement_moves(run_dir),
           "characterise_stage": _phase_moves(run_dir, "stage_move", "characterise")}


@pytest.mark.parametrize(("phase", "share", "after_commit"), [
    ("characterise", 0.5, False), ("calibrate", 0.6, True), ("acquire", 0.4, False)])
def test_interrupted_phase_resumes_at_the_next_measurement(
        tmp_path: Path, reference: dict[str, Any], phase: str, share: float,
        after_commit: bool) -> None:
    run_dir = tmp_path / "run"
    nth = max(2, int(share * reference["transactions"][phase]))
    prepared = prepare_new("demo", None, run_dir, seed=SEED)
    with pytest.MonkeyPatch.context() as mp:
        _hook(mp, phase=phase, nth=nth, after_commit=after_commit)
        with pytest.raises(SimulatedKill):
            execute(prepared, console=None)
    try:
        assert execute(prepare_resume(run_dir), console=None).state == "finished"
    finally:
        prepared.store._conn.close()  # the killed process's connection
    check_complete(run_dir, FIELDS)
    assert not log_events(run_dir, "step_already_stored")  # nothing measured twice into it
    resumed = {"characterise": "characterisation_resumed", "calibrate": "calibration_resumed",
               "acquire": "acquisition_plan"}[phase]
    assert log_events(run_dir, resumed)[-1].get("stored", 1) > 0
    # at most the measurement in progress and one repositioning move more than the moves the
    # stored measurements stand for and the reference run's other moves (home, park)
    total = robot_moves(run_dir)
    assert total <= reference["other_moves"] + measurement_moves(run_dir) + 2, (
        total, reference)
    # characterise moves the robot once: its stage moves show it continued at the next angle
    assert _phase_moves(run_dir, "stage_move", "characterise") \
        <= reference["characterise_stage"] + 2
