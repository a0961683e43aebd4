"""Joint-space checks of the arm's moves: reach, branch, joint limits, singularities, excursion.

The UR driver moves with ``movel`` (a straight line of the flange, orientation slerped): the
controller follows it with the inverse kinematics on the configuration (IK branch) the arm is
in, continuously, and cannot change branch on the way — a branch change means passing a
singularity, which stops the arm. So a sequence of flange poses is checked as the arm would
follow it (:func:`joint_path_checks`), from start joints whose branch every move keeps:

* ``joint_reach``: a target no branch reaches (out of reach): the move is impossible;
* ``branch_flip``: a target reachable only on another branch: the arm would have to flip;
* ``joint_path``: the target is reachable on the branch but a point of the straight line to it
  is not (the line leaves the branch's workspace, through a singularity or out of reach);
* ``joint_limit``: a joint, followed continuously along the path, leaves its limits (less the
  margin);
* ``singularity``: along the path the arm comes closer to a singularity than the bench's margin
  (wrist |sin q5|, elbow |sin q3|, shoulder: the wrist point's distance from the cylinder of
  radius d4 about joint 1);
* ``joint_move``: a joint turns more than the bench's bound in one move.

The path is sampled at ``path_samples`` points per move; the joints are followed by the nearest
2π copy from sample to sample. Link collisions (other than the flange and tool in the keep-out
checks) are not modelled. Vectorised; moves are processed in chunks (bounded memory).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.kinematics import (
    ArmModel,
    ArmSetup,
    forward,
    inverse,
    inverse_on_branch_fk,
    nearest_copy,
)
from bsdf_instrument.rotations import exp_map, log_map

Arr = NDArray[np.float64]
JOINT_NAMES = ("base", "shoulder", "elbow", "wrist 1", "wrist 2", "wrist 3")
JOINT_KINDS = ("joint_reach", "branch_flip", "joint_path", "joint_limit", "singularity",
               "joint_move")
#: moves per vectorised chunk
CHUNK = 2048
#: a move at most this large (rotation, translation) is a fine move — a fine-control correction
#: (the twin benches bound corrections by 1° and 10 mm): it never becomes a joint move, and its
#: joints are held to the hard limits rather than to the limits less the margin
FINE_MOVE_RAD = math.radians(1.0)
FINE_MOVE_M = 0.01
#: a straight move ending this close under the unwinding threshold may unwind in the run
#: instead (the measured characterisation and corrections shift joints by tenths of a degree):
#: the dry run checks that joint move's path too
AMBIGUITY_RAD = math.radians(2.0)


@dataclass(frozen=True)
class JointLimits:
    """``limits.joints``: the margins the bench asks for (None: that margin not checked; reach,
    branch and the joint limits themselves are always checked when the bench names an arm)."""

    wrist_min_sin: float | None = None
    elbow_min_sin: float | None = None
    shoulder_min_m: float | None = None
    max_joint_move_rad: float | None = None
    limit_margin_rad: float = 0.0
    path_samples: int = 8
    #: plan an unwinding joint move where a straight move would pass a joint limit (False: such
    #: a move is a ``joint_limit`` violation)
    unwind: bool = True

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"path_samples": self.path_samples,
                               "limit_margin_deg": math.degrees(self.limit_margin_rad),
                               "unwind": self.unwind}
        sing = {k: v for k, v in (("wrist_min_sin", self.wrist_min_sin),
                                  ("elbow_min_sin", self.elbow_min_sin),
                                  ("shoulder_min_m", self.shoulder_min_m)) if v is not None}
        if sing:
            out["singularity"] = sing
        if self.max_joint_move_rad is not None:
            out["max_joint_move_deg"] = math.degrees(self.max_joint_move_rad)
        return out


def parse_joint_limits(d: Mapping[str, Any], reader: Any) -> JointLimits:
    """``limits.joints`` through the limits reader (located errors, ranges)."""
    p = "limits.joints"

    def ranged(m: Mapping[str, Any], key: str, path: str, lo: float, hi: float) -> float | None:
        v = reader.num(m, key, path, hi=max(abs(lo), abs(hi)))
        if v is not None and not lo <= v <= hi:
            reader.fail(f"{path}.{key}", v, f"must be in [{lo:g}, {hi:g}], got {v!r}")
        return v

    top = reader.section(d, "joints")
    kw: dict[str, Any] = {}
    if "singularity" in top:
        s = reader.section(top["singularity"], "joints.singularity")
        for name in ("wrist_min_sin", "elbow_min_sin"):
            kw[name] = ranged(s, name, f"{p}.singularity", 0.0, 1.0)
        kw["shoulder_min_m"] = ranged(s, "shoulder_min_m", f"{p}.singularity", 0.0, 10.0)
    move = ranged(top, "max_joint_move_deg", p, 0.1, 720.0)
    kw["max_joint_move_rad"] = None if move is None else math.radians(move)
    kw["limit_margin_rad"] = math.radians(ranged(top, "limit_margin_deg", p, 0.0, 90.0) or 0.0)
    samples = ranged(top, "path_samples", p, 1, 1000)
    if samples is not None:
        if samples != int(samples):
            reader.fail(f"{p}.path_samples", samples, "must be an integer")
        kw["path_samples"] = int(samples)
    if "unwind" in top:
        if not isinstance(top["unwind"], bool):
            reader.fail(f"{p}.unwind", top["unwind"], "must be true or false")
        kw["unwind"] = top["unwind"]
    return JointLimits(**kw)


@dataclass(frozen=True)
class JointPathResult:
    """Per move: the flags of each check, the joints at the target (the arm's state after it),
    whether it is a joint move, and the worst values along the move's path."""

    joints: Arr  # (N, 6) rad, followed continuously
    reach: NDArray[np.bool_]  # target reachable on some branch
    on_branch: NDArray[np.bool_]  # target reachable on the arm's branch
    path_ok: NDArray[np.bool_]  # every sample of the line reachable on the branch
    limit_joint: NDArray[np.int64]  # the joint furthest past its limit (−1: none)
    limit_excess_rad: Arr  # how far past (limit − margin), ≤ 0 when inside
    wrist: Arr  # min |sin q5| along the path
    elbow: Arr  # min |sin q3|
    shoulder_m: Arr  # min r − d4
    move_joint: NDArray[np.int64]  # the joint that turns most
    move_rad: Arr  # how much
    #: the move is an unwinding joint move (``movej`` to ``joints``), not a straight line
    joint_move: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    #: the joints the move starts from (N, 6) (the previous target; the start for the first)
    start: Arr = field(default_factory=lambda: np.zeros((0, 6)))
    #: a straight move ending within :data:`AMBIGUITY_RAD` under the unwinding threshold: the
    #: joints of the unwinding joint move the run may make instead (the measured
    #: characterisation and the corrections shift the joints), NaN for the other moves
    alternative: Arr = field(default_factory=lambda: np.zeros((0, 6)))

    def joint_move_samples(self, samples: int, *, alternatives: bool = False
                           ) -> tuple[NDArray[np.int64], Arr]:
        """The joint moves' indices (K,) and their joint-interpolated path (K, S, 6) at
        ``samples`` fractions (the path a keep-out check sweeps); ``alternatives``: those of
        the unwinding moves a run may make instead of a straight move near the threshold."""
        s = np.arange(1, max(int(samples), 1) + 1) / max(int(samples), 1)
        if alternatives:
            k = np.flatnonzero(np.isfinite(self.alternative).all(axis=-1)) if len(
                self.alternative) else np.zeros(0, np.int64)
            q0, q1 = self.start[k], self.alternative[k]
        else:
            k = np.flatnonzero(self.joint_move)
            q0, q1 = self.start[k], self.joints[k]
        return k, q0[:, None] + (q1 - q0)[:, None] * s[None, :, None]


def _slerp_samples(R0: Arr, t0: Arr, w: Arr, t1: Arr, s: Arr) -> tuple[Arr, Arr]:
    """Poses at fractions ``s (S,)`` of the straight moves (R0, t0) → (R0·exp[w], t1),
    (N, S, ...); ``w (N, 3)`` is the rotation vector of each move, log(R0ᵀ·R1)."""
    Rs = R0[:, None] @ exp_map(w[:, None, :] * s[None, :, None])
    ts = t0[:, None] + (t1 - t0)[:, None] * s[None, :, None]
    return Rs, ts


_KEYS = ("joints", "reach", "on_branch", "path_ok", "limit_joint", "limit_excess", "wrist",
         "elbow", "shoulder", "move_joint", "move", "joint_move", "start", "alternative")


def _measures(model: ArmModel, q: Arr, valid: NDArray[np.bool_],
              fk: tuple[Arr, Arr] | None = None) -> tuple[Arr, Arr, Arr]:
    """Min |sin q5|, |sin q3| and shoulder distance over the samples (axis 1) of valid joints;
    ``fk``: the flange poses of ``q`` where valid, when known (the IK's verification)."""
    d4 = abs(model.d[3])
    Rf, pf = forward(model, np.where(valid[..., None], q, 0.0)) if fk is None else fk
    p05 = pf - model.d[5] * Rf[..., :, 2]
    r = np.hypot(p05[..., 0], p05[..., 1])
    inf = np.inf
    return (np.where(valid, np.abs(np.sin(q[..., 4])), inf).min(axis=1),
            np.where(valid, np.abs(np.sin(q[..., 2])), inf).min(axis=1),
            np.where(valid, r - d4, inf).min(axis=1))


def _lines(setup: ArmSetup, b: int, q_prev: Arr, R0: Arr, t0: Arr, R1: Arr, t1: Arr,
           s: Arr, lo: Arr, hi: Arr) -> dict[str, Arr]:
    """Straight moves (R0, t0) → (R1, t1) followed on branch ``b`` from ``q_prev``, in order."""
    model = setup.model
    m = len(t1)
    w = log_map(np.swapaxes(R0, -1, -2) @ R1)  # (m, 3): each move's rotation
    Rs, ts = _slerp_samples(R0, t0, w, t1, s)  # (m, S, 3, 3), (m, S, 3)
    Rb, tb = setup.to_base(Rs, ts)
    # (m, S, 6), (m, S), and the flange poses that verified them (the measures reuse them)
    q, valid, Rq, pq = inverse_on_branch_fk(model, Rb, tb, b, q6=q_prev[5])
    S = len(s)
    # follow each joint continuously: invalid samples hold the previous valid joints
    flat = q.reshape(-1, 6)
    ok = valid.reshape(-1)
    idx = np.where(ok, np.arange(len(ok)), -1)
    np.maximum.accumulate(idx, out=idx)
    seq = np.concatenate([q_prev[None], np.where(idx[:, None] >= 0, flat[np.maximum(idx, 0)],
                                                 q_prev)])
    follow = np.unwrap(seq, axis=0)[1:].reshape(m, S, 6)
    target = follow[:, -1]
    reach_any = valid[:, -1].copy()
    if not reach_any.all():  # another branch? (only where this one fails)
        bad = ~reach_any
        _, v_all = inverse(model, Rb[bad, -1], tb[bad, -1])
        reach_any[bad] = v_all.any(axis=-1)
    excess = np.maximum(lo - follow, follow - hi)  # (m, S, 6) > 0 past a limit
    # a fine move (a fine-control correction) may use the margin, not the hard limits: its
    # joints move by arcseconds, and unwinding it would put a joint move where none was planned
    fine = ((np.linalg.norm(w, axis=-1) <= FINE_MOVE_RAD)
            & (np.linalg.norm(t1 - t0, axis=-1) <= FINE_MOVE_M))
    hard = np.maximum(model.lower - follow, follow - model.upper)
    excess = np.where(fine[:, None, None], hard, excess)
    worst = excess.max(axis=1)  # (m, 6)
    wrist, elbow, shoulder = _measures(model, q, valid, (Rq, pq))
    start = np.concatenate([q_prev[None], target[:-1]])
    step = np.abs(target - start)
    return {"joints": target, "reach": reach_any, "on_branch": valid[:, -1],
            "path_ok": valid.all(axis=1),
            "limit_joint": np.where(worst.max(axis=1) > 0, worst.argmax(axis=1), -1),
            "limit_excess": worst.max(axis=1), "wrist": wrist, "elbow": elbow,
            "shoulder": shoulder, "move_joint": step.argmax(axis=1), "move": step.max(axis=1),
            "joint_move": np.zeros(m, bool), "start": start, "fine": fine,
            "alternative": np.full((m, 6), np.nan)}


def _unwound(target: Arr, lo: Arr, hi: Arr) -> Arr | None:
    """The target joints with each joint past (limit − margin) taken whole turns back inside,
    None when that does not bring every joint inside (a joint with less than a turn of range)."""
    cand = np.where(target > hi, target - 2 * np.pi * np.ceil((target - hi) / (2 * np.pi)),
                    target)
    cand = np.where(cand < lo, cand + 2 * np.pi * np.ceil((lo - cand) / (2 * np.pi)), cand)
    return cand if bool(np.all((cand >= lo) & (cand <= hi))) else None


def _near_threshold(target: Arr, lo: Arr, hi: Arr) -> Arr | None:
    """The target with each joint within :data:`AMBIGUITY_RAD` of (limit − margin) a turn back
    inside — the unwinding a run may make instead — None when no joint is that close or the
    turn back would leave the limits."""
    up = target > hi - AMBIGUITY_RAD
    down = target < lo + AMBIGUITY_RAD
    if not (up.any() or down.any()):
        return None
    cand = np.where(up, target - 2 * np.pi, np.where(down, target + 2 * np.pi, target))
    return cand if bool(np.all((cand >= lo) & (cand <= hi))) else None


def _joint_move(model: ArmModel, q_from: Arr, q_to: Arr, s: Arr, lo: Arr, hi: Arr
                ) -> dict[str, Arr]:
    """One joint-interpolated move q_from → q_to, as the one-row arrays of :func:`_lines` (its
    joints are linear in time, so their extremes are the two ends)."""
    qs = q_from[None, None] + (q_to - q_from)[None, None] * s[None, :, None]  # (1, S, 6)
    valid = np.ones(qs.shape[:2], bool)
    wrist, elbow, shoulder = _measures(model, qs, valid)
    step = np.abs(q_to - q_from)
    return {"joints": q_to[None], "reach": np.ones(1, bool), "on_branch": np.ones(1, bool),
            "path_ok": np.ones(1, bool), "limit_joint": np.array([-1]),
            "limit_excess": np.array([float(np.max(np.maximum(
                np.maximum(lo - q_from, q_from - hi), np.maximum(lo - q_to, q_to - hi))))]),
            "wrist": wrist, "elbow": elbow, "shoulder": shoulder,
            "move_joint": np.array([int(step.argmax())]), "move": np.array([float(step.max())]),
            "joint_move": np.ones(1, bool), "start": q_from[None],
            "alternative": np.full((1, 6), np.nan)}


def _home_copy(target: Arr, home: Arr, lo: Arr, hi: Arr) -> Arr | None:
    """The target joints each at the turn nearest the home joints' (inside the limits less the
    margin), None when that is where they are already or cannot be inside."""
    cand = _unwound(nearest_copy(target, home), lo, hi)
    return None if cand is None or np.allclose(cand, target, atol=1e-9) else cand


def joint_path_checks(setup: ArmSetup, jl: JointLimits, R_s1: Arr, t_s1: Arr,
                      q_start: Arr, home_turns: NDArray[np.bool_] | None = None
                      ) -> JointPathResult:
    """Follow the flange poses ``R_s1 (N,3,3)``, ``t_s1 (N,3)`` (S2 in S1, in motion order)
    from the joints ``q_start (6,)`` on the start joints' branch: straight-line moves, except

    * where a straight move would take a joint past its limit (less the margin) and the same
      pose with that joint a whole turn back is inside: that move is planned as an unwinding
      joint move (``movej``, joint-interpolated) to those joints;
    * where ``home_turns[k]`` (the park move before an acquisition) and a joint would end a
      turn away from the home joints' turn: a joint move to the pose with every joint at the
      home turn, so an acquisition starts unwound whatever the calibration's moves wound up;

    and the following moves go on from the joint move's joints."""
    model = setup.model
    b = setup.branch if q_start is None else int(_branch(setup, q_start))
    n = len(t_s1)
    S = max(int(jl.path_samples), 1)
    s = np.arange(1, S + 1) / S
    lo = model.lower + jl.limit_margin_rad
    hi = model.upper - jl.limit_margin_rad
    out: dict[str, list[Arr]] = {k: [] for k in _KEYS}
    q_prev = np.asarray(q_start, float).copy()
    R_prev, t_prev = setup.from_base(*forward(model, q_prev))
    c = 0
    while c < n:
        R1 = np.asarray(R_s1[c:c + CHUNK], float)
        t1 = np.asarray(t_s1[c:c + CHUNK], float)
        R0 = np.concatenate([R_prev[None], R1[:-1]])
        t0 = np.concatenate([t_prev[None], t1[:-1]])
        part = _lines(setup, b, q_prev, R0, t0, R1, t1, s, lo, hi)
        # the first straight move that a whole turn of a joint would bring inside its limits,
        # or a park move that ends wound
        usable = part["on_branch"] & part["path_ok"] & ~part["fine"]
        cand = usable & (part["limit_excess"] > 0)
        if home_turns is not None:
            cand |= usable & np.asarray(home_turns[c:c + CHUNK], bool)
        k, unwind = len(t1), None
        for j in np.flatnonzero(cand) if jl.unwind else ():
            if home_turns is not None and home_turns[c + j]:
                unwind = _home_copy(part["joints"][j], setup.home_joints, lo, hi)
            if unwind is None and part["limit_excess"][j] > 0:
                unwind = _unwound(part["joints"][j], lo, hi)
            if unwind is not None:
                k = int(j)
                break
        # straight moves ending just under the threshold: the unwinding a run may make instead
        near = usable[:k] & (part["limit_excess"][:k] > -AMBIGUITY_RAD) & \
            (part["limit_excess"][:k] <= 0)
        for j in np.flatnonzero(near) if jl.unwind else ():
            alt = _near_threshold(part["joints"][j], lo, hi)
            if alt is not None:
                part["alternative"][j] = alt
        for key in _KEYS:
            out[key].append(part[key][:k])
        if unwind is None:
            q_prev = part["joints"][-1]
            R_prev, t_prev = R1[-1], t1[-1]
            c += len(t1)
            continue
        jm = _joint_move(model, part["start"][k], unwind, s, lo, hi)
        for key in _KEYS:
            out[key].append(jm[key])
        q_prev = unwind
        R_prev, t_prev = R1[k], t1[k]
        c += k + 1
    six = ("joints", "start", "alternative")
    cat = {k: (np.concatenate(v) if v else np.zeros((0, 6) if k in six else 0))
           for k, v in out.items()}
    return JointPathResult(cat["joints"], cat["reach"].astype(bool),
                           cat["on_branch"].astype(bool), cat["path_ok"].astype(bool),
                           cat["limit_joint"].astype(np.int64), cat["limit_excess"],
                           cat["wrist"], cat["elbow"], cat["shoulder"],
                           cat["move_joint"].astype(np.int64), cat["move"],
                           cat["joint_move"].astype(bool), cat["start"], cat["alternative"])


def _branch(setup: ArmSetup, q: Arr) -> int:
    from bsdf_instrument.kinematics import branch

    return int(branch(setup.model, np.asarray(q, float)))


def branch_text(b: int) -> str:
    """Branch ``b`` by its bits (the roots of :func:`bsdf_instrument.kinematics.inverse`)."""
    return f"IK branch {b} (shoulder {b >> 2}, wrist {(b >> 1) & 1}, elbow {b & 1})"
