"""The faster keep-out and overlap checks agree with the plain computations they replace.

``_reference_sweep`` is the sweep as first written (every sample and tool point placed in S0,
3-D point-to-segment distances to the arm's two end positions); the shipped
:func:`~bsdf_instrument.limits.sweep_clearances` works in the arm plane's coordinates. The
overlap check samples each move by its own extent; a dense sampling of the same move bounds it.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument import so3
from bsdf_instrument.dryrun import nominal_characterisation
from bsdf_instrument.limits import (
    OVERLAP_MAX_LEVEL,
    SafetyLimits,
    _ArmPlane,
    _in_sector,
    _wrap,
    arm_direction,
    overlap_clearance,
    overlap_fractions,
    overlap_samples,
    sweep_clearance,
)

from .bench import LIMITS_FILE, make_geometry

CHAR = nominal_characterisation(make_geometry())
LIMITS = SafetyLimits.from_dict(LIMITS_FILE)


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def _reference_sweep(limits, char, R3, o3, fo, b0, b1):
    """The sweep clearance as first written, pose by pose in S0."""
    keep = limits.keep_out
    plane = _ArmPlane.of(keep, char)
    length = float(np.max(np.linalg.norm(fo - o3, axis=-1)))
    n_tool = int(min(400, max(2, math.ceil(8 * length / keep.clearance_m) + 1)))
    tool_s = np.linspace(0.0, 1.0, n_tool)
    half = 0.5 * length / (n_tool - 1)
    radius = np.concatenate([
        np.where(tool_s < 1.0, keep.tool_radius_m + half,
                 max(keep.flange_radius_m, keep.tool_radius_m + half)),
        np.full(len(limits.sample.local_points()), limits.sample.cover_radius())])
    out = []
    for R, o, f, a, b in zip(R3, o3, fo, b0, b1, strict=True):
        th0 = plane.angle(arm_direction(char, np.array(a)))
        th1 = plane.angle(arm_direction(char, np.array(b)))
        span = (b - a) + _wrap((th1 - th0) - (b - a))
        p = np.concatenate([o + tool_s[:, None] * (f - o), limits.sample.local_points() @ R.T + o])
        q = p - plane.base
        h = q @ plane.axis
        x, y = q @ plane.e1, q @ plane.e2
        rho = np.hypot(x, y)
        radial = np.maximum.reduce([keep.arm_inner_radius_m - rho,
                                    rho - keep.arm_outer_radius_m, np.zeros_like(rho)])
        sign = -1.0 if span < 0 else 1.0
        u = np.mod(sign * (np.arctan2(y, x) - th0), 2 * np.pi)
        inside = (u <= abs(span)) | (abs(span) >= 2 * np.pi)

        def seg(th):
            d = np.cos(th) * plane.e1 + np.sin(th) * plane.e2
            return (plane.base + keep.arm_inner_radius_m * d,
                    plane.base + keep.arm_outer_radius_m * d)

        ends = np.minimum(_segment_distance(p, *seg(th0)), _segment_distance(p, *seg(th1)))
        d = np.where(inside, np.hypot(radial, h), ends) - radius
        out.append(d.min() - keep.clearance_m - plane.cone_m)
    return np.array(out)


def _poses(seed: int, n: int):
    """Random S3 poses near the arm's plane (some colliding), flanges behind them."""
    rng = np.random.default_rng(seed)
    R3 = Rotation.random(n, rng).as_matrix()
    o3 = rng.uniform(-0.5, 0.5, (n, 3)) * [1, 1, 0.3]
    fo = o3 - 0.25 * R3[:, :, 2] + rng.normal(0, 0.02, (n, 3))
    b0, b1 = np.radians(rng.uniform(-170, 175, (2, n)))
    return R3, o3, fo, b0, b1


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_sweep_in_plane_coordinates_agrees_with_the_3d_reference(seed: int) -> None:
    R3, o3, fo, b0, b1 = _poses(seed, 16)
    got = sweep_clearance(LIMITS, CHAR, R3, o3, fo, b0, b1)
    ref = _reference_sweep(LIMITS, CHAR, R3, o3, fo, b0, b1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_the_sweep_agrees_on_held_poses_and_both_signs() -> None:
    R3, o3, fo, b0, _ = _poses(3, 400)
    got = sweep_clearance(LIMITS, CHAR, R3, o3, fo, b0, b0)
    ref = _reference_sweep(LIMITS, CHAR, R3, o3, fo, b0, b0)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert (got < 0).any() and (got > 0).any()  # both verdicts exercised


def _dense_overlap(limits, char, Ra, ta, Rb, tb, b0, b1, samples: int = 400):
    """The least held-pose sweep clearance over ``samples`` poses of each straight move: an
    upper estimate of the true clearance (a lower bound only up to its own tiny step)."""
    out = []
    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    for k in range(len(ta)):
        s = np.linspace(0.0, 1.0, samples)
        rel = so3.matrix_to_rotvec(Ra[k].T @ Rb[k])
        Rs = Ra[k] @ so3.rotvec_to_matrix(s[:, None] * rel)
        ts = ta[k] + s[:, None] * (tb[k] - ta[k])
        R2 = R1 @ Rs
        fo = ts @ R1.T + o1
        c = sweep_clearance(limits, char, R2 @ char.tool.rotation, fo + R2 @ char.tool.origin,
                            fo, np.full(samples, b0[k]), np.full(samples, b1[k]))
        out.append(c.min())
    return np.array(out)


def _moves(seed: int, n: int, scale: float):
    rng = np.random.default_rng(seed)
    Ra = Rotation.random(n, rng).as_matrix()
    rel = rng.normal(0, scale, (n, 3))
    Rb = Ra @ so3.rotvec_to_matrix(rel)
    ta = rng.uniform(-0.3, 0.3, (n, 3)) + np.array([0, 0.8, 0.6])
    tb = ta + rng.normal(0, scale / 2, (n, 3))
    b0 = np.radians(rng.uniform(-60, 60, n))
    b1 = b0 + np.radians(rng.normal(0, 20, n))
    return Ra, ta, Rb, tb, b0, b1


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.002, 0.05, 0.3]))
def test_overlap_clearance_is_a_lower_bound_of_a_dense_sampling(seed: int, scale: float) -> None:
    """Moves short and long: each move's own sampling never claims more clearance than 400
    poses along it show (a sound bound), and a short move's bound is within its allowance."""
    Ra, ta, Rb, tb, b0, b1 = _moves(seed, 6, scale)
    got = overlap_clearance(LIMITS, CHAR, Ra, ta, Rb, tb, b0, b1)
    dense = _dense_overlap(LIMITS, CHAR, Ra, ta, Rb, tb, b0, b1)
    assert np.all(got <= dense + 1e-12)
    assert np.all(got >= dense - LIMITS.keep_out.clearance_m / 2 - 1e-12) or scale > 0.01


def test_a_collision_between_two_samples_of_a_move_is_still_refused() -> None:
    """A short translation of the flange past the arm whose flange ball grazes the arm a third
    of the way along: every pose the check samples (the ends, the halvings down to 2^-5, the
    fixed count) is clear, the pose between them is not. The half-step allowance refuses it."""
    keep = LIMITS.keep_out
    tool_only = SafetyLimits(keep_out=keep)
    R1, o1 = CHAR.s1_in_s0.rotation, CHAR.s1_in_s0.origin
    b = np.radians(90.0)  # the arm along −y of S0, radii 0.1..0.8 m, in the plane z = 0
    reach = keep.flange_radius_m + keep.clearance_m  # the flange ball's keep-out radius
    z = reach - 5e-8  # over the arm's line, 50 nm too close
    length = 0.4 * keep.clearance_m
    fa, fb = (np.array([x, -0.5, z]) for x in (-length / 3, 2 * length / 3))  # S0; x = 0 at 1/3
    ta, tb = R1.T @ (fa - o1), R1.T @ (fb - o1)
    I3 = np.eye(3)[None]

    def held(s):  # the held-pose clearance at fraction s of the move
        fo = fa + s * (fb - fa)
        return sweep_clearance(tool_only, CHAR, R1 @ CHAR.tool.rotation,
                               fo + R1 @ CHAR.tool.origin, fo, b, b)[0]

    fractions = np.concatenate([overlap_fractions(k) for k in range(OVERLAP_MAX_LEVEL + 1)]
                               + [np.linspace(0, 1, overlap_samples(length, keep.clearance_m))])
    assert all(held(s) > 0 for s in fractions)  # every sampled pose is clear
    assert held(1 / 3) < 0  # the pose between them is not
    got = overlap_clearance(tool_only, CHAR, I3, ta[None], I3, tb[None], b, b)[0]
    dense = _dense_overlap(tool_only, CHAR, I3, ta[None], I3, tb[None], [b], [b], 3001)[0]
    assert dense < 0
    assert got < 0  # refused: the robot and the stage move in sequence
    assert got <= dense


def test_a_short_move_next_to_a_long_one_is_not_refused_for_its_coarser_sampling() -> None:
    """Each move is sampled by its own need (its ends first, halving the step while its bound
    fails and its samples are clear); one still failing with clear samples is sampled again at
    the longest move's count, so it passes whenever sampling every move at that count (the
    check as first written) passes it."""
    Ra, ta, Rb, tb, b0, b1 = _moves(5, 40, 0.05)
    Ra[0], Rb[0] = np.eye(3), np.eye(3)
    ta[0], tb[0] = [0.0, 0.8, 0.6], [0.4, 0.8, 0.6]  # the long move sets the count
    # a short move over the arm (β = 90°) clear by 1 mm: less than its two ends' allowance,
    # more than the longest count's
    keep = LIMITS.keep_out
    R1, o1 = CHAR.s1_in_s0.rotation, CHAR.s1_in_s0.origin
    z, half = keep.flange_radius_m + keep.clearance_m + 1e-3, 0.2 * keep.clearance_m
    Ra[1], Rb[1] = np.eye(3), np.eye(3)
    ta[1], tb[1] = (R1.T @ (np.array([x, -0.5, z]) - o1) for x in (-half, half))
    b0[1] = b1[1] = np.radians(90.0)
    got = overlap_clearance(LIMITS, CHAR, Ra, ta, Rb, tb, b0, b1)
    for k in range(len(ta)):
        alone = overlap_clearance(LIMITS, CHAR, Ra[[0, k]], ta[[0, k]], Rb[[0, k]], tb[[0, k]],
                                  b0[[0, k]], b1[[0, k]])[1]
        assert got[k] == alone  # a move's bound does not depend on the other short moves
    # every move at the longest count, as first written: never passes one that this refuses
    ref = _uniform_overlap(LIMITS, CHAR, Ra, ta, Rb, tb, b0, b1)
    assert not np.any((ref >= 0) & (got < 0))
    assert got[1] >= 0 and overlap_samples(2 * half, keep.clearance_m) == 2
    assert np.all(got <= _dense_overlap(LIMITS, CHAR, Ra, ta, Rb, tb, b0, b1) + 1e-12)


def _uniform_overlap(limits, char, Ra, ta, Rb, tb, b0, b1):
    """The overlap bound with every move sampled at the longest move's count."""
    rel = so3.matrix_to_rotvec(np.swapaxes(Ra, -1, -2) @ Rb)
    extent = float(np.max(np.linalg.norm(limits.sample.local_points(), axis=-1)))
    travel = (np.linalg.norm(tb - ta, axis=-1)
              + (np.linalg.norm(char.tool.origin) + extent) * np.linalg.norm(rel, axis=-1))
    S = int(overlap_samples(travel.max(), limits.keep_out.clearance_m))
    out = []
    for k in range(len(ta)):
        s = np.linspace(0.0, 1.0, S)
        Rs = Ra[k] @ so3.rotvec_to_matrix(s[:, None] * rel[k])
        ts = ta[k] + s[:, None] * (tb[k] - ta[k])
        R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
        R2 = R1 @ Rs
        fo = ts @ R1.T + o1
        c = sweep_clearance(limits, char, R2 @ char.tool.rotation, fo + R2 @ char.tool.origin,
                            fo, np.full(S, b0[k]), np.full(S, b1[k]))
        out.append(c.min() - 0.5 * travel[k] / (S - 1))
    return np.array(out)


def test_the_sweep_agrees_at_the_sector_test_s_edge_spans() -> None:
    """Spans where the sector test changes form (0, π/2, π, 2π and beyond, either sense)."""
    R3, o3, fo, b0, _ = _poses(11, 64)
    eps = 1e-9
    for d in (0.0, eps, math.pi / 2 - eps, math.pi / 2, math.pi / 2 + eps, math.pi - eps,
              math.pi, math.pi + eps, 2 * math.pi - eps, 2 * math.pi, 3 * math.pi):
        for sense in (1.0, -1.0):
            b1 = b0 + sense * d
            got = sweep_clearance(LIMITS, CHAR, R3, o3, fo, b0, b1)
            ref = _reference_sweep(LIMITS, CHAR, R3, o3, fo, b0, b1)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, err_msg=f"{d} {sense}")


def test_the_sector_test_is_the_angular_definition() -> None:
    """Points at every 1° against sectors from every start, of spans 0..400°, either sense:
    inside exactly when the angle from the start, in the sweep's sense, is at most the span
    (points within 1e-9 rad of an edge left out: a rounding decides those); a sector of zero
    span does not take in the opposite ray."""
    phi = np.radians(np.arange(0.0, 360.0, 1.0)) + 0.25e-3
    x, y = np.cos(phi), np.sin(phi)
    for start in np.radians([0.0, 37.0, 180.0, 300.5]):
        for span_deg in (0, 10, 89, 90, 91, 179, 180, 181, 270, 359, 360, 400):
            for sense in (1.0, -1.0):
                span = math.radians(span_deg)
                end = start + sense * span
                along0, perp0 = x * math.cos(start) + y * math.sin(start), \
                    y * math.cos(start) - x * math.sin(start)
                along1, perp1 = x * math.cos(end) + y * math.sin(end), \
                    y * math.cos(end) - x * math.sin(end)
                got = _in_sector(sense * perp0, sense * perp1, along0 + along1,
                                 np.full_like(x, span))
                u = np.mod(sense * (phi - start), 2 * np.pi)
                want = (u <= span) | (span >= 2 * np.pi)
                edge = (np.minimum(u, 2 * np.pi - u) < 1e-9) | (np.abs(u - span) < 1e-9)
                assert np.array_equal(got[~edge], want[~edge]), (start, span_deg, sense)
    # the degenerate sector (zero span) exactly on its ray, and on the opposite ray
    zero = np.zeros(2)
    assert _in_sector(zero, zero, np.array([1.0, -1.0]), zero).tolist() == [True, False]
