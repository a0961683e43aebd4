"""With the bench's arm the time model and the ordering time robot moves in joint space: the
slowest joint's trapezoid at its speed and the named acceleration, joints on the arm's branch."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike

from bsdf_instrument.alignment import field_alpha
from bsdf_instrument.config import load_bench
from bsdf_instrument.dryrun import nominal_characterisation
from bsdf_instrument.kinematics import forward
from bsdf_instrument.ordering import order_fields
from bsdf_instrument.planning import plan_fields
from bsdf_instrument.timing import (
    BenchTimeModel,
    arm_joints,
    follow_joints,
    joint_move_time,
    point_times,
    robot_move_time,
    sequence_time,
)
from sim.resources import packaged_bench

BENCH = load_bench(packaged_bench("csl-config1"))
ARM = BENCH.arm
MODEL = BenchTimeModel(arm=ARM)
FLAT = BenchTimeModel()
CHAR = nominal_characterisation(BENCH.geometry)


def _grid(theta_i: list[float], theta_s: list[float], phi_s: ArrayLike) -> np.ndarray:
    """Product-order fields (rad) whose α lies inside the characterised α(β) range."""
    m = np.meshgrid(theta_i, [0.0], theta_s, phi_s, indexing="ij")
    f = np.radians(np.stack([x.reshape(-1) for x in m], axis=-1))
    a = CHAR.alpha_table.alpha
    al = field_alpha(*f.T)
    return f[(al > a.min() + 1e-3) & (al < a.max() - 1e-3)]


def test_a_move_lasts_as_long_as_its_slowest_joint() -> None:
    v = np.minimum(MODEL.robot_joint_speed_rad_s, ARM.model.max_speed_rad_s)
    a = MODEL.robot_joint_accel_rad_s2
    # a long move of joint 1 (capped at 60°/s; its own maximum is 120°/s): cruise
    dq = np.array([math.radians(90), 0.01, 0, 0, 0, 0])
    assert float(joint_move_time(dq, MODEL)) == pytest.approx(dq[0] / v[0] + v[0] / a)
    # a short one: triangular, 2·√(d/a)
    small = np.array([0, 0, 0, 0, 0, math.radians(2)])
    assert float(joint_move_time(small, MODEL)) == pytest.approx(2 * math.sqrt(small[5] / a))
    # a UR10e's base joint is slower than its wrist: the same angle takes longer on joint 1
    fast = dataclasses.replace(MODEL, robot_joint_speed_rad_s=10.0, robot_joint_accel_rad_s2=100.0)
    one = np.array([1.0, 0, 0, 0, 0, 0])
    six = np.array([0, 0, 0, 0, 0, 1.0])
    assert float(joint_move_time(one, fast)) > float(joint_move_time(six, fast))


def test_the_joints_are_the_controllers_on_the_arms_branch() -> None:
    plan = plan_fields(CHAR, _grid([0, 30, 60], [10, 50], [0, 90, 180]))
    q = arm_joints(MODEL, plan.flange_rotation_s1, plan.flange_translation_s1)
    R, t = ARM.from_base(*forward(ARM.model, q))
    np.testing.assert_allclose(R, plan.flange_rotation_s1, atol=1e-9)
    np.testing.assert_allclose(t, plan.flange_translation_s1, atol=1e-9)
    far = arm_joints(MODEL, np.eye(3), np.array([5.0, 0.0, 0.0]))
    assert np.all(np.isnan(far))  # out of reach: no joints (the time falls back to Cartesian)
    assert float(robot_move_time(np.eye(3), np.zeros(3), np.eye(3), [5.0, 0, 0], MODEL)) == \
        pytest.approx(float(robot_move_time(np.eye(3), np.zeros(3), np.eye(3), [5.0, 0, 0],
                                            FLAT)))


def test_robot_moves_in_a_sequence_are_joint_space_times() -> None:
    plan = plan_fields(CHAR, _grid([0, 40], [20, 60], [0, 120, 240]))
    q = follow_joints(arm_joints(MODEL, plan.flange_rotation_s1, plan.flange_translation_s1),
                      MODEL)
    robot = joint_move_time(np.diff(q, axis=0), MODEL) + MODEL.robot_settle_s
    stage = np.abs(np.diff(plan.beta))
    from bsdf_instrument.timing import stage_move_time
    expected = np.maximum(robot, stage_move_time(plan.beta[:-1], plan.beta[1:], MODEL))
    got = point_times(plan, np.arange(len(plan)), MODEL)
    np.testing.assert_allclose(got[1:], expected + MODEL.read_s, rtol=1e-12)
    assert stage.size and not np.allclose(got, point_times(plan, np.arange(len(plan)), FLAT))


def test_follow_joints_unwinds_at_a_limit_like_the_twins_arm() -> None:
    """Joint 6 winding past its +360° limit is stepped back a turn (the long way), as the
    twin's arm does (kinematics.on_branch)."""
    q = np.zeros((5, 6))
    q[:, 5] = np.radians([0, 170, 340, 150, 320])  # each step +170° the short way round
    path = follow_joints(q, MODEL)
    np.testing.assert_allclose(np.degrees(np.diff(path[:3, 5])), 170.0)
    assert path[3, 5] == pytest.approx(np.radians(150))  # 510° is beyond +360°: a turn back
    assert path[4, 5] == pytest.approx(np.radians(320))
    start = np.array([0, 0, 0, 0, 0, np.radians(300)])
    q1 = np.zeros((1, 6))
    q1[0, 5] = np.radians(100)  # nearest copy 460° is outside: 100°, 200° back
    assert follow_joints(q1, MODEL, start)[0, 5] == pytest.approx(np.radians(100))
    q1[0, 5] = np.radians(-20)  # nearest copy 340° is inside
    assert follow_joints(q1, MODEL, start)[0, 5] == pytest.approx(np.radians(340))


def test_the_ordering_optimises_the_arms_time() -> None:
    f = _grid([0, 20, 40, 60], [0, 20, 40, 60, 75], np.arange(0, 360, 45))
    f = f[np.random.default_rng(2).permutation(len(f))]
    plan = plan_fields(CHAR, f)
    order = order_fields(plan, MODEL)
    assert sorted(order.tolist()) == list(range(len(plan)))
    naive, ordered = sequence_time(plan, None, MODEL), sequence_time(plan, order, MODEL)
    assert ordered < 0.8 * naive


# --- the ordering keeps the joints on their copies nearest home (no unwinding) -----------------
def _unwinding_s(plan, order, start) -> float:  # type: ignore[no-untyped-def]
    """Seconds the executed path (joints following the moves) takes beyond its moves each timed
    from the poses' joints nearest home: a joint wound up to its limit unwinding."""
    from bsdf_instrument.timing import robot_path_times, robot_time_between

    R = np.concatenate([start[0][None], plan.flange_rotation_s1[order]])
    t = np.concatenate([start[1][None], plan.flange_translation_s1[order]])
    q = arm_joints(MODEL, R, t)
    alone = robot_time_between(MODEL, R[:-1], t[:-1], R[1:], t[1:], q[:-1], q[1:])
    return float(np.sum(robot_path_times(R, t, MODEL) - alone))


@pytest.mark.parametrize(("theta_i", "theta_s", "step"), [
    ([20, 40, 60], [20, 50], 10), ([10, 30, 50], [15, 35, 55, 75], 20)])
def test_the_ordered_tour_does_not_wind_a_joint_to_its_limit(
        theta_i: list[float], theta_s: list[float], step: float) -> None:
    """Rings of φs from the park: a tour taking the short way round at every move winds wrist 3
    a turn or more and has to unwind it (~6 s); charged from the joints nearest home, it does
    not."""
    from sequences.preflight import park_pose

    park = park_pose(BENCH)
    start = (park.rotation, park.origin, 0.0)
    plan = plan_fields(CHAR, _grid(theta_i, theta_s, np.arange(0, 360, step)))
    order = order_fields(plan, MODEL, start=start)
    assert _unwinding_s(plan, order, start) == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(-0.99 * math.pi, 0.99 * math.pi), min_size=12, max_size=12))
def test_the_ordering_charges_joint_travel_between_the_copies_nearest_home(v: list[float]) -> None:
    """Where no joint turns more than half a turn the charge is the time model's move time;
    beyond, the travel between the two copies (the long way), never less."""
    from bsdf_instrument.ordering import _robot_time_unwound
    from bsdf_instrument.timing import robot_time_between

    qa, qb = np.array(v[:6]), np.array(v[6:])
    R, t = np.eye(3), np.zeros(3)
    t2 = np.array([0.01, 0.0, 0.0])  # a robot move (settling paid)
    short = robot_time_between(MODEL, R, t, R, t2, qa, qb)
    charged = _robot_time_unwound(MODEL, R, t, R, t2, qa, qb)
    if np.all(np.abs(qb - qa) <= math.pi):
        assert charged == short
    else:
        assert charged >= short
        assert charged == pytest.approx(joint_move_time(qb - qa, MODEL) + MODEL.robot_settle_s)
