"""The bench time model: profile physics, units, monotonicity, and sequence sums."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import AlphaTable
from bsdf_instrument.frames import Frame
from bsdf_instrument.planning import Characterisation, plan_fields
from bsdf_instrument.timing import (
    BenchTimeModel,
    point_time,
    point_times,
    robot_move_time,
    rotation_angle_between,
    sequence_time,
    stage_move_time,
    trapezoid_time,
)

MODEL = BenchTimeModel()
DEG = math.pi / 180
I3 = np.eye(3)
ZERO = np.zeros(3)


def characterisation() -> Characterisation:
    """An exact bench: detector turning about +Z of S0, V_incident = −X, α(β) = β."""
    betas = np.radians(np.arange(5.0, 176.0, 5.0))
    obs = np.stack([-np.cos(betas), -np.sin(betas), np.zeros_like(betas)], axis=-1)
    incident = np.array([-1.0, 0.0, 0.0])
    table = AlphaTable.from_vectors(betas, incident, obs)
    rz = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    return Characterisation(
        Frame(I3, np.array([3.0, 0.0, 0.0]), "S0", "T"),
        Frame(rz, np.array([0.0, 1.0, -0.8]), "S1", "S0"),
        Frame(I3, np.array([0.0, 0.0, 0.2]), "S3", "S2"),
        ZERO, np.array([0.0, 0.0, 1.0]), incident, table,
    )


def test_triangular_and_trapezoidal_profiles_cover_the_distance() -> None:
    v, a = 0.3, 0.6
    reach = v * v / a
    short, long_ = 0.5 * reach, 4.0 * reach
    t_short = float(trapezoid_time(short, v, a))
    t_long = float(trapezoid_time(long_, v, a))
    # triangular: accelerate for T/2 then decelerate → d = a (T/2)²
    assert a * (t_short / 2) ** 2 == pytest.approx(short)
    # trapezoidal: ramps of v/a at each end, cruise in between → d = v (T − v/a)
    assert v * (t_long - v / a) == pytest.approx(long_)
    # the two branches meet at the reach distance
    eps = 1e-9
    assert float(trapezoid_time(reach - eps, v, a)) == pytest.approx(
        float(trapezoid_time(reach + eps, v, a)), abs=1e-6)
    assert float(trapezoid_time(0.0, v, a)) == 0.0


@given(st.floats(0, 10), st.floats(0, 10))
def test_profile_time_is_monotonic_in_distance(d1: float, d2: float) -> None:
    lo, hi = sorted((d1, d2))
    assert trapezoid_time(lo, 0.25, 0.5) <= trapezoid_time(hi, 0.25, 0.5)


def test_rotation_angle_matches_scipy_including_tiny_and_near_pi() -> None:
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(6, 3))
    angles = np.array([1e-10, 1e-6, 0.3, 2.0, np.pi - 1e-6, np.pi - 1e-3])
    rv = axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None]
    Ra = Rotation.random(6, random_state=4).as_matrix()
    Rb = Ra @ Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(rotation_angle_between(Ra, Rb), angles, rtol=1e-6, atol=1e-12)


def test_robot_move_is_the_slower_profile_plus_settle_and_zero_without_motion() -> None:
    R90 = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    rot = trapezoid_time(np.pi / 2, MODEL.robot_angular_speed_rad_s,
                         MODEL.robot_angular_accel_rad_s2)
    lin = trapezoid_time(0.01, MODEL.robot_linear_speed_m_s, MODEL.robot_linear_accel_m_s2)
    got = robot_move_time(I3, ZERO, R90, np.array([0.01, 0, 0]), MODEL)
    assert float(got) == pytest.approx(max(rot, lin) + MODEL.robot_settle_s)
    assert float(robot_move_time(R90, ZERO, R90, ZERO, MODEL)) == 0.0
    # a long translation with a small rotation is limited by the translation
    far = robot_move_time(I3, ZERO, R90, np.array([3.0, 0, 0]), MODEL)
    assert float(far) == pytest.approx(
        float(trapezoid_time(3.0, MODEL.robot_linear_speed_m_s, MODEL.robot_linear_accel_m_s2))
        + MODEL.robot_settle_s)


def test_robot_move_time_is_vectorised_symmetric_and_monotonic_in_angle() -> None:
    angles = np.linspace(0.0, np.pi * 0.99, 50)
    R = Rotation.from_rotvec(np.outer(angles, [1.0, 2.0, -0.5]) / np.sqrt(5.25)).as_matrix()
    t = np.zeros((50, 3))
    fwd = robot_move_time(np.broadcast_to(I3, R.shape), t, R, t, MODEL)
    back = robot_move_time(R, t, np.broadcast_to(I3, R.shape), t, MODEL)
    assert fwd.shape == (50,)
    np.testing.assert_allclose(fwd, back)
    assert fwd[0] == 0.0 and np.all(np.diff(fwd[1:]) > 0)


def test_stage_move_time_units_and_monotonicity() -> None:
    faster = BenchTimeModel(stage_speed_rad_s=MODEL.stage_speed_rad_s * 2)
    betas = np.radians(np.linspace(0, 170, 40))
    t = stage_move_time(0.0, betas, MODEL)
    assert t[0] == 0.0 and np.all(np.diff(t[1:]) > 0)
    np.testing.assert_allclose(stage_move_time(betas, 0.0, MODEL), t)
    quick = stage_move_time(0.0, betas[1:], faster)
    assert np.all(quick <= t[1:]) and quick[-1] < t[-1]  # short moves never reach the speed
    # degrees are not radians: a 90° move at 20°/s takes seconds, not minutes
    assert 4.0 < float(stage_move_time(0.0, np.pi / 2, MODEL)) < 6.0


def test_point_time_runs_moves_concurrently_and_adds_readings() -> None:
    m = BenchTimeModel(radiometer_samples=10, radiometer_nplc=2.0, line_frequency_hz=60.0,
                       radiometer_overhead_s=0.05, tracker_measure_s=1.5,
                       track_after_robot_move=True)
    assert m.read_s == pytest.approx(10 * 2.0 / 60.0 + 0.05)
    robot, stage, moved = np.array([3.0, 0.0]), np.array([1.0, 2.0]), np.array([True, False])
    np.testing.assert_allclose(point_time(robot, stage, moved, m),
                               [3.0 + m.read_s + 1.5, 2.0 + m.read_s])
    untracked = BenchTimeModel(radiometer_samples=10, radiometer_nplc=2.0, line_frequency_hz=60.0,
                               radiometer_overhead_s=0.05, tracker_measure_s=1.5)
    np.testing.assert_allclose(point_time(robot, stage, moved, untracked),
                               [3.0 + m.read_s, 2.0 + m.read_s])


def test_invalid_parameters_are_refused_by_name() -> None:
    with pytest.raises(ValueError, match="stage_speed_rad_s"):
        BenchTimeModel(stage_speed_rad_s=0.0)
    with pytest.raises(ValueError, match="robot_settle_s"):
        BenchTimeModel(robot_settle_s=-1.0)
    with pytest.raises(ValueError, match="radiometer_samples"):
        BenchTimeModel(radiometer_samples=0)


def test_sequence_time_sums_point_times_and_counts_one_tracker_per_robot_move() -> None:
    model = BenchTimeModel(track_after_robot_move=True)
    char = characterisation()
    # normal incidence, one φs: one sample pose, β = θs sweeps on the stage alone
    ts = np.radians([20.0, 40.0, 60.0, 30.0])
    f = np.stack([np.zeros(4), np.zeros(4), ts, np.full(4, np.pi)], axis=-1)
    plan = plan_fields(char, f)
    pts = point_times(plan, np.arange(4), model)
    assert sequence_time(plan, None, model) == pytest.approx(pts.sum())
    stage = stage_move_time(plan.beta[:-1], plan.beta[1:], model)
    expect = 4 * model.read_s + model.tracker_measure_s + stage.sum()
    assert sequence_time(plan, None, model) == pytest.approx(expect)
    # a second φs needs a robot move, its settling and a tracker measurement
    f2 = np.vstack([f, [[0.0, 0.0, ts[-1], np.pi / 2]]])
    plan2 = plan_fields(char, f2)
    extra = sequence_time(plan2, None, model) - sequence_time(plan, None, model)
    assert extra >= model.robot_settle_s + model.tracker_measure_s + model.read_s
    with pytest.raises(ValueError, match="1-D"):
        point_times(plan, np.zeros((2, 2), dtype=int), model)


def test_move_time_overlaps_only_where_allowed() -> None:
    from bsdf_instrument.timing import move_time

    robot, stage = np.array([2.0, 1.0, 3.0]), np.array([1.5, 2.5, 0.0])
    np.testing.assert_allclose(move_time(robot, stage, BenchTimeModel()), [2.0, 2.5, 3.0])
    np.testing.assert_allclose(move_time(robot, stage, BenchTimeModel(overlap_moves=False)),
                               [3.5, 3.5, 3.0])
    np.testing.assert_allclose(move_time(robot, stage, BenchTimeModel(), [True, False, True]),
                               [2.0, 3.5, 3.0])
    np.testing.assert_allclose(
        move_time(robot, stage, BenchTimeModel(overlap_moves=False), [True, True, True]),
        [3.5, 3.5, 3.0])
