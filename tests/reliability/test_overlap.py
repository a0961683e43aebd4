"""Robot and stage moving together (acquire): only where the keep-out of both moving together is
verified clear, from the verified start; a fault in either move stops both."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import structlog

from bsdf_instrument.config import load_bench
from bsdf_instrument.dryrun import nominal_characterisation
from bsdf_instrument.limits import overlap_clearance, sweep_clearance
from bsdf_instrument.planning import plan_fields
from drivers.clock import ManualClock
from drivers.errors import MotionError, ProtectiveStop
from drivers.registry import DriverContext, create
from sequences.phases.common import MotionGuard, move_robot, move_stage, move_together
from sequences.phases.context import RunContext
from sim.resources import bench_path
from sim.twin.physics import Twin

FIELDS = np.radians([[0, 0, 30, 180], [20, 0, 40, 180], [20, 0, 60, 180], [30, 0, 30, 180]])


class _Spy:
    """Counts ``stop`` calls on an instrument, passing everything through."""

    def __init__(self, inst: Any) -> None:
        self.inst, self.stops = inst, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inst, name)

    def stop(self) -> None:
        self.stops += 1
        self.inst.stop()


def _setup() -> tuple[RunContext, MotionGuard, Any, Twin]:
    bench = load_bench(bench_path("csl-config1"))
    twin = Twin.from_profile(bench_path("csl-config1"), clock=ManualClock())
    inst = {}
    for role in ("robot", "stage"):
        i = create(role, "sim", name=f"sim-{role}", address=f"twin://{role}",
                   context=DriverContext(twin=twin, clock=twin.clock))
        i.connect()
        inst[role] = _Spy(i)
    inst["robot"].power_on()
    ctx = RunContext(bench, None, None, inst, twin.clock, None, structlog.get_logger(),
                     lambda: None, None)
    guard = MotionGuard(bench.safety_limits, bench.geometry, arm=bench.arm)
    ctx.guard = guard  # type: ignore[attr-defined]
    plan = plan_fields(nominal_characterisation(bench.geometry), FIELDS)
    move_robot(ctx, *plan.pose(0))
    move_stage(ctx, float(plan.beta[0]))
    guard.verify_plan(ctx, plan.flange_rotation_s1[1:], plan.flange_translation_s1[1:],
                      plan.beta[1:])
    return ctx, guard, plan, twin


def test_verified_moves_overlap_and_take_the_slower_move_only() -> None:
    ctx, guard, plan, twin = _setup()
    assert guard.plan is not None and guard.plan.overlap is not None
    assert guard.plan.overlap.all()  # nominal moves on csl-config1 are clear together
    ctx2, _guard2, _, twin2 = _setup()
    t0, t1 = twin.clock.monotonic(), twin2.clock.monotonic()
    got = move_together(ctx, *plan.pose(1), float(plan.beta[1]), planned=0)
    assert got == pytest.approx(plan.beta[1])
    together = twin.clock.monotonic() - t0
    move_robot(ctx2, *plan.pose(1), planned=0)
    robot_only = twin2.clock.monotonic() - t1
    move_stage(ctx2, float(plan.beta[1]), planned=0)
    both = twin2.clock.monotonic() - t1
    assert together == pytest.approx(max(robot_only, both - robot_only))
    assert together < both
    np.testing.assert_allclose(twin.flange_cmd.origin, twin2.flange_cmd.origin)
    assert guard.flange is not None and guard.beta == plan.beta[1]


def test_not_the_verified_start_moves_nothing() -> None:
    ctx, _guard, plan, twin = _setup()
    t0 = twin.clock.monotonic()
    # command 1 starts from pose 1, but the arm holds pose 0: in sequence, nothing moved here
    assert move_together(ctx, *plan.pose(2), float(plan.beta[2]), planned=1) is None
    assert twin.clock.monotonic() == t0


def test_a_protective_stop_in_the_robot_move_stops_the_stage_too() -> None:
    ctx, guard, plan, _twin = _setup()
    robot, stage = ctx.instrument("robot"), ctx.instrument("stage")
    robot.inst.inject("protective_stop")
    with pytest.raises(ProtectiveStop):
        move_together(ctx, *plan.pose(1), float(plan.beta[1]), planned=0)
    assert robot.stops == 1 and stage.stops == 1
    assert stage.is_moving() is False
    assert guard.flange is None and guard.beta is None  # the next move gets the full check


def test_a_stage_fault_stops_the_robot_move_too() -> None:
    ctx, guard, plan, twin = _setup()
    robot, stage = ctx.instrument("robot"), ctx.instrument("stage")
    start = twin.flange_cmd.origin.copy()
    stage.inst.inject("following_error")
    with pytest.raises(MotionError, match="following error"):
        move_together(ctx, *plan.pose(1), float(plan.beta[1]), planned=0)
    assert robot.stops == 1 and stage.stops == 1
    assert robot.is_moving() is False
    np.testing.assert_array_equal(twin.flange_cmd.origin, start)  # the twin's arm stayed
    assert guard.flange is None and guard.beta is None


def test_overlap_clearance_covers_the_path_with_the_whole_sweep() -> None:
    """A lower bound of the clearance of every pose on the straight move against the whole
    sweep: never above the sweep's clearance at the move's middle pose or its ends."""
    bench = load_bench(bench_path("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    plan = plan_fields(char, FIELDS)
    R, t, b = plan.flange_rotation_s1, plan.flange_translation_s1, plan.beta
    c = overlap_clearance(bench.safety_limits, char, R[:-1], t[:-1], R[1:], t[1:], b[:-1], b[1:])
    from scipy.spatial.transform import Rotation, Slerp

    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    for k in range(len(c)):
        for s in (0.0, 0.5, 1.0):
            Rs = Slerp([0, 1], Rotation.from_matrix(R[k:k + 2]))([s]).as_matrix()[0]
            ts = (1 - s) * t[k] + s * t[k + 1]
            R2 = R1 @ Rs
            fo = o1 + R1 @ ts
            held = sweep_clearance(bench.safety_limits, char, R2 @ char.tool.rotation,
                                   fo + R2 @ char.tool.origin, fo, b[k], b[k + 1])
            assert c[k] <= held[0] + 1e-12
    assert np.all(np.isfinite(c))
    bad = overlap_clearance(bench.safety_limits, char, R[:1], t[:1] * np.nan, R[1:2], t[1:2],
                            b[:1], b[1:2])
    assert bad[0] == -np.inf


class _Records:
    """A phase logger that keeps (event, items) of every call."""

    def __init__(self) -> None:
        self.records: list[tuple[str, dict[str, Any]]] = []

    def debug(self, event: str, **items: Any) -> None:
        self.records.append((event, items))

    info = warning = error = debug


def test_moving_together_is_one_robot_move_record_with_the_stage_target() -> None:
    """The log counts moves before they are made: a move of both is one ``robot_move`` record
    that names the stage's target (one log line per point, not two)."""
    ctx, _guard, plan, _twin = _setup()
    ctx.log = _Records()  # type: ignore[assignment]
    move_together(ctx, *plan.pose(1), float(plan.beta[1]), planned=0)
    moves = [(e, i) for e, i in ctx.log.records if e in ("robot_move", "stage_move")]
    assert moves == [("robot_move", {"joint_move": False, "overlapped": True,
                                     "beta_deg": pytest.approx(np.degrees(plan.beta[1]))})]
