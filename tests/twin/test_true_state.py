"""The twin's per-reading truth: computed once per (flange pose, β) state with plain math, and
equal to the general (matrix, scipy-free) path and to an independent scipy Rotation reference."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import angles_from_vectors
from bsdf_instrument.frames import Frame
from bsdf_instrument.units import ARCSEC
from sim.twin.optics import scatter_current
from sim.twin.physics import Twin, rotation_matrices
from sim.twin.profile import shipped_profiles


def _twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0], {"sample.model": "lambertian_lobe"})


def _scipy_observation(tw: Twin, beta: float) -> np.ndarray:
    """The block rotation written with scipy, as the twin defined it before."""
    d = tw.params.detector
    b = beta + tw.beta_offset
    w = d.wobble_arcsec * ARCSEC * math.sin(b + math.radians(d.wobble_phase_deg))
    tilt = np.cross(tw.u0_true, tw.axis_true)
    W = Rotation.from_rotvec(w * tilt).as_matrix()
    B = Rotation.from_rotvec(b * tw.axis_true).as_matrix()
    return B @ W @ tw.u0_true


def test_rotation_matrices_match_scipy() -> None:
    rng = np.random.default_rng(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(-4, 4, size=7)
    ref = Rotation.from_rotvec(ang[:, None] * axis).as_matrix()
    assert np.allclose(rotation_matrices(axis, ang), ref, atol=1e-15)


def test_state_truth_matches_the_general_path_and_scipy() -> None:
    tw = _twin()
    for beta in (0.0, 0.4, -1.2, 2.9):
        tw.move_robot(Frame(tw.geometry.home.rotation, tw.geometry.home.origin, "S2", "S1"))
        tw.beta_cmd = beta
        scalar = np.asarray(tw._observation_scalar(beta))
        assert np.allclose(scalar, tw.observation_true(beta), atol=1e-15)
        assert np.allclose(scalar, _scipy_observation(tw, beta), atol=1e-14)
        s3 = tw.s3_in_s0()
        general = angles_from_vectors(s3.rotation.T @ tw.incident_true,
                                      s3.rotation.T @ _scipy_observation(tw, beta))
        assert np.allclose(tw.true_angles(), general, atol=1e-12)
        assert math.isclose(tw.true_bsdf(), float(tw.bsdf(*general)), rel_tol=1e-10)
        expect = float(scatter_current(tw.source_signal(), tw.optics.omega_det_sr, general,
                                       tw.bsdf))
        assert math.isclose(tw.detector_current(), expect, rel_tol=1e-10, abs_tol=1e-30)


def test_the_state_is_computed_once_and_recomputed_after_a_move() -> None:
    tw = _twin()
    first = tw.true_state()
    assert tw.true_state() is first  # same state: cached
    tw.beta_cmd = 0.3
    second = tw.true_state()
    assert second is not first and second.beta_cmd == 0.3
    tw.move_robot(tw.park_pose)
    parked = tw.true_state()
    assert parked is not second and parked.parked and tw.parked
    tw.beta_cmd = 0.0  # parked, looking into the beam: the direct source current
    assert tw.true_state().sees_beam and tw.detector_current() == tw.source_signal()


def test_state_directions_in_python_floats_are_the_matrix_products() -> None:
    """The per-state truth turns the directions into S3 with Python floats (R1ᵀ of the incident
    direction once): the angles of the matrix formulation R3 = R1·R_fl·R_tool to rounding, over
    random flange poses and β."""
    from bsdf_instrument import so3
    from sim.twin.optics import angles_from_unit_vectors

    tw = _twin()
    rng = np.random.default_rng(8)
    home = tw.geometry.home
    for k in range(300):
        w = rng.normal(scale=0.3 if k % 2 else 3.0, size=3)
        fl = Frame(so3.rotvec_to_matrix(w) @ home.rotation, home.origin, "S2", "S1")
        tw.flange_actual, tw.beta_cmd = fl, float(rng.uniform(-3, 3))
        R3t = (tw.s1_true.rotation @ fl.rotation @ tw.tool_true.rotation).T
        ref = angles_from_unit_vectors(R3t @ tw.incident_true,
                                       R3t @ np.array(tw._observation_scalar(tw.beta_cmd)))
        got = tw.true_state().angles
        np.testing.assert_allclose(got[0::2], ref[0::2], rtol=0, atol=1e-13)  # θ
        d_phi = (np.subtract(got[1::2], ref[1::2]) + math.pi) % (2 * math.pi) - math.pi
        np.testing.assert_allclose(d_phi, 0.0, atol=1e-12)  # φ (any turn; 1e-12 at θ ≈ 0)
