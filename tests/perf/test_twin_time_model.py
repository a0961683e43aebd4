"""The twin's durations come from the project's one time model, built from its named parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsdf_instrument.timing import robot_time_for, stage_move_time
from drivers.errors import ConfigurationError
from sim.twin import timing as twin_timing
from sim.twin.params import TwinParams

P = TwinParams().with_overrides({"robot.angular_speed_deg_s": 12.0, "robot.settle_s": 0.7,
                                 "detector.speed_deg_s": 8.0, "detector.settle_s": 0.3,
                                 "radiometer.overhead_s": 0.02, "tracker.measure_time_s": 1.2})


def test_parameters_map_onto_the_bench_time_model() -> None:
    m = twin_timing.time_model(P, samples=7, nplc=2.0, track_after_robot_move=True, smrs=4)
    assert math.isclose(m.robot_angular_speed_rad_s, math.radians(12.0))
    assert m.robot_linear_speed_m_s == P.robot.linear_speed_m_s and m.robot_settle_s == 0.7
    assert math.isclose(m.stage_speed_rad_s, math.radians(8.0)) and m.stage_settle_s == 0.3
    # the twin pays its overhead per sample: n·(NPLC/f + overhead)
    assert math.isclose(m.read_s, 7 * (2.0 / P.radiometer.line_frequency_hz + 0.02))
    assert m.tracker_measure_s == 4 * 1.2 and m.track_after_robot_move


def test_back_end_helpers_are_the_model() -> None:
    m = twin_timing.time_model(P)
    angle, dist = np.radians([0.0, 1.0, 40.0]), np.array([0.0, 0.3, 0.01])
    np.testing.assert_allclose(twin_timing.robot_move_s(P.robot, angle, dist),
                               robot_time_for(angle, dist, m))
    assert twin_timing.robot_move_s(P.robot, 0.0, 0.0) == 0.0  # a null move costs nothing
    d = np.radians([-30.0, 0.0, 2.0])
    np.testing.assert_allclose(twin_timing.stage_move_s(P.detector, d),
                               stage_move_time(0.0, d, m))
    assert math.isclose(twin_timing.radiometer_read_s(P.radiometer, 5, 1.0),
                        twin_timing.time_model(P, samples=5, nplc=1.0).read_s)
    # longer moves take longer; a slower robot is slower
    slow = P.with_overrides({"robot.angular_speed_deg_s": 6.0})
    assert twin_timing.robot_move_s(slow.robot, 0.5, 0.0) > twin_timing.robot_move_s(
        P.robot, 0.5, 0.0) > twin_timing.robot_move_s(P.robot, 0.1, 0.0)


def test_a_zero_speed_is_refused_with_its_name() -> None:
    """Refused where the parameter is set (its range), before any time is computed from it."""
    with pytest.raises(ConfigurationError, match=r"detector\.speed_deg_s"):
        TwinParams().with_overrides({"detector.speed_deg_s": 0.0})


def test_one_move_in_python_floats_is_the_vectorised_model_bit_for_bit() -> None:
    """A move's floats take the scalar path: the same times to the bit as the arrays (both
    sides of the trapezoid's reach, null moves, the thresholds)."""
    rng = np.random.default_rng(8)
    m = twin_timing.time_model(P)
    angle = np.concatenate([rng.uniform(0, 3, 300), np.geomspace(1e-12, 1e-2, 60), [0.0, 1e-9]])
    dist = np.concatenate([rng.uniform(0, 1, 300), np.geomspace(1e-12, 1e-2, 60), [0.0, 1e-9]])
    rng.shuffle(dist)
    beta = np.concatenate([rng.uniform(-3, 3, 300), np.geomspace(1e-12, 1e-1, 60), [0.0, -1e-9]])
    vec_r = robot_time_for(angle, dist, m)
    vec_s = stage_move_time(0.0, beta, m)
    for k in range(len(angle)):
        got = twin_timing.robot_move_s(P.robot, float(angle[k]), float(dist[k]))
        assert type(got) is float and got == vec_r[k]
        got = twin_timing.stage_move_s(P.detector, float(beta[k]))
        assert type(got) is float and got == vec_s[k]
