"""Frames: algebra, the three-point construction, the least-squares fit and its covariance, and
the circle fit of the detector rotation axis."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument import frames as fr
from bsdf_instrument.rotations import axis_tilts, log_map
from bsdf_instrument.units import ARCSEC

SETTINGS = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**31 - 1)


def _random_frame(rng: np.random.Generator, name: str, parent: str) -> fr.Frame:
    return fr.Frame(Rotation.random(rng=rng).as_matrix(), rng.normal(size=3), name, parent)


@SETTINGS
@given(seeds)
def test_compose_inverse_and_points(seed: int) -> None:
    rng = np.random.default_rng(seed)
    s1 = _random_frame(rng, "S1", "S0")
    s2 = _random_frame(rng, "S2", "S1")
    p = rng.normal(size=(5, 3))
    s02 = s1.compose(s2)
    assert (s02.name, s02.parent) == ("S2", "S0")
    np.testing.assert_allclose(s02.to_parent(p), s1.to_parent(s2.to_parent(p)), atol=1e-12)
    np.testing.assert_allclose(s1.from_parent(s1.to_parent(p)), p, atol=1e-12)
    ident = s1.compose(s1.inverse())
    np.testing.assert_allclose(ident.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.origin, 0, atol=1e-12)
    v = rng.normal(size=3)
    np.testing.assert_allclose(s1.vector_from_parent(s1.vector_to_parent(v)), v, atol=1e-12)
    other = _random_frame(rng, "T", "S0")
    rel = s1.relative_to(other)
    np.testing.assert_allclose(other.to_parent(rel.to_parent(p)), s1.to_parent(p), atol=1e-12)


def test_frame_validation() -> None:
    with pytest.raises(ValueError, match="compose"):
        fr.Frame.identity("S1", "S0").compose(fr.Frame.identity("S3", "S2"))
    with pytest.raises(ValueError, match="proper rotation"):
        fr.Frame(np.diag([1.0, 1.0, -1.0]), np.zeros(3), "bad", "S0")
    with pytest.raises(ValueError, match="shape"):
        fr.Frame(np.eye(3), np.zeros(2), "bad", "S0")
    f = fr.Frame.identity("S1", "S0")
    with pytest.raises(ValueError):
        f.rotation[0, 0] = 2.0  # read-only


def test_three_point_construction() -> None:
    o = np.array([1.0, 2.0, 3.0])
    ex, ey, exy = np.array([2.0, 0, 0]), np.array([0.5, 1.0, 0]), np.array([1.0, 0, 0])
    f = fr.frame_from_three_points(o, o + ex, o + ey, "S0", "tracker")
    np.testing.assert_allclose(f.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(f.origin, o)
    R = Rotation.random(rng=7).as_matrix()
    g = fr.frame_from_three_points(R @ o, R @ (o + ex), R @ (o + ey), "S", "T")
    np.testing.assert_allclose(g.rotation, R, atol=1e-12)
    with pytest.raises(ValueError, match="collinear"):
        fr.frame_from_three_points(o, o + exy, o + 2 * exy, "S", "T")


SQUARE = np.array([[0.5, 0.5, 0], [-0.5, 0.5, 0], [-0.5, -0.5, 0], [0.5, -0.5, 0]])


def test_fit_frame_exact_and_residuals() -> None:
    rng = np.random.default_rng(11)
    true = _random_frame(rng, "S3", "S1")
    nominal = np.vstack([SQUARE, [[0.1, 0.2, 0.3]]])
    fit = fr.fit_frame(nominal, true.to_parent(nominal), 10e-6, "S3", "S1")
    np.testing.assert_allclose(fit.frame.rotation, true.rotation, atol=1e-12)
    np.testing.assert_allclose(fit.frame.origin, true.origin, atol=1e-12)
    assert fit.rms_m < 1e-12
    with pytest.raises(ValueError, match="collinear"):
        fr.fit_frame([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 0, 0], [1, 0, 0], [2, 0, 0]],
                     1e-5, "S", "T")
    with pytest.raises(ValueError, match="N>=3"):
        fr.fit_frame([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]], 1e-5, "S", "T")


def test_orientation_sigma_anchors_from_metrology() -> None:
    sigma = 10e-6
    two = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    s2 = fr.frame_orientation_sigma(two, sigma)
    assert math.isinf(s2[0])
    # The two-point case is the paper's eq. 6, atan(√2·A/L) (to first order in A/L).
    np.testing.assert_allclose(s2[1:], math.atan(math.sqrt(2) * sigma / 1.0), rtol=1e-9)
    sq = fr.frame_orientation_sigma(SQUARE, sigma) / ARCSEC
    np.testing.assert_allclose(sq, [2.063, 2.063, 1.459], atol=1e-3)
    tri = 0.5 * np.array([[np.cos(a), np.sin(a), 0] for a in np.radians([90, 210, 330])])
    np.testing.assert_allclose(fr.frame_orientation_sigma(tri, sigma) / ARCSEC,
                               [3.368, 3.368, 2.382], atol=1e-3)


def test_monte_carlo_scatter_matches_predicted_covariance() -> None:
    rng = np.random.default_rng(2024)
    sigma = 10e-6
    nominal = np.array([[0.4, 0.0, 0.0], [-0.2, 0.3, 0.05], [-0.1, -0.35, 0.0], [0.0, 0.1, 0.25]])
    true = _random_frame(rng, "S3", "S1")
    clean = true.to_parent(nominal)
    trials = 3000
    deltas = np.empty((trials, 3))
    for k in range(trials):
        fit = fr.fit_frame(nominal, clean + rng.normal(scale=sigma, size=clean.shape), sigma,
                           "S3", "S1")
        deltas[k] = log_map(fit.frame.rotation @ true.rotation.T)
    predicted = fr.fit_frame(nominal, clean, sigma, "S3", "S1").covariance
    empirical = np.cov(deltas.T)
    np.testing.assert_allclose(np.sqrt(np.diag(empirical)), np.sqrt(np.diag(predicted)),
                               rtol=0.10)
    # The whole matrix, relative to its scale.
    assert np.abs(empirical - predicted).max() < 0.1 * np.abs(predicted).max()
    # The frame-coordinate sigma is the parent covariance rotated back onto the frame axes.
    in_frame = true.rotation.T @ predicted @ true.rotation
    np.testing.assert_allclose(np.sqrt(np.diag(in_frame)),
                               fr.frame_orientation_sigma(nominal, sigma), rtol=1e-9)


def test_two_point_monte_carlo_tilt_is_eq6() -> None:
    # Two SMRs L apart, each ±A per axis: the line's tilt scatter is atan(√2·A/L) per axis —
    # the paper's eq. 6, as error_model computes it, against a Monte Carlo of the construction.
    from bsdf_instrument.error_model import frame_orientation_error

    rng = np.random.default_rng(6)
    A, L = 10e-6, 0.6
    p0 = rng.normal(scale=A, size=(20000, 3))
    p1 = np.array([L, 0, 0]) + rng.normal(scale=A, size=(20000, 3))
    d = p1 - p0
    tilt_y = np.arctan2(d[:, 2], d[:, 0])
    predicted = float(frame_orientation_error(A, L))
    assert predicted == pytest.approx(math.atan(math.sqrt(2) * A / L), rel=1e-12)
    assert np.std(tilt_y) == pytest.approx(predicted, rel=0.03)


def _arc(rng, span_deg, n=12, r=0.5, sigma=10e-6, axis=None, centre=None):
    axis = np.array([0.1, -0.2, 1.0]) if axis is None else axis
    axis = axis / np.linalg.norm(axis)
    centre = np.array([1.0, 2.0, 0.5]) if centre is None else centre
    e1 = np.cross(axis, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.radians(np.linspace(0, span_deg, n, endpoint=span_deg < 360))
    pts = centre + r * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    return pts + rng.normal(scale=sigma, size=pts.shape), axis, centre


def test_circle_fit_exact_and_sign() -> None:
    rng = np.random.default_rng(0)
    pts, axis, centre = _arc(rng, 120, sigma=0.0)
    fit = fr.fit_circle(pts)
    np.testing.assert_allclose(fit.axis, axis, atol=1e-9)
    np.testing.assert_allclose(fit.centre, centre, atol=1e-9)
    assert fit.radius == pytest.approx(0.5, abs=1e-9)
    assert fit.rms_m < 1e-9
    rev = fr.fit_circle(pts[::-1])
    np.testing.assert_allclose(rev.axis, -axis, atol=1e-9)
    hinted = fr.fit_circle(pts[::-1], direction_hint=axis)
    np.testing.assert_allclose(hinted.axis, axis, atol=1e-9)
    with pytest.raises(ValueError, match="collinear"):
        fr.fit_circle([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])


@pytest.mark.parametrize(("span", "tilt_ref", "centre_ref"), [(360, 2.39, 5.8), (180, 3.76, 9.1),
                                                               (90, 11.9, 28.6)])
def test_circle_fit_monte_carlo_against_metrology_table(span, tilt_ref, centre_ref) -> None:
    rng = np.random.default_rng(span)
    tilts, centres = [], []
    for _ in range(300):
        pts, axis, centre = _arc(rng, span)
        fit = fr.fit_circle(pts, direction_hint=axis)
        tilts.append(math.acos(min(1.0, float(fit.axis @ axis))))
        d = fit.centre - centre
        centres.append(np.linalg.norm(d - (d @ axis) * axis))  # in-plane, as the table gives
    tilt_rms = math.sqrt(np.mean(np.square(tilts))) / ARCSEC
    centre_rms = math.sqrt(np.mean(np.square(centres))) * 1e6
    # Sanity range: within 20 % of the researched table (300 trials: ~4 % statistical error).
    assert tilt_rms == pytest.approx(tilt_ref, rel=0.2)
    assert centre_rms == pytest.approx(centre_ref, rel=0.2)


def test_circle_residuals_measure_distance_to_circle() -> None:
    pts, _, _ = _arc(np.random.default_rng(1), 200, sigma=0.0)
    bumped = pts.copy()
    bumped[3] += 1e-4 * (pts[3] - pts.mean(axis=0)) / np.linalg.norm(pts[3] - pts.mean(axis=0))
    fit = fr.fit_circle(bumped)
    assert fit.residuals.shape == (12,)
    assert int(np.argmax(fit.residuals)) == 3
    assert axis_tilts(np.eye(3), np.eye(3)).shape == (3,)


def test_fit_frame_agrees_with_scipy_align_vectors_and_its_sensitivity() -> None:
    rng = np.random.default_rng(12)
    nominal = rng.normal(scale=0.3, size=(6, 3))
    true = _random_frame(rng, "S2", "S1")
    measured = true.to_parent(nominal) + rng.normal(scale=20e-6, size=(6, 3))
    fit = fr.fit_frame(nominal, measured, 20e-6, "S2", "S1")
    ref, _, sens = Rotation.align_vectors(measured - measured.mean(0), nominal - nominal.mean(0),
                                          return_sensitivity=True)
    np.testing.assert_allclose(fit.frame.rotation, ref.as_matrix(), atol=1e-12)
    # Same first-order formula; scipy linearises on the noisy cross-covariance, we on the nominal
    # layout, so they differ at the order of noise/size (1e-4 here).
    np.testing.assert_allclose(fit.covariance, sens * 20e-6**2, rtol=1e-3)
    np.testing.assert_allclose(fit.residuals, measured - fit.frame.to_parent(nominal))
    assert fit.rms_m == pytest.approx(np.sqrt(np.mean(np.sum(fit.residuals**2, axis=1))))


@pytest.mark.parametrize("measured", [
    np.tile([1.0, 2.0, 3.0], (4, 1)),                                     # one SMR measured 4×
    np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]),             # collinear points
    np.array([[0, 0, 0], [0.6, 0, 0], [1.2, 0, 0], [1.8, 0, 0.0]])
    + np.random.default_rng(3).normal(0, 1e-5, (4, 3)),                   # ... with tracker noise
], ids=["coincident", "collinear", "collinear-noisy"])
def test_fit_frame_refuses_degenerate_measured_points(measured: np.ndarray) -> None:
    nominal = np.array([[0, 0, 0], [0.6, 0, 0], [0, 0.6, 0], [0.6, 0.6, 0.0]])
    with pytest.raises(ValueError, match="collinear or coincide"):
        fr.fit_frame(nominal, measured, 1e-5, "S3", "T")
