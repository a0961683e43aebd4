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

from sequences.runner import execute, prepare_new, prepare_resume

from .helpers import (
    SimulatedKill,
    check_complete,
    log_events,
    measurement_moves,
    robot_moves,
    transaction_hook,
)

SEED = 1
FIELDS = {"calibrate": 6, "acquire": 16}  # the demo's


def _phase_moves(run_dir: Path, event: str, phase: str) -> int:
    return sum(d.get("phase") == phase for d in log_events(run_dir, event))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """The demo without interruption: its transactions per phase and its moves."""
    run_dir = tmp_path_factory.mktemp("ref") / "run"
    count: Counter[str] = Counter()
    with pytest.MonkeyPatch.context() as mp:
        transaction_hook(mp, count=count)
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
        transaction_hook(mp, phase=phase, nth=nth, after_commit=after_commit)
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


def test_stored_tries_are_reused_only_when_they_are_the_fields_loop(tmp_path: Path) -> None:
    """An edited store (a try of other angles, a gap, a try after the loop stopped, a
    verification before it stopped, a step the phase never makes) is refused naming the step,
    not taken for measurements never made."""
    from types import SimpleNamespace

    import numpy as np

    from drivers.errors import ConfigurationError
    from sequences.phases import steps
    from sequences.phases.calibrate import _stored_tries
    from sequences.phases.context import PhaseRef

    ctx: Any = SimpleNamespace(store=SimpleNamespace(run_dir=tmp_path))
    phase = PhaseRef("calibrate", "calibrate", 1, {}, None)
    f = np.radians([0.0, 0.0, 30.0, 180.0])
    tol, big, small = 1e-4, [1e-3, 0.0, 0.0], [1e-5, 0.0, 0.0]
    nxt = {"r_corr": np.eye(3).tolist(), "t_corr": [0.0, 0.0, 0.0]}

    def tri(err: list[float], angles: Any = f, then: Any = nxt) -> dict[str, Any]:
        return {"row": {"field_rad": list(angles), "error_s0_rad": err}, "next": then}

    ok = {("try", "0/0"): tri(big), ("try", "0/1"): tri(small, then=None)}
    assert [t["row"]["error_s0_rad"] for t in _stored_tries(ctx, phase, ok, 0, f, tol, 3)] \
        == [big, small]
    bad = {
        "another field's angles": {("try", "0/0"): tri(big, angles=f + 0.1)},
        "a gap": {("try", "0/0"): tri(big), ("try", "0/2"): tri(big)},
        "after the loop stopped": {**ok, ("try", "0/2"): tri(big)},
        "a verification too early": {("try", "0/0"): tri(big), ("verify", "0"): {}},
        "no correction to go on": {("try", "0/0"): tri(big, then=None)},
    }
    for why, done in bad.items():
        with pytest.raises(ConfigurationError, match=r"steps\.calibrate\.") as exc:
            _stored_tries(ctx, phase, done, 0, f, tol, 3)
        assert "run.sqlite" in str(exc.value), why
    with pytest.raises(ConfigurationError, match="not a measurement this phase makes"):
        steps.refuse_unknown(ctx, phase, {("try", "9/0"): {}}, [("try", "0/0")])
