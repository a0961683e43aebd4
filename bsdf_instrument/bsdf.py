"""Eq. 1: the BSDF from the scattered and source signals, and its uncertainty."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def _out(x: np.ndarray) -> float | np.ndarray:
    return float(x) if np.ndim(x) == 0 else x


def solid_angle_from_pinhole(diameter_m: float, focal_length_m: float) -> float:
    """Ω_det (sr) of a pin-hole of ``diameter_m`` at the focus of a mirror of ``focal_length_m``.

    Exact cone solid angle 2π(1 − cos a) with half-angle a = atan(d / 2f); for small pin-holes
    this is π·d²/(4·f²).
    """
    d, f = float(diameter_m), float(focal_length_m)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"pin-hole diameter must be positive, got {diameter_m!r} m")
    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"focal length must be positive, got {focal_length_m!r} m")
    half = math.atan(d / (2.0 * f))
    # 2π(1 − cos a) written as 4π sin²(a/2) to keep precision for tiny angles.
    return 4.0 * math.pi * math.sin(half / 2.0) ** 2


def _check(omega_det: ArrayLike, theta_i: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    om = np.asarray(omega_det, dtype=float)
    th = np.asarray(theta_i, dtype=float)
    if np.any(~np.isfinite(om) | (om <= 0)):
        raise ValueError(f"omega_det must be positive, got {om.tolist()} sr")
    if np.any(~np.isfinite(th) | (th < 0) | (th >= math.pi / 2)):
        raise ValueError(f"theta_i must be in [0, 90) deg, got {np.degrees(th).tolist()} deg")
    return om, th


def bsdf(s_scat: ArrayLike, s_src: ArrayLike, omega_det: ArrayLike,
         theta_i: ArrayLike) -> float | np.ndarray:
    """Eq. 1: BSDF = S_scat / S_src / (Ω_det·cos θi), in sr⁻¹ (signals in any common unit)."""
    om, th = _check(omega_det, theta_i)
    src = np.asarray(s_src, dtype=float)
    if np.any(src == 0):
        raise ValueError("the source reference signal S_src is zero: measure the source first")
    return _out(np.asarray(s_scat, float) / src / (om * np.cos(th)))


def bsdf_uncertainty(
    s_scat: ArrayLike,
    s_scat_std: ArrayLike,
    s_src: ArrayLike,
    s_src_std: ArrayLike,
    omega_det: ArrayLike,
    theta_i: ArrayLike,
    rel_angle_error: ArrayLike = 0.0,
) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Eq. 1 with its 1σ: relative signal noises and the error model's relative angle term
    (a fraction, e.g. from eq. 5) combined in quadrature. Returns ``(bsdf, std)``.

    Plain Python numbers take a scalar path (``math``, same checks, same formulas). The
    acquire phase states each point's budget instead
    (:func:`bsdf_instrument.uncertainty.point_budget`)."""
    args = (s_scat, s_scat_std, s_src, s_src_std, omega_det, theta_i, rel_angle_error)
    if all(type(a) is float or type(a) is int for a in args):
        return _bsdf_uncertainty_scalar(*(float(a) for a in args))
    value = np.asarray(bsdf(s_scat, s_src, omega_det, theta_i), dtype=float)
    s = np.asarray(s_scat, float)
    src = np.asarray(s_src, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_scat = np.where(s != 0, np.asarray(s_scat_std, float) / np.abs(s), 0.0)
    rel_src = np.asarray(s_src_std, float) / np.abs(src)
    rel = np.sqrt(rel_scat**2 + rel_src**2 + np.asarray(rel_angle_error, float) ** 2)
    std = np.where(s != 0, np.abs(value) * rel, np.asarray(s_scat_std, float) / np.abs(src)
                   / (np.asarray(omega_det, float) * np.cos(np.asarray(theta_i, float))))
    return _out(value), _out(std)


def _bsdf_uncertainty_scalar(s_scat: float, s_scat_std: float, s_src: float, s_src_std: float,
                             omega_det: float, theta_i: float, rel_angle_error: float
                             ) -> tuple[float, float]:
    """:func:`bsdf_uncertainty` of Python floats."""
    if not (math.isfinite(omega_det) and omega_det > 0):
        raise ValueError(f"omega_det must be positive, got {[omega_det]} sr")
    if not (math.isfinite(theta_i) and 0 <= theta_i < math.pi / 2):
        raise ValueError(f"theta_i must be in [0, 90) deg, got {[math.degrees(theta_i)]} deg")
    if s_src == 0:
        raise ValueError("the source reference signal S_src is zero: measure the source first")
    cos_ti = math.cos(theta_i)
    value = s_scat / s_src / (omega_det * cos_ti)
    if s_scat == 0:
        return value, s_scat_std / abs(s_src) / (omega_det * cos_ti)
    rel = math.sqrt((s_scat_std / abs(s_scat)) ** 2 + (s_src_std / abs(s_src)) ** 2
                    + rel_angle_error ** 2)
    return value, abs(value) * rel
