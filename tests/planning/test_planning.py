"""The planner: fields → β and flange commands, characterisation from points, corrections."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import AlphaTable, field_vectors
from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.frames import Frame
from bsdf_instrument.geometry import BenchGeometry, SmrLayout
from bsdf_instrument.planning import (
    Characterisation,
    characterise,
    correction_for,
    orientation_error_s0,
    plan_fields,
    replan_with,
    s3_from_points,
)
from bsdf_instrument.units import from_arcsec

DEG = np.pi / 180


def _frame(rotvec_deg, origin, name, parent) -> Frame:
    R = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    return Frame(R, np.asarray(origin, float), name, parent)


def _geometry() -> BenchGeometry:
    square = {"a": [0, 0, 0], "b": [1, 0, 0], "c": [0, 1, 0], "d": [1, 1, 0.05]}
    sample = {"p": [-0.3, -0.3, 0], "q": [0.3, -0.3, 0], "r": [0.3, 0.3, 0], "s": [-0.3, 0.3, 0]}
    return BenchGeometry(
        layouts={
            "S0": SmrLayout.from_mapping("S0", square),
            "S1": SmrLayout.from_mapping("S1", square),
            "S3": SmrLayout.from_mapping("S3", sample),
        },
        s0_in_tracker=_frame([0, 0, 30], [3.0, 1.0, -0.5], "S0", "T"),
        s1_in_s0=_frame([0, 0, 180], [1.2, 0.1, -0.8], "S1", "S0"),
        tool=_frame([90, 0, 0], [0.0, 0.0, 0.25], "S3", "S2"),
        home=_frame([0, 120, 0], [0.9, 0.0, 0.6], "S2", "S1"),
        detector_smr="DET",
        detector_smr_radius_m=0.5,
        detector_centre_s0=[0, 0, 0],
        detector_axis_s0=[0, 0, 1],
        incident_s0=[-1, 0, 0],
        characterisation_betas=np.radians(np.arange(2.0, 178.0, 4.0)),
    )


def _observation(betas: np.ndarray) -> np.ndarray:
    """V_observation(β): the incident direction turned by β about +Z (S0)."""
    return np.stack([-np.cos(betas), -np.sin(betas), np.zeros_like(betas)], axis=-1)


def _exact_characterisation(g: BenchGeometry) -> Characterisation:
    betas = g.characterisation_betas
    table = AlphaTable.from_vectors(betas, g.incident_s0, _observation(betas))
    return Characterisation(g.s0_in_tracker, g.s1_in_s0, g.tool, g.detector_centre_s0,
                            g.detector_axis_s0, g.incident_s0, table)


def _fields(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ti = rng.uniform(0, 70 * DEG, n)
    ts = rng.uniform(0, 70 * DEG, n)
    return np.stack([ti, rng.uniform(0, 2 * np.pi, n), ts, rng.uniform(0, 2 * np.pi, n)], -1)


def _alpha_ok(f: np.ndarray) -> np.ndarray:
    from bsdf_instrument.alignment import field_alpha

    a = field_alpha(*f.T)
    return (a > 3 * DEG) & (a < 177 * DEG)


def test_plan_aligns_field_vectors_onto_bench_vectors() -> None:
    g = _geometry()
    char = _exact_characterisation(g)
    f = _fields(300)
    f = f[_alpha_ok(f)]
    plan = plan_fields(char, f)
    v_inc, v_obs = field_vectors(*f.T)
    got_inc = np.einsum("nij,nj->ni", plan.s3_rotation_s0, v_inc)
    got_obs = np.einsum("nij,nj->ni", plan.s3_rotation_s0, v_obs)
    np.testing.assert_allclose(got_inc, np.broadcast_to(g.incident_s0, got_inc.shape), atol=1e-9)
    np.testing.assert_allclose(got_obs, _observation(plan.beta), atol=1e-9)
    np.testing.assert_allclose(plan.s3_origin_s0, 0.0, atol=1e-12)
    # α(β) of this bench is β itself
    np.testing.assert_allclose(plan.beta, plan.alpha, atol=1e-9)


def test_flange_command_reproduces_commanded_sample_placement() -> None:
    g = _geometry()
    char = _exact_characterisation(g)
    f = _fields(50)
    f = f[_alpha_ok(f)]
    plan = plan_fields(char, f)
    for i in range(len(plan)):
        R, t = plan.pose(i)
        flange = Frame(R, t, "S2", "S1")
        s3 = g.s1_in_s0.compose(flange).compose(g.tool)
        np.testing.assert_allclose(s3.rotation, plan.command_rotation_s0[i], atol=1e-12)
        np.testing.assert_allclose(s3.origin, plan.command_origin_s0[i], atol=1e-12)


def test_alpha_outside_the_table_is_refused_with_the_value() -> None:
    char = _exact_characterisation(_geometry())
    with pytest.raises(ValueError, match="alpha = 0"):
        plan_fields(char, [[0.0, 0.0, 0.0, 0.0]])  # backscatter: the detector would see the source


@pytest.mark.parametrize("side", ["left", "right"])
def test_one_correction_cancels_a_constant_robot_error_on_either_side(side: str) -> None:
    g = _geometry()
    char = _exact_characterisation(g)
    f = _fields(20, seed=3)
    f = f[_alpha_ok(f)]
    plan = plan_fields(char, f)
    E = Rotation.from_rotvec(from_arcsec(np.array([300.0, -250.0, 180.0]))).as_matrix()
    dt = np.array([2e-4, -1e-4, 3e-4])

    def actual(R_cmd, o_cmd):
        R = E @ R_cmd if side == "left" else R_cmd @ E
        return Frame(R, o_cmd + dt, "S3", "S0")

    for i in range(len(plan)):
        first = actual(plan.command_rotation_s0[i], plan.command_origin_s0[i])
        before = np.linalg.norm(orientation_error_s0(plan, i, first))
        assert before > from_arcsec(300)
        r_corr, t_corr = correction_for(plan, i, first)
        R_cmd, o_cmd, _, _ = replan_with(plan, char, i, r_corr, t_corr)
        second = actual(R_cmd, o_cmd)
        assert np.linalg.norm(orientation_error_s0(plan, i, second)) < from_arcsec(1e-6)
        np.testing.assert_allclose(second.origin, plan.s3_origin_s0[i], atol=1e-12)


def test_iterating_the_correction_keeps_converging() -> None:
    g = _geometry()
    char = _exact_characterisation(g)
    f = _fields(5, seed=4)
    f = f[_alpha_ok(f)][:1]
    plan = plan_fields(char, f)
    E = Rotation.from_rotvec(from_arcsec(np.array([390.0, 0, -200]))).as_matrix()
    R_cmd = plan.command_rotation_s0[0]
    o_cmd = plan.command_origin_s0[0]
    errors = []
    for _ in range(3):
        meas = Frame(R_cmd @ E, o_cmd, "S3", "S0")
        errors.append(np.linalg.norm(orientation_error_s0(plan, 0, meas)))
        r_corr, t_corr = _corr(plan, meas, R_cmd, o_cmd)
        sub = plan_fields(char, f, CompensationTable(f, r_corr[None], t_corr[None]))
        R_cmd, o_cmd = sub.command_rotation_s0[0], sub.command_origin_s0[0]
    assert errors[0] > from_arcsec(400) and errors[1] < from_arcsec(1e-6) > errors[2]


def _corr(plan, meas, R_cmd, o_cmd):
    from dataclasses import replace

    current = replace(plan, command_rotation_s0=R_cmd[None], command_origin_s0=o_cmd[None])
    return correction_for(current, 0, meas)


def test_nearest_compensation_is_applied_on_the_right_of_the_alignment() -> None:
    g = _geometry()
    char = _exact_characterisation(g)
    cal = _fields(40, seed=5)
    cal = cal[_alpha_ok(cal)]
    rng = np.random.default_rng(7)
    r_corr = Rotation.from_rotvec(rng.normal(0, 1e-3, (len(cal), 3))).as_matrix()
    t_corr = rng.normal(0, 1e-4, (len(cal), 3))
    table = CompensationTable(cal, r_corr, t_corr)
    plan = plan_fields(char, cal, table)
    np.testing.assert_array_equal(plan.correction_index, np.arange(len(cal)))
    np.testing.assert_allclose(plan.command_rotation_s0, plan.s3_rotation_s0 @ r_corr, atol=1e-12)
    np.testing.assert_allclose(plan.command_origin_s0, plan.s3_origin_s0 + t_corr, atol=1e-12)


def test_characterise_recovers_the_bench_from_noisy_points() -> None:
    g = _geometry()
    rng = np.random.default_rng(11)
    sigma = 10e-6
    noisy = lambda p: p + rng.normal(0, sigma, p.shape)  # noqa: E731
    s0_pts = g.nominal_in_tracker("S0")
    s1_pts = g.nominal_in_tracker("S1")
    s3_pts = g.nominal_in_tracker("S3")
    betas = g.characterisation_betas
    arm = np.stack([0.5 * np.cos(betas), 0.5 * np.sin(betas), np.zeros_like(betas)], -1)
    det_pts = g.s0_in_tracker.to_parent(arm)
    char = characterise(
        g, s0_points=noisy(s0_pts), s1_points=noisy(s1_pts), detector_points=noisy(det_pts),
        detector_betas=betas, s3_home_points=noisy(s3_pts), incident_s0=g.incident_s0,
        observation_s0=_observation(betas), sigma_m=sigma,
    )
    assert np.linalg.norm(char.detector_centre_s0) < 50e-6
    assert np.degrees(np.arccos(char.detector_axis_s0 @ [0, 0, 1])) * 3600 < 10
    tilt = Rotation.from_matrix(char.tool.rotation.T @ g.tool.rotation).magnitude()
    assert tilt < from_arcsec(20)
    np.testing.assert_allclose(char.tool.origin, g.tool.origin, atol=1e-4)
    back = Characterisation.from_dict(char.to_dict())
    np.testing.assert_allclose(back.tool.rotation, char.tool.rotation)
    np.testing.assert_allclose(back.alpha_table.alpha, char.alpha_table.alpha)
    # S3 measured at home, expressed in S0
    fit = s3_from_points(char, g, noisy(s3_pts), sigma)
    expect = g.s1_in_s0.compose(g.home).compose(g.tool)
    rel = Rotation.from_matrix(fit.frame.rotation.T @ expect.rotation)
    assert rel.magnitude() < from_arcsec(20)
    assert fit.frame.parent == "S0"


def test_achieved_angles_read_the_planned_field_back_and_see_a_tilt() -> None:
    """``achieved_angles`` inverts the planner: the desired S3 pose at the planned β gives the
    field back (φ where θ > 0: at normal incidence the azimuth is undefined); a 20″ tilt of
    the sample about S0's y axis moves θi by about as much."""
    from bsdf_instrument.planning import achieved_angles
    from bsdf_instrument.rotations import exp_map

    char = _exact_characterisation(_geometry())
    f = _fields(200)
    f = f[_alpha_ok(f) & (f[:, 0] > 1 * DEG) & (f[:, 2] > 1 * DEG)]
    plan = plan_fields(char, f)
    got = achieved_angles(char, plan.s3_rotation_s0, plan.beta)
    assert np.allclose(got[:, [0, 2]], f[:, [0, 2]], atol=1e-9)
    dphi = np.angle(np.exp(1j * (got[:, [1, 3]] - f[:, [1, 3]])))
    assert np.allclose(dphi, 0, atol=1e-8)
    tilt = exp_map(np.array([0, from_arcsec(20.0), 0]))
    moved = achieved_angles(char, tilt @ plan.s3_rotation_s0, plan.beta)
    change = np.abs(moved[:, 0] - f[:, 0])
    assert change.max() <= from_arcsec(20.0) * (1 + 1e-6) and change.max() > from_arcsec(5.0)
