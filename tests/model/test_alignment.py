"""Eq. 10-17: field vectors, the two-rotation alignment, α(β), translation and fine control."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument import alignment as al
from bsdf_instrument.rotations import axis_angle_matrix, geodesic_angle, is_rotation
from bsdf_instrument.units import ARCSEC

SETTINGS = settings(max_examples=60, deadline=None)
seeds = st.integers(0, 2**31 - 1)
theta = st.floats(0.0, math.radians(89.0))
phi = st.floats(-math.pi, math.pi)


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def test_eq11_field_vectors() -> None:
    v_inc, v_obs = al.field_vectors(0.0, 0.3, math.pi / 2 - 1e-12, 0.0)
    np.testing.assert_allclose(v_inc, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(v_obs, [0, 1, 0], atol=1e-9)
    v, _ = al.field_vectors(math.radians(30), math.pi / 2, 0, 0)
    np.testing.assert_allclose(v, [-0.5, 0, math.cos(math.radians(30))], atol=1e-12)


@SETTINGS
@given(theta, phi, theta, phi)
def test_eq12_alpha_specular_and_general(ti, pi, ts, ps) -> None:
    a = al.field_alpha(ti, pi, ts, ps)
    v_inc, v_obs = al.field_vectors(ti, pi, ts, ps)
    assert a == pytest.approx(math.acos(np.clip(v_inc @ v_obs, -1, 1)), abs=1e-7)
    # Specular (φs = φi + π, θs = θi) gives α = 2θi.
    assert al.field_alpha(ti, pi, ti, pi + math.pi) == pytest.approx(2 * ti, abs=1e-9)


@SETTINGS
@given(seeds, theta, phi, theta, phi)
def test_alignment_maps_both_vectors_when_angles_agree(seed, ti, pi, ts, ps) -> None:
    rng = np.random.default_rng(seed)
    v_inc, v_obs = al.field_vectors(ti, pi, ts, ps)
    R_true = Rotation.random(rng=rng).as_matrix()
    v_incident, v_observation = R_true @ v_inc, R_true @ v_obs  # same angle α by construction
    R = al.two_rotation_alignment(v_inc, v_obs, v_incident, v_observation)
    assert is_rotation(R, tol=1e-10)
    np.testing.assert_allclose(R @ v_inc, v_incident, atol=1e-9)
    np.testing.assert_allclose(R @ v_obs, v_observation, atol=1e-8)


@SETTINGS
@given(seeds)
def test_alignment_equals_scipy_align_vectors_inf_weight(seed) -> None:
    rng = np.random.default_rng(seed)
    a, b, n, m = (_unit(rng) for _ in range(4))  # arbitrary angles: best fit for the second
    R = al.two_rotation_alignment(a, b, n, m)
    ref, _ = Rotation.align_vectors([n, m], [a, b], weights=[np.inf, 1])
    assert is_rotation(R, tol=1e-10)
    np.testing.assert_allclose(R @ a, n, atol=1e-10)
    assert geodesic_angle(R, ref.as_matrix()) < 1e-9


def test_the_sign_the_papers_abs_acos_drops() -> None:
    # Rotation 2 in the sense opposite to u = -V_incident: the |acos| recipe would turn the wrong
    # way; the signed angle must bring V_obs onto V_observation.
    n = np.array([0.0, 0.0, 1.0])
    for sense in (+1, -1):
        R_true = axis_angle_matrix(n, sense * 0.7)
        b = np.array([1.0, 0.0, 0.2]) / math.hypot(1.0, 0.2)
        R = al.two_rotation_alignment(n, b, n, R_true @ b)
        np.testing.assert_allclose(R, R_true, atol=1e-12)


def test_paper_composition_r1_r2_body_frame() -> None:
    rng = np.random.default_rng(3)
    a, b, n, m = (_unit(rng) for _ in range(4))
    R1, R2_fixed = al.two_rotation_factors(a, b, n, m)
    R2_body = R1.T @ R2_fixed @ R1  # the same rotation about V_inc (the sample's own axis)
    np.testing.assert_allclose(R1 @ R2_body, al.two_rotation_alignment(a, b, n, m), atol=1e-12)
    np.testing.assert_allclose(R2_body @ a, a, atol=1e-12)


def test_alignment_degenerate_cases() -> None:
    z = np.array([0.0, 0, 1])
    x = np.array([1.0, 0, 0])
    np.testing.assert_allclose(al.two_rotation_alignment(z, x, z, x), np.eye(3), atol=1e-12)
    R = al.two_rotation_alignment(z, x, -z, x)  # antiparallel first rotation
    np.testing.assert_allclose(R @ z, -z, atol=1e-12)
    assert is_rotation(R)
    R = al.two_rotation_alignment(z, z, x, x)  # α = 0: any spin about V_incident is fine
    np.testing.assert_allclose(R @ z, x, atol=1e-12)


def test_alignment_vectorised_over_fields() -> None:
    rng = np.random.default_rng(9)
    ti, ts = rng.uniform(0, 1.4, 50), rng.uniform(0, 1.4, 50)
    pi, ps = rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50)
    v_inc, v_obs = al.field_vectors(ti, pi, ts, ps)
    R_true = Rotation.random(50, rng=rng).as_matrix()
    R = al.two_rotation_alignment(v_inc, v_obs, np.einsum("kij,kj->ki", R_true, v_inc),
                                  np.einsum("kij,kj->ki", R_true, v_obs))
    np.testing.assert_allclose(R, R_true, atol=1e-8)


def _detector_table(wobble: float = 0.0) -> al.AlphaTable:
    beta = np.radians(np.linspace(10, 170, 33))
    v_incident = np.array([1.0, 0, 0])  # from the centre towards the source
    obs = np.stack([np.cos(beta), np.sin(beta), wobble * np.sin(3 * beta)], axis=-1)
    return al.AlphaTable.from_vectors(beta, v_incident, obs)


def test_alpha_table_inversion() -> None:
    t = _detector_table()
    np.testing.assert_allclose(t.alpha, t.beta, atol=1e-12)
    q = np.radians([20.0, 45.5, 160.0])
    np.testing.assert_allclose(t.beta_for(q), q, atol=1e-12)
    with pytest.raises(ValueError, match="alpha = 5 deg is outside"):
        t.beta_for(np.radians(5.0))
    b = np.radians(47.0)
    v = t.observation_for(b)
    np.testing.assert_allclose(np.linalg.norm(v), 1.0)
    assert al.angle_between(v, [math.cos(b), math.sin(b), 0]) < 1e-4


def test_alpha_table_with_wobble_round_trips() -> None:
    t = _detector_table(wobble=2e-4)
    beta = np.radians([30.0, 100.0])
    alpha = al.angle_between(t.v_incident, t.observation_for(beta))
    np.testing.assert_allclose(t.beta_for(alpha), beta, atol=1e-5)


def test_alpha_table_branches() -> None:
    beta = np.radians(np.linspace(-60, 60, 25))
    alpha = np.abs(beta) + 0.1
    t = al.AlphaTable(beta, alpha)
    with pytest.raises(ValueError, match="not monotonic"):
        t.beta_for(0.5)
    assert t.beta_for(0.5, branch="increasing") == pytest.approx(0.4)
    assert t.beta_for(0.5, branch="decreasing") == pytest.approx(-0.4)
    with pytest.raises(ValueError, match="strictly increasing"):
        al.AlphaTable(beta[::-1], alpha)


def test_eq15_translation_puts_origin_on_centre() -> None:
    rng = np.random.default_rng(4)
    R = Rotation.random(rng=rng).as_matrix()
    home, centre, pivot = rng.normal(size=(3, 3))
    shift = al.translation_to_centre(R, home, centre)
    np.testing.assert_allclose(R @ home + shift, centre, atol=1e-12)
    shift_p = al.translation_to_centre(R, home, centre, pivot=pivot)
    np.testing.assert_allclose(pivot + R @ (home - pivot) + shift_p, centre, atol=1e-12)


def _robot(R_cmd, T_cmd, E_left, E_right, dT):
    """A robot whose repeatable error acts before and after the commanded rotation."""
    return E_left @ R_cmd @ E_right, T_cmd + dT


@pytest.mark.parametrize("side", ["left", "right"])
def test_eq16_17_one_correction_cancels_a_repeatable_error(side) -> None:
    rng = np.random.default_rng(5)
    E = axis_angle_matrix(_unit(rng), math.radians(390 / 3600))
    E_left, E_right = (E, np.eye(3)) if side == "left" else (np.eye(3), E)
    dT = rng.normal(scale=1e-4, size=3)
    R = Rotation.random(rng=rng).as_matrix()
    T_I = rng.normal(size=3)
    R_meas, T_meas = _robot(R, T_I, E_left, E_right, dT)
    R_corr, T_corr = al.correction_from_measurement(R, R_meas, T_I, T_meas)
    np.testing.assert_allclose(R_meas @ R_corr, R, atol=1e-12)  # the contract
    R_new, T_new = al.fine_control(R, R_corr, T_I, T_corr)
    R_after, T_after = _robot(R_new, T_new, E_left, E_right, dT)
    assert geodesic_angle(R_after, R) < 1e-12
    np.testing.assert_allclose(T_after, T_I, atol=1e-12)


def test_correction_with_absolute_orientations() -> None:
    rng = np.random.default_rng(8)
    H = Rotation.random(rng=rng).as_matrix()
    R = Rotation.random(rng=rng).as_matrix()
    E = axis_angle_matrix([1, 1, 0], 1e-3)
    R_corr, _ = al.correction_from_measurement(R @ H, E @ R @ H, np.zeros(3), np.zeros(3),
                                               home_rotation=H)
    np.testing.assert_allclose(E @ (R @ R_corr), R, atol=1e-12)


def test_iterated_fine_control_converges_on_a_pose_dependent_error() -> None:
    # A robot whose orientation error (~390") depends smoothly on the commanded pose: each
    # iteration of eq. 16 with the measured R_corr shrinks the residual.
    def robot(R_cmd: np.ndarray) -> np.ndarray:
        w = Rotation.from_matrix(R_cmd).as_rotvec()
        err = np.radians(390 / 3600) * np.array([np.sin(w[0]), np.cos(w[1]), 0.5 * np.sin(w[2])])
        return Rotation.from_rotvec(err).as_matrix() @ R_cmd

    rng = np.random.default_rng(10)
    v_inc, v_obs = al.field_vectors(1.2, 0.3, 0.9, 2.5)
    R_true = Rotation.random(rng=rng).as_matrix()
    R = al.two_rotation_alignment(v_inc, v_obs, R_true @ v_inc, R_true @ v_obs)
    R_cmd = R
    errors = []
    for _ in range(4):
        R_meas = robot(R_cmd)
        errors.append(geodesic_angle(R_meas, R))
        R_corr, _ = al.correction_from_measurement(R, R_meas, np.zeros(3), np.zeros(3))
        R_cmd, _ = al.fine_control(R_cmd, R_corr, np.zeros(3), np.zeros(3))
    assert errors[0] > math.radians(100 / 3600)
    assert all(b < 0.1 * a for a, b in itertools.pairwise(errors))


@pytest.mark.parametrize("sin_gamma", [0.5, 1e-3, 1e-9, 1e-12, 1e-14, 2e-15, 1.05e-15, 5e-16, 0.0])
def test_alignment_stays_exact_when_v_inc_is_nearly_antiparallel_to_v_incident(
        sin_gamma: float) -> None:
    """Near γ = 180° the cross product V_inc × V_incident is mostly rounding; the alignment must
    still put both vectors exactly (scipy's align_vectors errs by up to ~2000" there, so it is
    no oracle for this case)."""
    Q = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()  # off the axes: rounding shows
    n = Q @ np.array([0.0, 0.0, 1.0])
    a = Q @ np.array([sin_gamma, 0.0, -math.sqrt(1 - sin_gamma**2)])
    b = np.array([1.0, 0.3, 0.2]) / math.sqrt(1.13)
    alpha = float(al.angle_between(a, b))
    m = Q @ np.array([math.sin(alpha), 0.0, math.cos(alpha)])
    R = al.two_rotation_alignment(a, b, n, m)
    assert is_rotation(R)
    assert al.angle_between(R @ a, n) < 1e-6 * ARCSEC
    assert al.angle_between(R @ b, m) < 1e-6 * ARCSEC


def test_a_zero_bench_direction_is_refused() -> None:
    import dataclasses

    from bsdf_instrument.config import load_bench
    from sim.resources import packaged_bench

    g = load_bench(packaged_bench("csl-config1")).geometry
    with pytest.raises(ValueError, match="incident_s0 must be a non-zero direction"):
        dataclasses.replace(g, incident_s0=np.zeros(3))
