"""The paper's numbers (Table 1, sec. 4.2, Fig. 4, Fig. 5, eq. 19, sec. 6) from the error model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bsdf_instrument import error_model as em
from bsdf_instrument.units import ARCSEC, from_arcsec, from_deg

A = 10e-6


@pytest.mark.parametrize(("L", "paper_arcsec"), [(1.0, 2.92), (0.6, 4.86), (0.3, 9.72)])
def test_table1_single_frames(L: float, paper_arcsec: float) -> None:
    assert em.frame_orientation_error(A, L) / ARCSEC == pytest.approx(paper_arcsec, abs=0.005)


@pytest.mark.parametrize(("L3", "paper_arcsec"), [(0.6, 7.01), (0.3, 10.96)])
def test_table1_total_eq9(L3: float, paper_arcsec: float) -> None:
    total = em.frames_total_orientation_error(A, [1.0, 1.0, 1.0, L3])
    assert total / ARCSEC == pytest.approx(paper_arcsec, abs=0.005)


def test_eq8_position_error_is_20_um() -> None:
    assert em.frames_total_position_error(A) == pytest.approx(20e-6, rel=1e-12)
    assert em.frames_total_position_error([A, A, 2 * A]) == pytest.approx(math.sqrt(6) * A)


@pytest.mark.parametrize(("theta_deg", "paper_percent"), [(45.0, 0.17), (70.0, 0.47)])
def test_fig4_single_angle_350_arcsec(theta_deg: float, paper_percent: float) -> None:
    # Fig. 4: only the tan θi dθi term (uniform profile); sum and RSS coincide for one term.
    for combine in ("sum", "rss"):
        err = em.lambertian_relative_error(from_deg(theta_deg), 0.0, from_arcsec(350), 0.0,
                                           combine)
        assert err * 100 == pytest.approx(paper_percent, abs=0.005)


@pytest.mark.parametrize(("theta_deg", "paper_percent"), [(45.0, 0.24), (70.0, 0.66)])
def test_fig5_is_the_rss_of_both_terms(theta_deg: float, paper_percent: float) -> None:
    t, d = from_deg(theta_deg), from_arcsec(350)
    rss = em.lambertian_relative_error(t, t, d, d, "rss")
    total = em.lambertian_relative_error(t, t, d, d, "sum")
    assert rss * 100 == pytest.approx(paper_percent, abs=0.005)
    # The algebraic sum does NOT give the figure's numbers (0.34 %, 0.93 %).
    assert abs(total * 100 - paper_percent) > 0.05


def test_sec6_0028_percent_is_the_rss_at_149_arcsec() -> None:
    t, d = from_deg(70.0), from_arcsec(14.9)
    assert em.lambertian_relative_error(t, t, d, d, "rss") * 100 == pytest.approx(0.028, abs=5e-4)
    assert em.lambertian_relative_error(t, t, d, d, "sum") * 100 == pytest.approx(0.0397, abs=5e-4)


@pytest.mark.parametrize(("control", "paper"), [(11.8, 12.6), (14.2, 14.9)])
def test_eq19_with_the_papers_45_arcsec(control: float, paper: float) -> None:
    assert em.angle_error(from_arcsec(control), from_arcsec(4.5)) / ARCSEC == pytest.approx(
        paper, abs=0.05
    )


def test_sec42_characterisation_from_its_inputs() -> None:
    c = em.characterisation_error(from_arcsec(3), 10e-6, 2.0, 20e-6, 2.0)
    psi = math.atan(10e-6 / 2.0) / ARCSEC
    mirror = math.atan(20e-6 / 2.0) / ARCSEC
    assert c.incident / ARCSEC == pytest.approx(3.0)
    assert c.observation / ARCSEC == pytest.approx(math.hypot(3.0, psi))
    assert c.basis_change / ARCSEC == pytest.approx(math.hypot(3.0, mirror))
    # What the stated inputs give: 4.83" (worst vector in S0), vs the paper's "≈4.5"".
    assert c.total / ARCSEC == pytest.approx(4.83, abs=0.005)
    assert c.total == pytest.approx(c.observation_s0)
    assert c.incident_s0 / ARCSEC == pytest.approx(4.72, abs=0.005)
    assert c.rss_all / ARCSEC == pytest.approx(5.68, abs=0.005)


@pytest.mark.parametrize(("control", "paper", "ours"), [(11.8, 12.6, 12.75), (14.2, 14.9, 15.00)])
def test_eq19_with_the_computed_characterisation(control: float, paper: float,
                                                 ours: float) -> None:
    c = em.characterisation_error(from_arcsec(3), 10e-6, 2.0, 20e-6, 2.0)
    got = em.angle_error(from_arcsec(control), c.total) / ARCSEC
    assert got == pytest.approx(ours, abs=0.005)
    assert abs(got - paper) < 0.2  # within 0.15" of the paper's quoted value


def test_eq18_floor() -> None:
    frame3 = em.frame_orientation_error(A, 0.6)
    assert em.control_floor_respected(from_arcsec(11.8), frame3)
    assert not em.control_floor_respected(from_arcsec(4.0), frame3)


def _lambertian_signal(ti, pi, ts, ps):  # S_scat = S0 cos θs, invariant hemispherical refl.
    return 3.7 * np.cos(ts) + 0.0 * (ti + pi + ps)


@pytest.mark.parametrize("combine", ["rss", "sum"])
def test_eq4_numeric_matches_eq5_for_lambertian(combine: str) -> None:
    ti = np.radians([10.0, 45.0, 70.0])
    ts = np.radians([30.0, 45.0, 60.0])
    d = from_arcsec(350)
    got = em.relative_bsdf_error(_lambertian_signal, ti, 0.3, ts, 1.1, d, d, d, d, combine)
    want = em.lambertian_relative_error(ti, ts, d, d, combine)
    np.testing.assert_allclose(got, want, rtol=1e-7)


def test_eq4_non_uniform_profile_matches_analytic_derivative() -> None:
    # A lobe S = exp(-(θs-θi)²/w²) cos θs: analytic log-derivatives, then eq. 4 by hand.
    w = 0.3

    def lobe(ti, pi, ts, ps):
        return np.exp(-((ts - ti) ** 2) / w**2) * np.cos(ts) * (1 + 0.2 * np.cos(ps - pi))

    ti, pi, ts, ps = 0.5, 0.1, 0.7, 0.9
    dti, dpi, dts, dps = 1e-4, 2e-4, 3e-4, 4e-4
    g = 0.2 * np.sin(ps - pi) / (1 + 0.2 * np.cos(ps - pi))
    c_ti = math.tan(ti) + 2 * (ts - ti) / w**2
    c_pi = g
    c_ts = -2 * (ts - ti) / w**2 - math.tan(ts)
    c_ps = -g
    terms = em.relative_bsdf_error_terms(lobe, ti, pi, ts, ps, dti, dpi, dts, dps)
    np.testing.assert_allclose(terms, [c_ti * dti, c_pi * dpi, c_ts * dts, c_ps * dps],
                               rtol=1e-6)
    assert em.relative_bsdf_error(lobe, ti, pi, ts, ps, dti, dpi, dts, dps, "sum") == (
        pytest.approx(float(np.abs(terms).sum()))
    )


def test_budget_defaults_are_configuration_1() -> None:
    b = em.budget()
    assert [e / ARCSEC for e in b.frame_errors_rad] == pytest.approx([2.917, 2.917, 2.917, 4.862],
                                                                    abs=1e-3)
    assert b.frames_total_rad / ARCSEC == pytest.approx(7.01, abs=0.005)
    assert b.position_error_m == pytest.approx(20e-6)
    assert b.angle_error_rad == pytest.approx(em.angle_error(from_arcsec(11.8), b.charac.total))
    d = b.angle_error_rad
    t = from_deg(70)
    assert b.bsdf_rel_error_rss == pytest.approx(math.hypot(math.tan(t) * d, math.tan(t) * d))
    assert b.bsdf_rel_error_sum == pytest.approx(2 * math.tan(t) * d)
    assert b.control_floor_ok


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_bad_lengths_raise_value_error_naming_the_value(bad: float) -> None:
    with pytest.raises(ValueError, match="L must be positive"):
        em.frame_orientation_error(A, bad)


def test_bad_combine_and_angles() -> None:
    with pytest.raises(ValueError, match="combine"):
        em.lambertian_relative_error(0.1, 0.1, 1e-5, 1e-5, "max")
    with pytest.raises(ValueError, match="theta_i"):
        em.lambertian_relative_error(math.pi / 2, 0.1, 1e-5, 1e-5)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 1.5), st.floats(0.0, 1.5), st.floats(-1e-3, 1e-3), st.floats(-1e-3, 1e-3),
       st.sampled_from(["rss", "sum"]))
def test_lambertian_error_of_scalars_is_the_array_formula(ti: float, ts: float, di: float,
                                                          ds: float, combine: str) -> None:
    """The float path the acquire phase takes per point gives eq. 5's array result."""
    scalar = em.lambertian_relative_error(ti, ts, di, ds, combine)
    array = em.lambertian_relative_error(np.array([ti]), np.array([ts]), np.array([di]),
                                         np.array([ds]), combine)
    assert isinstance(scalar, float)
    assert scalar == pytest.approx(float(array[0]), rel=1e-14, abs=1e-300)
