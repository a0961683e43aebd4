"""The twin robot's per-move timing in Python floats is the time model's vectorised functions:
``robot_joint_move_s`` is ``joint_move_time`` + settle bit for bit, ``rotation_angle_1`` is
``rotation_angle_between`` to rounding (also near 0 and π)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bsdf_instrument import so3
from bsdf_instrument.timing import joint_move_time, rotation_angle_between
from sim.twin import timing as twin_timing
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles

STEPS = st.lists(st.floats(-4 * np.pi, 4 * np.pi), min_size=6, max_size=6).map(np.array)
ROTVEC = st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3).map(np.array)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0])


@settings(max_examples=300, deadline=None)
@given(dq=STEPS, scale=st.sampled_from([1.0, 0.37, 2.5]),
       tiny=st.sampled_from([1.0, 1e-3, 1e-9]))
def test_joint_move_time_of_one_step_is_the_vectorised_one(twin: Twin, dq: np.ndarray,
                                                           scale: float, tiny: float) -> None:
    p, arm = twin.params.robot, twin.arm_setup
    assert arm is not None
    step = dq * tiny  # short steps take the triangular profile
    got = twin_timing.robot_joint_move_s(p, arm, step, True, scale)
    m = twin_timing._joint_profile(p, arm, scale)[0]
    assert m.robot_joint_speed_rad_s == twin_timing._arm_model(p, arm).robot_joint_speed_rad_s \
        * scale
    assert got == float(joint_move_time(step, m)) + m.robot_settle_s
    assert type(got) is float
    assert twin_timing.robot_joint_move_s(p, arm, step, False, scale) == 0.0


def test_a_non_finite_step_takes_the_vectorised_path(twin: Twin) -> None:
    p, arm = twin.params.robot, twin.arm_setup
    assert arm is not None
    step = np.array([0.1, np.nan, 0.0, 0.2, 0.0, 0.0])
    assert math.isnan(twin_timing.robot_joint_move_s(p, arm, step))


@settings(max_examples=300, deadline=None)
@given(a=ROTVEC, b=ROTVEC, near=st.sampled_from([1.0, 1e-7, 1e-12, 0.0]))
def test_angle_of_one_pair_is_the_vectorised_one(a: np.ndarray, b: np.ndarray,
                                                 near: float) -> None:
    Ra = so3.rotvec_to_matrix(a)
    Rb = Ra @ so3.rotvec_to_matrix(b * near)  # near 0: nearly the same rotation
    got = twin_timing.rotation_angle_1(Ra, Rb)
    assert type(got) is float
    assert got == pytest.approx(float(rotation_angle_between(Ra, Rb)), rel=1e-12, abs=1e-15)
    # near π: a half turn about an axis, slightly off
    axis = b / (np.linalg.norm(b) or 1.0)
    Rp = Ra @ so3.rotvec_to_matrix(axis * (math.pi - 1e-9 * near))
    assert twin_timing.rotation_angle_1(Ra, Rp) == pytest.approx(
        float(rotation_angle_between(Ra, Rp)), rel=1e-12, abs=1e-15)
