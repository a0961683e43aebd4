"""The twin arm's one-move path in Python floats (``ArmErrorModel.actual_one``) is the vectorised
formulation (``reached`` + the non-repeatable error) to rounding, with the same draws."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bsdf_instrument import so3
from bsdf_instrument.kinematics import forward, frames_one, joint_frames
from sim.twin.arm import ArmErrorModel, _gravity_torques_1, gravity_torques
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles

JOINTS = st.lists(st.floats(-2 * np.pi, 2 * np.pi), min_size=6, max_size=6).map(np.array)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0])


@pytest.fixture(scope="module")
def tilted(twin: Twin) -> ArmErrorModel:
    """The twin's arm on a base turned and moved in S1 (the bench's is only moved), with a
    payload off the flange axis: every term of the one-move path is exercised."""
    arm = twin.arm
    assert arm is not None
    setup = dataclasses.replace(
        arm.setup, base_in_s1_rotation=so3.rotvec_to_matrix([0.3, -0.2, 1.1]),
        base_in_s1_origin=np.array([0.7, -0.25, 0.3]), payload_kg=3.0,
        payload_cog_m=np.array([0.03, -0.02, 0.08]))
    return dataclasses.replace(arm, setup=setup)


def _reference(arm: ArmErrorModel, q: np.ndarray, rng: np.random.Generator | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """The vectorised formulation of one move (as ``actual`` computed it before the scalar
    path): ``reached`` of a batch of one, then the stacked exponential of the draws."""
    R, t = arm.reached(q[None])
    if rng is None:
        return R[0], t[0]
    w = rng.normal(scale=arm.repeat_rot_rad, size=(1, 3))
    d = rng.normal(scale=arm.repeat_pos_m, size=(1, 3))
    return (so3.quat_to_matrix(so3.rotvec_to_quat(w)) @ R)[0], (t + d)[0]


@settings(max_examples=200, deadline=None)
@given(q=JOINTS, seed=st.integers(0, 2**32 - 1))
def test_one_move_is_the_vectorised_formulation(twin: Twin, tilted: ArmErrorModel,
                                                q: np.ndarray, seed: int) -> None:
    for arm in (twin.arm, tilted):
        assert arm is not None
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        R, t = arm.actual_one(q, r1)
        R_ref, t_ref = _reference(arm, q, r2)
        np.testing.assert_allclose(R, R_ref, rtol=0, atol=2e-15)
        np.testing.assert_allclose(t, t_ref, rtol=0, atol=2e-15)
        assert r1.random() == r2.random()  # the same draws, no more
        R0, t0 = arm.actual_one(q, None)
        R0_ref, t0_ref = _reference(arm, q, None)
        np.testing.assert_allclose(R0, R0_ref, rtol=0, atol=2e-15)
        np.testing.assert_allclose(t0, t0_ref, rtol=0, atol=2e-15)
        Rb, tb = arm.actual(q[None], np.random.default_rng(seed))  # a batch of one dispatches
        np.testing.assert_array_equal(Rb[0], R)
        np.testing.assert_array_equal(tb[0], t)


@settings(max_examples=200, deadline=None)
@given(q=JOINTS)
def test_scalar_frames_and_torques_are_the_vectorised_ones(tilted: ArmErrorModel,
                                                           q: np.ndarray) -> None:
    """The chain's frames are ``joint_frames`` (its last one ``forward``, bit for bit: the same
    steps), the torques ``gravity_torques``, on the perturbed arm (every twist non-zero)."""
    arm, setup = tilted, tilted.setup
    for model in (setup.model, arm.true_model):
        frames = frames_one(model, q.tolist())
        F = joint_frames(model, q)
        for i, (X, Y, Z, o) in enumerate(frames):
            np.testing.assert_allclose(np.column_stack([X, Y, Z]), F[i + 1, :3, :3],
                                       rtol=0, atol=1e-15)
            np.testing.assert_allclose(o, F[i + 1, :3, 3], rtol=0, atol=1e-15)
        R, p = forward(model, q)
        X, Y, Z, o = frames[-1]
        np.testing.assert_array_equal(np.column_stack([X, Y, Z]), R)
        np.testing.assert_array_equal(o, p)
    nominal, _, weights, coms, _, _, _ = arm._one
    tau = _gravity_torques_1(nominal, q.tolist(), weights, coms)
    ref = gravity_torques(setup.model, q[None], arm.masses, arm.coms, setup.payload_kg,
                          setup.payload_cog_m)[0]
    np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
