"""UR e-Series kinematics (issue 12 part 1): the closed-form inverse against the forward
kinematics on random joints, every model, every branch; reach refused, not approximated."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bsdf_instrument import kinematics as K

MODELS = sorted(K.ARMS)


def _ang_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(K._wrap(np.asarray(a) - np.asarray(b)))


@pytest.mark.parametrize("name", MODELS)
def test_fk_ik_round_trip_on_its_branch(name: str) -> None:
    """10 000 random joint vectors → FK → IK: the branch of the original holds it (1e-9 rad)."""
    model = K.arm(name)
    rng = np.random.default_rng(12)
    q = K.random_joints(model, 10_000, rng, margin=1e-3)
    R, p = K.forward(model, q)
    sols, valid = K.inverse(model, R, p, q6=q[:, 5])
    b = K.branch(model, q)
    mine = sols[np.arange(len(q)), b]
    assert valid[np.arange(len(q)), b].all()
    assert float(_ang_diff(mine, q).max()) < 1e-9
    # and every valid branch is a true solution of the same pose
    Rs, ps = K.forward(model, sols)
    ok = valid
    assert np.abs(ps - p[:, None])[ok].max() < 1e-9
    assert np.abs(Rs - R[:, None])[ok].max() < 1e-9


def test_zero_pose_is_the_dh_product_in_closed_form() -> None:
    """UR5e at q = 0: the DH product reduces to the flange at (a2 + a3, −(d4 + d6), d1 − d5) =
    (−0.8172, −0.2329, 0.0628) m with R = Rx(π/2)·Rx(π/2)·Rx(−π/2) = Rx(π/2)."""
    R, p = K.forward(K.arm("UR5e"), np.zeros(6))
    assert np.allclose(p, [-0.8172, -0.2329, 0.0628], atol=1e-12)
    assert np.allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


@pytest.mark.parametrize("name", MODELS)
def test_unreachable_poses_have_no_solution(name: str) -> None:
    model = K.arm(name)
    R = np.eye(3)
    far = np.array([1.2 * (abs(model.a[1]) + abs(model.a[2]) + 0.5), 0.0, 0.3])
    inside = np.array([0.0, 0.0, 0.3])  # wrist point inside the d4 cylinder about joint 1
    _, valid = K.inverse(model, np.stack([R, R]), np.stack([far, inside + model.d[5] * R[:, 2]]))
    assert not valid.any()
    _, found, _ = K.nearest(model, R, far, np.zeros(6))
    assert not bool(found)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=6, max_size=6),
       st.sampled_from(MODELS))
def test_property_round_trip(q: list[float], name: str) -> None:
    model = K.arm(name)
    q_arr = np.asarray(q)
    R, p = K.forward(model, q_arr)
    sols, valid = K.inverse(model, R, p, q6=q_arr[5])
    assert valid.any()
    near = np.min(np.where(valid, _ang_diff(sols, q_arr).max(-1), np.inf))
    # at an exact singularity two branches coincide; the pose is still reproduced
    assert near < 1e-7 or abs(math.sin(q_arr[4])) < 1e-6 or abs(math.sin(q_arr[2])) < 1e-6


def test_wrist_singularity_takes_q6_from_the_caller() -> None:
    model = K.arm("UR10e")
    q = np.array([0.3, -1.2, 1.4, -0.5, 0.0, 0.7])  # θ5 = 0: axes 4 and 6 parallel
    R, p = K.forward(model, q)
    sols, valid = K.inverse(model, R, p, q6=0.7)
    assert valid.any()
    assert np.min(np.where(valid, _ang_diff(sols, q).max(-1), np.inf)) < 1e-9
    s = K.singularity(model, q)
    assert float(s.wrist) < 1e-12


def test_nearest_takes_the_branch_and_turn_closest_to_the_current_joints() -> None:
    model = K.arm("UR5e")
    rng = np.random.default_rng(3)
    q = K.random_joints(model, 500, rng, margin=0.05)
    q[:, 0] += 2 * math.pi * (rng.random(500) < 0.3)  # some joints a full turn away
    q = np.clip(q, model.lower, model.upper)
    R, p = K.forward(model, q)
    got, found, b = K.nearest(model, R, p, q + 1e-4)
    assert found.all()
    assert np.abs(got - q).max() < 1e-8
    assert (b == K.branch(model, q)).all()


def test_limits_exclude_solutions() -> None:
    tight = K.ArmModel("tight", K.arm("UR5e").d, K.arm("UR5e").a,
                       joint_limits=((-0.1, 0.1),) * 6)
    R, p = K.forward(tight, np.full(6, 0.5))
    _, found, _ = K.nearest(tight, R, p, np.zeros(6))
    assert not bool(found)


def test_a_perturbed_arm_is_not_inverted_in_closed_form() -> None:
    bent = K.arm("UR5e").perturbed(dalpha=[0, 1e-3, 0, 0, 0, 0])
    assert not bent.is_nominal_structure
    with pytest.raises(ValueError, match="nominal UR structure"):
        K.inverse(bent, np.eye(3), np.array([0.4, 0.1, 0.3]))
    # its forward kinematics differ from the nominal by about the lever × δα
    q = np.array([0.1, -1.0, 1.2, -0.4, 1.1, 0.2])
    _, p0 = K.forward(K.arm("UR5e"), q)
    _, p1 = K.forward(bent, q)
    assert 1e-5 < float(np.linalg.norm(p1 - p0)) < 2e-3


def test_unknown_model_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match="UR3e, UR5e, UR10e, UR16e, UR20, UR30"):
        K.arm("UR7")


def test_the_schema_knows_every_arm_model() -> None:
    from bsdf_instrument.config.schema import ARM_MODELS

    assert tuple(K.ARMS) == ARM_MODELS


def test_the_bench_arm_section(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The twin bench names a UR10e whose home joints reproduce the home pose (to the 0.01°
    they are written with) and fix branch 1; a typo in the model is refused at its line."""
    from bsdf_instrument.config import load_bench
    from drivers.errors import ConfigurationError
    from sequences.runner import bench_file

    bench = load_bench(bench_file(None))
    a = bench.arm
    assert a is not None and a.model.name == "UR10e" and a.branch == 1
    _, t = a.from_base(*K.forward(a.model, a.home_joints))
    assert np.linalg.norm(t - bench.geometry.home.origin) < 1e-4
    bad = tmp_path / "b.yaml"
    bad.write_text(bench_file(None).read_text().replace("model: UR10e", "model: UR10"))
    with pytest.raises(ConfigurationError, match=r"arm\.model.*did you mean 'UR10e'"):
        load_bench(bad)


def test_follow_line_keeps_a_joints_turn_and_refuses_past_a_limit() -> None:
    """A linear move turning the flange 170° about its axis twice: followed along the line,
    wrist 3 goes on to 340° (the end pose's nearest copy from the start would be −20°); from
    300°, the same turn would pass +360°: refused, with the samples reached before."""
    from bsdf_instrument.kinematics import ArmSetup, follow_line

    setup = ArmSetup(K.arm("UR10e"), home_joints=np.radians([0, -90, 90, -90, -90, 0]))
    q0 = setup.home_joints.copy()
    q_end = q0 + np.radians([0, 0, 0, 0, 0, 340])
    R0, t0 = setup.from_base(*K.forward(setup.model, q0))
    R1, t1 = setup.from_base(*K.forward(setup.model, q_end))
    # the slerp of a 340° turn takes the short way (−20°): go through 170° first
    Rm, tm = setup.from_base(*K.forward(setup.model, q0 + np.radians([0, 0, 0, 0, 0, 170])))
    a = follow_line(setup, setup.branch, R0, t0, Rm, tm, q0, step_rad=0.2, step_m=0.1)
    b = follow_line(setup, setup.branch, Rm, tm, R1, t1, a.q[-1], step_rad=0.2, step_m=0.1)
    assert a.ok and b.ok and a.limit_joint is None
    assert np.degrees(b.q[-1, 5]) == pytest.approx(340.0, abs=1e-6)
    q300 = q0 + np.radians([0, 0, 0, 0, 0, 300])
    R3, t3 = setup.from_base(*K.forward(setup.model, q300))
    R4, t4 = setup.from_base(*K.forward(setup.model, q300 + np.radians([0, 0, 0, 0, 0, 170])))
    line = follow_line(setup, setup.branch, R3, t3, R4, t4, q300, step_rad=0.2, step_m=0.1)
    assert not line.ok and 1 <= len(line.q) < len(line.s)
    assert line.limit_joint == 5  # wrist 3 would pass +360°
    assert np.degrees(line.q[:, 5]).max() <= 360.0
    far = follow_line(setup, setup.branch, R0, t0, R0, t0 + np.array([5.0, 0, 0]), q0,
                      step_rad=0.2, step_m=0.1)
    assert not far.ok and far.limit_joint is None  # out of reach, not a limit


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(MODELS), st.booleans())
def test_forward_agrees_with_the_product_of_the_link_transforms(seed: int, name: str,
                                                                 bent: bool) -> None:
    """The column-by-column forward kinematics is the last of the 4×4 :func:`joint_frames`
    products, for nominal and perturbed arms (α, a, d, θ offsets) and any leading shape."""
    rng = np.random.default_rng(seed)
    model = K.arm(name)
    if bent:
        model = model.perturbed(dalpha=rng.normal(0, 1e-2, 6), da=rng.normal(0, 1e-3, 6),
                                dd=rng.normal(0, 1e-3, 6), dtheta=rng.normal(0, 1e-2, 6))
    q = rng.uniform(-2 * math.pi, 2 * math.pi, (3, 5, 6))
    R, p = K.forward(model, q)
    T = K.joint_frames(model, q)[..., 6, :, :]
    assert R.shape == (3, 5, 3, 3) and p.shape == (3, 5, 3)
    np.testing.assert_allclose(R, T[..., :3, :3], rtol=0, atol=1e-13)
    np.testing.assert_allclose(p, T[..., :3, 3], rtol=0, atol=1e-13)
    R1, p1 = K.forward(model, q[0, 0])  # one joint vector
    np.testing.assert_allclose(R1, T[0, 0, :3, :3], rtol=0, atol=1e-13)
    np.testing.assert_allclose(p1, T[0, 0, :3, 3], rtol=0, atol=1e-13)


def test_inverse_on_branch_fk_returns_the_poses_that_verified_it() -> None:
    model = K.arm("UR10e")
    q = K.random_joints(model, 200, np.random.default_rng(4), margin=1e-3)
    R, p = K.forward(model, q)
    b = K.branch(model, q)
    sol, valid, Rq, pq = K.inverse_on_branch_fk(model, R, p, b, q6=q[:, 5])
    assert valid.all()
    Rs, ps = K.forward(model, sol)
    np.testing.assert_array_equal(Rq, Rs)
    np.testing.assert_array_equal(pq, ps)
    s2, v2 = K.inverse_on_branch(model, R, p, b, q6=q[:, 5])
    np.testing.assert_array_equal(s2, sol)
    np.testing.assert_array_equal(v2, valid)
