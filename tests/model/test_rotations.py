"""Eq. 13, controller conventions, and the error measures of rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument import rotations as rot
from bsdf_instrument.units import ARCSEC

SETTINGS = settings(max_examples=60, deadline=None)
finite = st.floats(-10.0, 10.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3)
angle = st.floats(-np.pi, np.pi, allow_nan=False)


@SETTINGS
@given(vec3, angle)
def test_eq13_equals_scipy_rotvec_and_is_orthonormal(axis, gamma) -> None:
    u = np.asarray(axis) / np.linalg.norm(axis)
    R = rot.axis_angle_matrix(axis, gamma)
    np.testing.assert_allclose(R, Rotation.from_rotvec(u * gamma).as_matrix(), atol=1e-12)
    assert rot.is_rotation(R, tol=1e-12)


def test_eq13_vectorised_broadcast() -> None:
    axes = np.random.default_rng(1).normal(size=(5, 3))
    angles = np.linspace(-3, 3, 5)
    R = rot.axis_angle_matrix(axes, angles)
    assert R.shape == (5, 3, 3)
    for k in range(5):
        np.testing.assert_allclose(R[k], rot.axis_angle_matrix(axes[k], angles[k]))
    with pytest.raises(ValueError, match="non-zero"):
        rot.axis_angle_matrix([0, 0, 0], 1.0)


quats = st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-3)


@SETTINGS
@given(quats, st.sampled_from(rot.CONVENTIONS))
def test_every_convention_round_trips(q, convention) -> None:
    R = Rotation.from_quat(q).as_matrix()
    values = rot.to_convention(R, convention)
    back = rot.from_convention(values, convention)
    np.testing.assert_allclose(back, R, atol=1e-9)


def test_convention_definitions() -> None:
    a, b, c = 30.0, -20.0, 10.0
    Rz = Rotation.from_euler("z", a, degrees=True).as_matrix()
    Ry = Rotation.from_euler("y", b, degrees=True).as_matrix()
    Rx = Rotation.from_euler("x", c, degrees=True).as_matrix()
    # KUKA ABC: Rz(A)·Ry(B)·Rx(C)
    np.testing.assert_allclose(rot.from_convention([a, b, c], "kuka_abc"), Rz @ Ry @ Rx)
    # Fanuc WPR about fixed X, Y, Z: Rz(R)·Ry(P)·Rx(W), i.e. the same matrix as KUKA (C, B, A).
    np.testing.assert_allclose(rot.from_convention([c, b, a], "fanuc_wpr"), Rz @ Ry @ Rx)
    # Stäubli: Rx·Ry·Rz
    Rx2 = Rotation.from_euler("x", a, degrees=True).as_matrix()
    Rz2 = Rotation.from_euler("z", c, degrees=True).as_matrix()
    np.testing.assert_allclose(rot.from_convention([a, b, c], "staubli_xyz"), Rx2 @ Ry @ Rz2)
    q = rot.to_convention(Rz, "quaternion_wxyz")
    np.testing.assert_allclose(q, [np.cos(np.radians(a) / 2), 0, 0, np.sin(np.radians(a) / 2)])
    with pytest.raises(ValueError, match="unknown rotation convention"):
        rot.to_convention(Rz, "abb")
    with pytest.raises(ValueError, match="shape"):
        rot.from_convention([1, 2, 3], "quaternion_wxyz")


def test_conventions_vectorised() -> None:
    R = Rotation.random(6, rng=3).as_matrix().reshape(2, 3, 3, 3)
    for convention in rot.CONVENTIONS:
        v = rot.to_convention(R, convention)
        assert v.shape[:2] == (2, 3)
        np.testing.assert_allclose(rot.from_convention(v, convention), R, atol=1e-9)


def test_geodesic_angle_small_and_large() -> None:
    R = Rotation.random(rng=4).as_matrix()
    small = rot.axis_angle_matrix([1, 2, 3], 1e-3 * ARCSEC)
    assert rot.geodesic_angle(small @ R, R) == pytest.approx(1e-3 * ARCSEC, rel=1e-6)
    big = rot.axis_angle_matrix([0, 1, 0], 2.5)
    assert rot.geodesic_angle(big @ R, R) == pytest.approx(2.5, rel=1e-12)


def test_orientation_error_resolved_on_frame_axes() -> None:
    axes = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # frame X = common Y
    R_des = Rotation.random(rng=5).as_matrix()
    err = rot.axis_angle_matrix([0, 1, 0], 10 * ARCSEC)  # about the common Y = frame X
    e = rot.orientation_error(err @ R_des, R_des, axes)
    np.testing.assert_allclose(e / ARCSEC, [10, 0, 0], atol=1e-6)
    np.testing.assert_allclose(rot.orientation_error(err @ R_des, R_des) / ARCSEC, [0, 10, 0],
                               atol=1e-6)


def test_axis_tilts() -> None:
    R = rot.axis_angle_matrix([0, 0, 1], 20 * ARCSEC)
    tilts = rot.axis_tilts(R, np.eye(3)) / ARCSEC
    np.testing.assert_allclose(tilts, [20, 20, 0], atol=1e-6)


def test_log_exp_inverse() -> None:
    w = np.random.default_rng(2).normal(size=(4, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True) / 2.0
    np.testing.assert_allclose(rot.log_map(rot.exp_map(w)), w, atol=1e-12)
