"""The twin's robot is a 6-axis arm: nominal IK on the arm's branch, a perturbed arm's FK, joint
compliance under gravity, the non-repeatable error, and moves timed in joint space."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bsdf_instrument import so3
from bsdf_instrument.frames import Frame
from bsdf_instrument.kinematics import arm as arm_model
from bsdf_instrument.kinematics import forward, joint_frames, random_joints
from bsdf_instrument.planning import plan_fields
from bsdf_instrument.timing import robot_move_time, robot_path_times
from bsdf_instrument.units import ARCSEC
from drivers.clock import ManualClock
from drivers.errors import ConfigurationError, MotionError
from drivers.interfaces import Pose
from sim.twin import timing as twin_timing
from sim.twin.arm import UnreachablePose, gravity_torques, link_masses
from sim.twin.backends import SimRobot
from sim.twin.physics import Twin, nominal_characterisation, random_fields
from sim.twin.profile import load_profile, shipped_profiles


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0])


def _workspace(tw: Twin, n: int = 1500, seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    char = nominal_characterisation(tw.geometry)
    a = char.alpha_table.alpha
    f = random_fields(np.random.default_rng(seed), n, np.radians(75), (a.min(), a.max()))
    plan = plan_fields(char, f)
    return plan.flange_rotation_s1, plan.flange_translation_s1


def test_a_bench_with_an_arm_gets_the_arm_and_the_field_stays_selectable(twin: Twin) -> None:
    assert twin.error_model == "arm" and twin.arm is not None and twin.robot_model is None
    field = Twin.from_profile(shipped_profiles()[0], {"robot.error_model": "field"})
    assert field.error_model == "field" and field.arm is None
    assert field.joints is not None  # the bench's arm still gives joints (reach, move times)
    prof = load_profile(shipped_profiles()[0])
    bare = Twin(prof.geometry, prof.optics, twin.params)  # no arm: section → the field
    assert bare.error_model == "field" and bare.joints is None
    with pytest.raises(ConfigurationError, match=r"twin\.robot\.error_model"):
        Twin(prof.geometry, prof.optics, twin.params.with_overrides({"robot.error_model": "arm"}))
    with pytest.raises(ConfigurationError, match=r"robot\.error_model"):
        twin.params.with_overrides({"robot.error_model": "sinus"})


def test_gravity_torques_are_minus_the_gradient_of_the_potential() -> None:
    """τ_i = −∂V/∂q_i, V = Σ m·g·z of every CoM (links and payload): finite differences."""
    model = arm_model("UR10e")
    masses, coms = link_masses(model)
    pm, pc = 3.0, np.array([0.01, -0.02, 0.08])
    q = random_joints(model, 20, np.random.default_rng(3))

    def potential(qq: np.ndarray) -> np.ndarray:
        F = joint_frames(model, qq)
        z = F[..., 1:, 2, 3] + np.einsum("nkj,kj->nk", F[..., 1:, 2, :3], coms)
        zp = F[..., 6, 2, 3] + F[..., 6, 2, :3] @ pc
        return 9.80665 * (z @ masses + pm * zp)

    tau = gravity_torques(model, q, masses, coms, pm, pc)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        grad = (potential(q + dq) - potential(q - dq)) / (2 * h)
        np.testing.assert_allclose(tau[:, i], -grad, atol=1e-5)
    assert np.all(np.abs(tau[:, 0]) < 1e-9)  # joint 1's axis is vertical: no gravity torque


def test_systematic_error_is_the_named_size_and_position_follows(twin: Twin) -> None:
    R, t = _workspace(twin)
    w, d, ok = twin.arm.systematic(R, t)
    assert ok.all()
    # the scale's definition: the error after a characterisation that infers the tool at home
    # (the arm's error relative to its error at home, carried to the pose), Table 2's "before"
    from scipy.spatial.transform import Rotation
    Ra, _ = twin.actual_batch(R, t, repeat=False)
    home = twin.geometry.home
    Rh, _ = twin.actual_batch(home.rotation[None], home.origin[None], repeat=False)
    E_h = Rh[0] @ home.rotation.T
    M = R @ home.rotation.T
    rel = Ra @ np.swapaxes(R, 1, 2) @ M @ E_h.T @ np.swapaxes(M, 1, 2)
    total = Rotation.from_matrix(rel).as_rotvec()
    target = twin.params.robot.systematic_rot_arcsec
    assert np.sqrt(np.mean(total**2)) / ARCSEC == pytest.approx(target, rel=0.03)
    # the absolute error holds the constant part the characterisation takes into the tool
    assert np.sqrt(np.mean(w**2)) / ARCSEC > target
    # the per-unit offsets are of kinematics.md §6's size (the one factor within 0.2–5 ×)
    assert 0.2 < twin.arm.scale < 5
    # the position error follows from the geometry: sub-millimetre to a few mm for a UR10e
    assert 1e-4 < np.sqrt(np.mean(d**2)) < 3e-3
    # smooth: 0.1° away the error changes by a few arcsec, not hundreds
    R2 = Rotation.from_rotvec([0, 0, np.radians(0.1)]).as_matrix() @ R[:50]
    w2, _, _ = twin.arm.systematic(R2, t[:50])
    assert np.max(np.abs(w2 - w[:50])) / ARCSEC < 10


def test_a_perfect_arm_reaches_the_command_exactly(twin: Twin) -> None:
    """Zero offsets, no compliance, no repeat error: the actual pose is the command (1e-9)."""
    perfect = twin.params.with_overrides({
        "robot.arm_length_sigma_m": 0.0, "robot.arm_twist_sigma_arcsec": 0.0,
        "robot.arm_parallel_twist_sigma_arcsec": 0.0, "robot.arm_zero_sigma_arcsec": 0.0,
        "robot.joint_deflection_arcsec": 0.0, "robot.repeat_rot_arcsec": 0.0,
        "robot.repeat_pos_m": 0.0})
    prof = load_profile(shipped_profiles()[0])
    tw = Twin(prof.geometry, prof.optics, perfect, arm=prof.arm)
    R, t = _workspace(tw, 200)
    Ra, ta = tw.actual_batch(R, t)
    np.testing.assert_allclose(Ra, R, atol=1e-9)
    np.testing.assert_allclose(ta, t, atol=1e-9)


def test_compliance_sags_the_flange_and_grows_with_the_payload() -> None:
    prof = load_profile(shipped_profiles()[0])
    assert prof.arm is not None
    rigid = {"robot.arm_length_sigma_m": 0.0, "robot.arm_twist_sigma_arcsec": 0.0,
             "robot.arm_parallel_twist_sigma_arcsec": 0.0, "robot.arm_zero_sigma_arcsec": 0.0,
             "robot.systematic_rot_arcsec": 0.0}
    from dataclasses import replace

    from sim.twin.params import TwinParams
    p = TwinParams.from_mapping(prof.twin).with_overrides(rigid)
    sag = []
    for kg in (0.0, 3.0, 10.0):
        tw = Twin(prof.geometry, prof.optics, p, arm=replace(prof.arm, payload_kg=kg))
        _, t = tw.actual_batch(tw.geometry.home.rotation[None], tw.geometry.home.origin[None],
                               repeat=False)
        up = tw.arm_setup.base_in_s1_rotation[:, 2]  # the base's z (up) in S1
        sag.append(float((t[0] - tw.geometry.home.origin) @ up))
    assert sag[0] < 0 and sag[2] < sag[1] < sag[0]  # it sags, more with a heavier sample
    # linear in the payload (δq = τ/k, τ linear in the mass)
    assert (sag[2] - sag[0]) / (sag[1] - sag[0]) == pytest.approx(10 / 3, rel=0.01)


def test_repeatability_is_iso9283_sized(twin: Twin) -> None:
    """RP = l̄ + 3·s_l of the reached positions about their barycentre: ±0.05 mm (UR10e)."""
    n = 4000
    q = np.repeat(twin.joints[None], n, 0)
    R, t = twin.arm.actual(q, np.random.default_rng(1))
    from bsdf_instrument.rotations import orientation_error
    om = orientation_error(R, R.mean(0, keepdims=True).repeat(n, 0))
    assert np.std(om, axis=0) / ARCSEC == pytest.approx([twin.params.robot.repeat_rot_arcsec] * 3,
                                                        rel=0.06)
    l_dist = np.linalg.norm(t - t.mean(0), axis=1)
    rp = l_dist.mean() + 3 * l_dist.std()
    assert rp == pytest.approx(0.05e-3, rel=0.05)


def test_moves_keep_the_branch_and_the_joints_are_the_controllers(twin: Twin) -> None:
    tw = Twin.from_profile(shipped_profiles()[0])
    setup = tw.arm_setup
    np.testing.assert_allclose(tw.joints, setup.home_joints, atol=math.radians(0.05))
    R, t = _workspace(tw, 20, seed=9)
    for Rk, tk in zip(R, t, strict=True):
        before = tw.joints.copy()
        tw.move_robot(Frame(Rk, tk, "S2", "S1"))
        Rf, tf = setup.from_base(*forward(setup.model, tw.joints))
        np.testing.assert_allclose(Rf, Rk, atol=1e-9)
        np.testing.assert_allclose(tf, tk, atol=1e-9)
        from bsdf_instrument.kinematics import branch
        assert int(branch(setup.model, tw.joints)) == setup.branch
        # each joint went the short way round, unless that copy is beyond its limits
        step = tw.joints - before
        short = np.abs(step) <= math.pi + 1e-9
        nearest = tw.joints - 2 * math.pi * np.round(step / (2 * math.pi))
        outside = (nearest < setup.model.lower) | (nearest > setup.model.upper)
        assert np.all(short | outside), (before, tw.joints)


def test_an_unreachable_pose_is_refused_and_nothing_moves() -> None:
    tw = Twin.from_profile(shipped_profiles()[0], clock=ManualClock())
    home = tw.geometry.home
    far = Frame(home.rotation, home.origin + np.array([3.0, 0, 0]), "S2", "S1")
    q0, cmd0, act0 = tw.joints.copy(), tw.flange_cmd, tw.flange_actual
    assert not tw.reachable(far)
    with pytest.raises(UnreachablePose):
        tw.move_robot(far)
    assert np.array_equal(tw.joints, q0) and tw.flange_cmd is cmd0 and tw.flange_actual is act0
    robot = SimRobot("robot", twin=tw)
    robot.connect()
    robot.power_on()
    t0 = tw.clock.monotonic()
    with pytest.raises(MotionError, match="inverse kinematics"):
        robot.move_to(Pose(far.rotation, far.origin))
    assert tw.clock.monotonic() == t0 and np.array_equal(tw.joints, q0)


def test_the_twins_move_time_is_the_time_models_joint_space_time() -> None:
    tw = Twin.from_profile(shipped_profiles()[0], clock=ManualClock())
    robot = SimRobot("robot", twin=tw)
    robot.connect()
    robot.power_on()
    model = twin_timing.time_model(tw.params, arm=tw.arm_setup)
    R, t = _workspace(tw, 30, seed=11)  # random fields: joint 6 winds up and must unwind
    path_R = np.concatenate([tw.flange_cmd.rotation[None], R])
    path_t = np.concatenate([tw.flange_cmd.origin[None], t])
    forecast = robot_path_times(path_R, path_t, model, q_start=tw.joints)
    cur_R, cur_t = tw.flange_cmd.rotation, tw.flange_cmd.origin
    unwound = 0
    for k, (Rk, tk) in enumerate(zip(R, t, strict=True)):
        t0 = tw.clock.monotonic()
        q0 = tw.joints.copy()
        if tw.command_joints(Rk[None], tk[None], fold=False)[1][0]:
            robot.move_to(Pose(Rk, tk))
        else:  # a linear move would pass a joint limit: the unwinding joint move, as planned
            unwound += 1
            with pytest.raises(MotionError, match="past its limit"):
                robot.move_to(Pose(Rk, tk))
            assert tw.clock.monotonic() == t0 and np.array_equal(tw.joints, q0)  # nothing moved
            robot.move_joint(Pose(Rk, tk), near=q0)
        took = tw.clock.monotonic() - t0
        assert took == pytest.approx(float(forecast[k]), rel=1e-9)
        if k == 0:  # from home, a single move is what robot_move_time says
            assert took == pytest.approx(float(robot_move_time(cur_R, cur_t, Rk, tk, model)),
                                         rel=1e-9)
        # the slowest joint's trapezoid at its speed (cap within the UR10e's maximum) + settle
        v = np.minimum(math.radians(tw.params.robot.joint_speed_deg_s),
                       tw.arm_setup.model.max_speed_rad_s)
        acc = math.radians(tw.params.robot.joint_accel_deg_s2)
        d = np.abs(tw.joints - q0)
        each = np.where(d < v * v / acc, 2 * np.sqrt(d / acc), d / v + v / acc)
        assert took == pytest.approx(each.max() + tw.params.robot.settle_s, rel=1e-9)
        cur_R, cur_t = Rk, tk
    assert unwound > 0  # the path exercises both kinds of move
    t0 = tw.clock.monotonic()
    robot.move_to(Pose(cur_R, cur_t))  # a null move costs nothing
    assert tw.clock.monotonic() == t0


def test_gravity_torques_agree_with_the_sum_over_the_links_beyond_each_joint() -> None:
    """The suffix-sum form (no loop over the joints) is the lever sum joint by joint."""
    model = arm_model("UR10e")
    masses, coms = link_masses(model)
    pm, pc = 2.5, np.array([0.02, 0.01, 0.06])
    q = random_joints(model, 50, np.random.default_rng(11))
    F = joint_frames(model, q)
    R, o = F[..., :3, :3], F[..., :3, 3]
    pts = np.concatenate([o[:, 1:] + np.einsum("nkij,kj->nki", R[:, 1:], coms),
                          (o[:, 6] + R[:, 6] @ pc)[:, None]], axis=1)
    w = np.concatenate([masses, [pm]]) * 9.80665
    ref = np.empty(q.shape)
    for i in range(6):
        r, z = pts[:, i:] - o[:, i, None], R[:, i, :, 2]
        ref[:, i] = np.sum(w[i:] * (r[..., 0] * z[:, None, 1] - r[..., 1] * z[:, None, 0]), -1)
    tau = gravity_torques(model, q, masses, coms, pm, pc)
    np.testing.assert_allclose(tau, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    np.testing.assert_array_equal(gravity_torques(model, q[:1], masses, coms, pm, pc), tau[:1])


def test_one_move_draws_the_repeat_error_as_a_batch_does(twin: Twin) -> None:
    """A batch of one (a move) takes the Python-float exponential: the same pose as the stacked
    path of a larger batch, to rounding, from the same draws."""
    q = np.asarray(twin.arm_setup.home_joints, float)[None]
    one = twin.arm.actual(q, np.random.default_rng(4))
    rng = np.random.default_rng(4)
    R, t = twin.arm.reached(q)
    w = rng.normal(scale=twin.arm.repeat_rot_rad, size=(1, 3))
    d = rng.normal(scale=twin.arm.repeat_pos_m, size=(1, 3))
    np.testing.assert_allclose(one[0], so3.quat_to_matrix(so3.rotvec_to_quat(w)) @ R,
                               rtol=0, atol=1e-15)
    np.testing.assert_array_equal(one[1], t + d)
