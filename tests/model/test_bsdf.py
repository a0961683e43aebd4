"""Eq. 1 and its uncertainty."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsdf_instrument.bsdf import bsdf, bsdf_uncertainty, solid_angle_from_pinhole


def test_solid_angle_of_a_pinhole() -> None:
    d, f = 2e-3, 0.5
    assert solid_angle_from_pinhole(d, f) == pytest.approx(math.pi * d**2 / (4 * f**2), rel=1e-5)
    # Large aperture: the exact cone, 2π(1 − cos a) with tan a = d/2f.
    a = math.atan(1.0 / 2.0)
    assert solid_angle_from_pinhole(1.0, 1.0) == pytest.approx(2 * math.pi * (1 - math.cos(a)))
    with pytest.raises(ValueError, match="diameter"):
        solid_angle_from_pinhole(0.0, 1.0)
    with pytest.raises(ValueError, match="focal length"):
        solid_angle_from_pinhole(1e-3, -1.0)


def test_eq1_lambertian_sample_gives_rho_over_pi() -> None:
    # A Lambertian reflector ρ: S_scat/S_src = ρ/π · cos θi · Ω for a detector seeing it all.
    rho, omega = 0.95, 1.2e-5
    theta_i = np.radians([0.0, 30.0, 70.0])
    s_scat = rho / math.pi * np.cos(theta_i) * omega * 2.0
    np.testing.assert_allclose(bsdf(s_scat, 2.0, omega, theta_i), rho / math.pi)
    with pytest.raises(ValueError, match="theta_i"):
        bsdf(1.0, 1.0, omega, math.pi / 2)
    with pytest.raises(ValueError, match="omega_det"):
        bsdf(1.0, 1.0, 0.0, 0.1)
    with pytest.raises(ValueError, match="S_src"):
        bsdf(1.0, 0.0, omega, 0.1)


def test_uncertainty_in_quadrature() -> None:
    value, std = bsdf_uncertainty(3.0, 0.03, 2.0, 0.04, 1e-5, 0.2, rel_angle_error=0.02)
    assert value == pytest.approx(3.0 / 2.0 / (1e-5 * math.cos(0.2)))
    assert std == pytest.approx(value * math.sqrt(0.01**2 + 0.02**2 + 0.02**2))
    _, std0 = bsdf_uncertainty(0.0, 0.01, 2.0, 0.0, 1e-5, 0.0)
    assert std0 == pytest.approx(0.01 / 2.0 / 1e-5)
