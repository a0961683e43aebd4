"""Kinematics of UR e-Series arms: forward and closed-form inverse kinematics (all eight
branches), the branch nearest the current joints, joint limits and singularity measures.

Convention: standard (distal) DH as Universal Robots publishes it, T_i = Rz(θ_i + offset_i) ·
Tz(d_i) · Tx(a_i) · Rx(α_i), base frame of the controller (``base``, z up along joint 1), flange
frame at the end (``tool0``: the tool flange, without a TCP). Angles rad, lengths m. Nominal
parameters from UR's DH page and its ROS 2 description (``default_kinematics.yaml``,
``joint_limits.yaml``); see ``docs/model.md``.

The inverse is the closed form of Hawkins (2013) rederived for this convention (see
:func:`inverse`): joint 1 from the wrist point p05 (two roots), joints 5, 6 and the sum
θ2+θ3+θ4 from the orientation in frame 1 (a ZYZ decomposition, two roots of θ5), joints 2 and 3
from the planar two-link arm (two roots of θ3). Every candidate is verified by the forward
kinematics, so a pose out of reach gives no solution rather than an approximate one. The closed
form holds for the *nominal* structure only (α exactly 0 or ±π/2); a perturbed arm (the twin's)
is evaluated with :func:`forward` on its own parameters.

Everything is vectorised over leading axes: ``q (..., 6)``, poses ``R (..., 3, 3)``, ``p (..., 3)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument.rotations import exp_map, log_map

Arr = NDArray[np.float64]

#: a candidate is a solution when its forward kinematics reproduce the pose this closely
SOLUTION_TOL_M = 1e-9
SOLUTION_TOL_RAD = 1e-9
#: |sin θ5| below this: the wrist is singular and θ6 is taken from the caller (``q6``)
WRIST_EPS = 1e-10
N_BRANCHES = 8
#: a joint this close to its limit counts as inside (a solution's rounding, not a violation)
LIMIT_TOL_RAD = 1e-9


@dataclass(frozen=True)
class ArmModel:
    """One arm's DH parameters (six joints), joint limits and speeds.

    ``alpha`` and ``theta_offset`` default to the UR structure; a perturbed arm (per-unit
    calibration, the twin) replaces any of them with :meth:`perturbed`.
    """

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...] = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    theta_offset: tuple[float, ...] = (0.0,) * 6
    #: (lower, upper) per joint, rad: ±360° (the elbow ±180°, as UR's ROS description)
    joint_limits: tuple[tuple[float, float], ...] = field(default_factory=lambda: tuple(
        (-2 * math.pi, 2 * math.pi) if j != 2 else (-math.pi, math.pi) for j in range(6)))
    max_speed_rad_s: tuple[float, ...] = (math.pi,) * 6
    max_effort_nm: tuple[float, ...] = (150.0,) * 6
    payload_kg: float = 5.0
    reach_m: float = 0.85

    def __post_init__(self) -> None:
        for name in ("d", "a", "alpha", "theta_offset", "max_speed_rad_s", "max_effort_nm"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 6 or not all(math.isfinite(x) for x in v):
                raise ValueError(f"arm {self.name}: {name} needs 6 finite numbers, got {v}")
            object.__setattr__(self, name, v)
        lims = tuple((float(lo), float(hi)) for lo, hi in self.joint_limits)
        if len(lims) != 6 or any(not lo < hi for lo, hi in lims):
            raise ValueError(f"arm {self.name}: joint_limits needs 6 (lower < upper) pairs")
        object.__setattr__(self, "joint_limits", lims)

    @property
    def lower(self) -> Arr:
        return np.array([lo for lo, _ in self.joint_limits])

    @property
    def upper(self) -> Arr:
        return np.array([hi for _, hi in self.joint_limits])

    def perturbed(self, *, dd: ArrayLike = 0.0, da: ArrayLike = 0.0, dalpha: ArrayLike = 0.0,
                  dtheta: ArrayLike = 0.0) -> ArmModel:
        """This arm with per-joint DH offsets added (m, m, rad, rad)."""
        def add(base: tuple[float, ...], delta: ArrayLike) -> tuple[float, ...]:
            return tuple((np.asarray(base) + np.broadcast_to(np.asarray(delta, float), 6)
                          ).tolist())

        return replace(self, d=add(self.d, dd), a=add(self.a, da),
                       alpha=add(self.alpha, dalpha), theta_offset=add(self.theta_offset, dtheta))

    @property
    def is_nominal_structure(self) -> bool:
        """Whether the closed-form inverse applies (the UR structure, exactly)."""
        nominal = ArmModel("x", self.d, self.a)
        return (self.alpha == nominal.alpha and self.theta_offset == nominal.theta_offset
                and self.a[0] == self.a[3] == self.a[4] == self.a[5] == 0.0
                and self.d[1] == self.d[2] == 0.0)


def _ur(name: str, d1: float, a2: float, a3: float, d4: float, d5: float, d6: float,
        speeds_deg_s: tuple[float, ...], efforts: tuple[float, ...], payload: float,
        reach: float) -> ArmModel:
    return ArmModel(name, (d1, 0.0, 0.0, d4, d5, d6), (0.0, a2, a3, 0.0, 0.0, 0.0),
                    max_speed_rad_s=tuple(math.radians(s) for s in speeds_deg_s),
                    max_effort_nm=efforts, payload_kg=payload, reach_m=reach)


#: the e-Series and UR20/UR30 nominal models (UR's DH table; speeds and efforts from UR's
#: ROS 2 description joint_limits.yaml; payload and reach from the datasheets)
ARMS: dict[str, ArmModel] = {m.name: m for m in (
    _ur("UR3e", 0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921,
        (180, 180, 180, 360, 360, 360), (54, 54, 28, 9, 9, 9), 3.0, 0.5),
    _ur("UR5e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996,
        (180,) * 6, (150, 150, 150, 28, 28, 28), 5.0, 0.85),
    _ur("UR10e", 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655,
        (120, 120, 180, 180, 180, 180), (330, 330, 150, 54, 54, 54), 12.5, 1.3),
    _ur("UR16e", 0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655,
        (120, 120, 180, 180, 180, 180), (330, 330, 150, 54, 54, 54), 16.0, 0.9),
    _ur("UR20", 0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543,
        (120, 120, 150, 210, 210, 210), (738, 738, 433, 107, 107, 107), 20.0, 1.75),
    _ur("UR30", 0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543,
        (120, 120, 150, 210, 210, 210), (738, 738, 433, 107, 107, 107), 30.0, 1.3),
)}


@dataclass(frozen=True, eq=False)
class ArmSetup:
    """The bench's arm: its model, where its base frame sits in S1 (the robot frame the SMRs
    define; identity when S1 is the controller's base), and the payload on the flange (the
    sample and its holder: mass, centre of mass in the flange frame S2) for the joint
    compliance of the twin's arm."""

    model: ArmModel
    base_in_s1_rotation: Arr = field(default_factory=lambda: np.eye(3))
    base_in_s1_origin: Arr = field(default_factory=lambda: np.zeros(3))
    payload_kg: float = 0.0
    payload_cog_m: Arr = field(default_factory=lambda: np.zeros(3))
    #: joints at the home pose (rad): their branch is the one every linear move keeps
    home_joints: Arr = field(default_factory=lambda: np.zeros(6))

    @cached_property
    def branch(self) -> int:
        """The IK branch of the home joints (a linear move never leaves it): one forward
        kinematics, once."""
        return int(branch(self.model, self.home_joints))

    def to_base(self, R_s1: ArrayLike, t_s1: ArrayLike) -> tuple[Arr, Arr]:
        """Flange poses S2 in S1 → in the arm's base frame."""
        Rb, ob = self.base_in_s1_rotation, self.base_in_s1_origin
        R = np.asarray(R_s1, float)
        t = np.asarray(t_s1, float)
        return Rb.T @ R, (t - ob) @ Rb

    def from_base(self, R_b: ArrayLike, t_b: ArrayLike) -> tuple[Arr, Arr]:
        """Flange poses in the arm's base frame → S2 in S1."""
        Rb, ob = self.base_in_s1_rotation, self.base_in_s1_origin
        return Rb @ np.asarray(R_b, float), np.asarray(t_b, float) @ Rb.T + ob

    def joints(self, R_s1: ArrayLike, t_s1: ArrayLike, current: ArrayLike
               ) -> tuple[Arr, NDArray[np.bool_], NDArray[np.int64]]:
        """:func:`nearest` for flange poses given in S1."""
        R, t = self.to_base(R_s1, t_s1)
        return nearest(self.model, R, t, current)

    def branch_joints(self, R_s1: ArrayLike, t_s1: ArrayLike, current: ArrayLike | None = None
                      ) -> tuple[Arr, NDArray[np.bool_]]:
        """:func:`on_branch` for flange poses given in S1, on the home joints' branch, each
        joint the copy nearest ``current`` (the home joints by default): the controller's
        joints for the commands."""
        R, t = self.to_base(R_s1, t_s1)
        cur = self.home_joints if current is None else current
        return on_branch(self.model, R, t, self.branch,
                         np.broadcast_to(cur, (*np.shape(t)[:-1], 6)))


def arm(name: str) -> ArmModel:
    """The nominal model named ``name`` (ValueError listing the known ones)."""
    try:
        return ARMS[name]
    except KeyError:
        raise ValueError(f"unknown arm model {name!r}; known: {', '.join(ARMS)}") from None


# --- forward ---------------------------------------------------------------------------------
def link_transforms(model: ArmModel, q: ArrayLike) -> Arr:
    """T_{i-1,i} of the six links for joints ``q (..., 6)``: ``(..., 6, 4, 4)``."""
    q = np.asarray(q, float)
    th = q + np.asarray(model.theta_offset)
    ct, st = np.cos(th), np.sin(th)
    al = np.asarray(model.alpha)
    ca, sa = np.cos(al), np.sin(al)
    a, d = np.asarray(model.a), np.asarray(model.d)
    T = np.zeros((*q.shape, 4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def joint_frames(model: ArmModel, q: ArrayLike) -> Arr:
    """T_{0,i} for i = 0..6 (base, then after each joint): ``(..., 7, 4, 4)``."""
    L = link_transforms(model, q)
    out = np.empty((*L.shape[:-3], 7, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    for i in range(6):
        out[..., i + 1, :, :] = out[..., i, :, :] @ L[..., i, :, :]
    return out


def forward(model: ArmModel, q: ArrayLike) -> tuple[Arr, Arr]:
    """Flange pose in the base frame for joints ``q (..., 6)``: ``(R (..., 3, 3), p (..., 3))``.

    The product of :func:`link_transforms` (the last of :func:`joint_frames`), composed column
    by column: link i turns the frame's x, y columns by θ_i about its z, moves the origin by
    d_i along z and a_i along the new x, then turns y, z by α_i about x: no 4×4 products and
    no array of every frame (the safety checks verify ~10⁶ IK solutions on a large run; inside
    the joint-path check it took 0.2 s of CPU for 50 000 moves × 8 samples, the 4×4 products
    1.8 s)."""
    q = np.asarray(q, float)
    th = q + np.asarray(model.theta_offset)
    ct, st = np.cos(th), np.sin(th)
    zero = np.zeros(q.shape[:-1])
    X = Y = Z = p = np.empty(0)
    for i in range(6):
        c, s = ct[..., i, None], st[..., i, None]
        if i == 0:  # the base frame is the identity
            X = np.stack([ct[..., 0], st[..., 0], zero], -1)
            Y = np.stack([-st[..., 0], ct[..., 0], zero], -1)
            Z = np.broadcast_to(np.array([0.0, 0.0, 1.0]), X.shape)
            p = model.a[0] * X + model.d[0] * Z
        else:
            X, Y = X * c + Y * s, Y * c - X * s
            p = p + model.d[i] * Z + model.a[i] * X
        al = model.alpha[i]
        if al != 0.0:
            ca, sa = math.cos(al), math.sin(al)
            Y, Z = Y * ca + Z * sa, Z * ca - Y * sa
    return np.stack([X, Y, Z], -1), p


# --- inverse ---------------------------------------------------------------------------------
def _wrap(x: Arr) -> Arr:
    """Angles into (−π, π]."""
    return np.pi - np.mod(np.pi - x, 2 * np.pi)


def _check_structure(model: ArmModel) -> None:
    """ValueError unless the closed form applies to ``model`` (cached per model)."""
    if not _nominal(model):
        raise ValueError(f"arm {model.name}: the closed-form inverse needs the nominal UR "
                         "structure (α = π/2, 0, 0, π/2, −π/2, 0, no θ offsets)")


def _solve(model: ArmModel, R: Arr, p: Arr, q6: Arr, shoulder: Arr, wrist: Arr, elbow: Arr
           ) -> tuple[Arr, NDArray[np.bool_]]:
    """The closed form on the branches given by the bits (0/1 arrays broadcast with the poses
    ``R (..., 3, 3)``, ``p (..., 3)``, ``q6 (...)``): ``(q (..., 6), candidate (...))``, not
    yet verified (:func:`_solve_verified`)."""
    d1, d4, d5, d6 = model.d[0], model.d[3], model.d[4], model.d[5]
    a2, a3 = model.a[1], model.a[2]
    p05 = p - d6 * R[..., :, 2]
    r = np.hypot(p05[..., 0], p05[..., 1])
    psi = np.arctan2(p05[..., 1], p05[..., 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.arcsin(np.clip(d4 / r, -1.0, 1.0))
    ok = r >= abs(d4)
    # joint 1: p05·(sin θ1, −cos θ1, 0) = d4 → θ1 = ψ + asin(d4/r) or ψ + π − asin(d4/r)
    th1 = np.where(shoulder == 0, psi + s, psi + np.pi - s)
    c1, s1 = np.cos(th1), np.sin(th1)
    # R16 = R01ᵀ·R with R01 = Rz(θ1)·Rx(π/2); R16 = Rz(θ2+θ3+θ4)·Ry(−θ5)·Rz(θ6)
    r0 = c1[..., None] * R[..., 0, :] + s1[..., None] * R[..., 1, :]
    r1 = R[..., 2, :]
    r2 = s1[..., None] * R[..., 0, :] - c1[..., None] * R[..., 1, :]
    # |sin θ5| from the third row (exact near 0, where acos of R16[2,2] loses half the digits)
    h = np.hypot(r2[..., 0], r2[..., 1])
    sign = np.where(wrist == 0, 1.0, -1.0)  # θ5 = ±atan2(h, R16[2,2])
    th5 = sign * np.arctan2(h, r2[..., 2])
    sing = h < WRIST_EPS
    th6 = np.where(sing, q6, np.arctan2(-sign * r2[..., 1], sign * r2[..., 0]))
    # θ234 from M = R16·Rz(−θ6)·Ry(θ5) = Rz(θ234) (uniform, also at the singularity)
    c6, s6, c5, s5 = np.cos(th6), np.sin(th6), np.cos(th5), np.sin(th5)
    m00 = (r0[..., 0] * c6 - r0[..., 1] * s6) * c5 - r0[..., 2] * s5
    m10 = (r1[..., 0] * c6 - r1[..., 1] * s6) * c5 - r1[..., 2] * s5
    th234 = np.arctan2(m10, m00)
    # frame 4's origin in frame 1, then the planar arm of a2, a3
    px, pz = -d6 * s5, d5  # p46 = (−d6 sin θ5, d6 cos θ5, d5) in frame 4 (its y lies along z1)
    c234, s234 = np.cos(th234), np.sin(th234)
    pp = p - np.array([0.0, 0.0, d1])
    x = c1 * pp[..., 0] + s1 * pp[..., 1] - (c234 * px + s234 * pz)
    y = pp[..., 2] - (s234 * px - c234 * pz)
    with np.errstate(invalid="ignore"):
        c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
    ok = ok & (np.abs(c3) <= 1.0 + 1e-12)
    th3 = np.where(elbow == 0, 1.0, -1.0) * np.arccos(np.clip(c3, -1.0, 1.0))
    th2 = np.arctan2(y, x) - np.arctan2(a3 * np.sin(th3), a2 + a3 * np.cos(th3))
    th4 = th234 - th2 - th3
    lead = np.broadcast_shapes(th1.shape, th2.shape, th5.shape, th6.shape)
    q = _wrap(np.stack([np.broadcast_to(v, lead) for v in (th1, th2, th3, th4, th5, th6)],
                       axis=-1))
    ok = np.broadcast_to(ok, lead)
    q = np.where(ok[..., None], q, 0.0)
    return q, ok


def _solve_verified(model: ArmModel, R: Arr, p: Arr, q6: Arr, shoulder: Arr, wrist: Arr,
                    elbow: Arr) -> tuple[Arr, NDArray[np.bool_], Arr, Arr]:
    """:func:`_solve` and the verification of its candidates: ``(q, valid, R_fk, p_fk)``, the
    last two the forward kinematics of ``q`` (exact wherever ``valid``)."""
    q, ok = _solve(model, R, p, q6, shoulder, wrist, elbow)
    valid, Rq, pq = _verified_fk(model, q, ok, R, p)
    return q, valid, Rq, pq


def _poses(R: ArrayLike, p: ArrayLike, q6: ArrayLike) -> tuple[Arr, Arr, Arr, tuple[int, ...]]:
    R = np.asarray(R, float)
    p = np.asarray(p, float)
    lead = np.broadcast_shapes(R.shape[:-2], p.shape[:-1], np.shape(q6))
    return (np.broadcast_to(R, (*lead, 3, 3)), np.broadcast_to(p, (*lead, 3)),
            np.broadcast_to(np.asarray(q6, float), lead), lead)


def inverse(model: ArmModel, R: ArrayLike, p: ArrayLike, q6: ArrayLike = 0.0
            ) -> tuple[Arr, NDArray[np.bool_]]:
    """Every closed-form solution for flange poses ``R (..., 3, 3)``, ``p (..., 3)``:
    ``(q (..., 8, 6) in (−π, π], valid (..., 8))``. Branch k has bits (shoulder, wrist, elbow):
    shoulder = k >> 2, wrist = (k >> 1) & 1, elbow = k & 1 (0 = the + root). At a wrist
    singularity (|sin θ5| < :data:`WRIST_EPS`) θ6 is ``q6`` (the current one, say). A branch is
    valid only when its forward kinematics reproduce the pose (1e-9 m, 1e-9 rad): out of reach
    is "no valid branch", never an approximation."""
    _check_structure(model)
    R, p, q6, _ = _poses(R, p, q6)
    k = np.arange(N_BRANCHES)
    return _solve_verified(model, R[..., None, :, :], p[..., None, :], q6[..., None],
                           k >> 2, (k >> 1) & 1, k & 1)[:2]


def inverse_on_branch(model: ArmModel, R: ArrayLike, p: ArrayLike, branch_index: ArrayLike,
                      q6: ArrayLike = 0.0) -> tuple[Arr, NDArray[np.bool_]]:
    """The solution on one branch per pose (``branch_index`` broadcast with the poses):
    ``(q (..., 6), valid (...))`` — :func:`inverse` restricted to that branch, at an eighth of
    the cost (what a linear move, which keeps its branch, needs)."""
    return inverse_on_branch_fk(model, R, p, branch_index, q6)[:2]


def inverse_on_branch_fk(model: ArmModel, R: ArrayLike, p: ArrayLike, branch_index: ArrayLike,
                         q6: ArrayLike = 0.0) -> tuple[Arr, NDArray[np.bool_], Arr, Arr]:
    """:func:`inverse_on_branch` with the forward kinematics that verified it:
    ``(q, valid, R_fk (..., 3, 3), p_fk (..., 3))``, the flange pose of ``q`` wherever
    ``valid`` (a caller measuring the solutions' poses need not compute them again)."""
    _check_structure(model)
    R, p, q6, lead = _poses(R, p, q6)
    b = np.broadcast_to(np.asarray(branch_index, np.int64), lead)
    return _solve_verified(model, R, p, q6, b >> 2, (b >> 1) & 1, b & 1)


def _verified_fk(model: ArmModel, q: Arr, ok: NDArray[np.bool_], R: Arr, p: Arr
                 ) -> tuple[NDArray[np.bool_], Arr, Arr]:
    """``ok`` where the forward kinematics of ``q`` reproduce the poses (1e-9 m, 1e-9), and
    that forward kinematics, of ``q`` where ``ok`` (of zero joints elsewhere)."""
    Rq, pq = forward(model, np.where(ok[..., None], q, 0.0))
    perr = np.linalg.norm(pq - p, axis=-1)
    rerr = np.linalg.norm(Rq - R, axis=(-2, -1))
    return ok & (perr <= SOLUTION_TOL_M) & (rerr <= SOLUTION_TOL_RAD), Rq, pq


def branch(model: ArmModel, q: ArrayLike) -> NDArray[np.int64]:
    """The branch index (as in :func:`inverse`) of joint vectors ``q (..., 6)``: shoulder from
    the side of joint 1's axis the wrist point p05 is on, wrist from the sign of sin θ5, elbow
    from the sign of sin θ3. Consecutive poses on different branches need a flip (a large
    joint-space move through a singularity)."""
    q = np.asarray(q, float)
    R, p = forward(model, q)
    p05 = p - model.d[5] * R[..., :, 2]
    th1 = q[..., 0] + model.theta_offset[0]
    shoulder = (p05[..., 0] * np.cos(th1) + p05[..., 1] * np.sin(th1) < 0).astype(np.int64)
    wrist = (np.sin(q[..., 4]) < 0).astype(np.int64)
    elbow = (np.sin(q[..., 2]) < 0).astype(np.int64)
    return (shoulder << 2) | (wrist << 1) | elbow


def nearest(model: ArmModel, R: ArrayLike, p: ArrayLike, current: ArrayLike
            ) -> tuple[Arr, NDArray[np.bool_], NDArray[np.int64]]:
    """The solution nearest the ``current`` joints (..., 6) for each pose: every joint may also
    take θ ± 2π where its limits allow, and the copy nearest the current angle is taken; the
    branch with the smallest largest-joint excursion wins. Returns ``(q (..., 6), found (...),
    branch (...))``; ``found`` False where no branch reaches the pose within the limits."""
    cur = np.asarray(current, float)
    q, valid = inverse(model, R, p, q6=cur[..., 5])
    lead = valid.shape[:-1]
    cur_b = np.broadcast_to(cur, (*lead, 6))[..., None, :]
    lo, hi = _limits(model)
    cand = nearest_copy(q, cur_b, model)  # the 2π copy nearest the current angle, in the limits
    inside = np.all((cand >= lo) & (cand <= hi), axis=-1)
    usable = valid & inside
    cost = np.where(usable, np.max(np.abs(cand - cur_b), axis=-1), np.inf)
    best = np.argmin(cost, axis=-1)
    found = np.take_along_axis(usable, best[..., None], -1)[..., 0]
    qb = np.take_along_axis(cand, best[..., None, None], -2)[..., 0, :]
    return qb, found, best.astype(np.int64)


@dataclass(frozen=True)
class Singularity:
    """Distances from the three UR singularities for joint vectors (arrays shaped like q[..., 0]):
    ``wrist`` = |sin θ5| (axes 4 and 6 parallel), ``elbow`` = |sin θ3| (arm stretched or
    folded), ``shoulder_m`` = r − |d4| (m: the wrist point p05 on the cylinder of radius d4
    about joint 1, where the two joint-1 roots meet)."""

    wrist: Arr
    elbow: Arr
    shoulder_m: Arr


def singularity(model: ArmModel, q: ArrayLike) -> Singularity:
    q = np.asarray(q, float)
    R, p = forward(model, q)
    p05 = p - model.d[5] * R[..., :, 2]
    r = np.hypot(p05[..., 0], p05[..., 1])
    return Singularity(np.abs(np.sin(q[..., 4])), np.abs(np.sin(q[..., 2])),
                       r - abs(model.d[3]))


def random_joints(model: ArmModel, n: int, rng: np.random.Generator, *,
                  margin: float = 0.0) -> Arr:
    """``n`` joint vectors drawn uniformly in (−π, π] per joint (``margin`` rad away from the
    wrist and elbow singularities, where the branch is defined): test and sampling helper."""
    q = rng.uniform(-np.pi, np.pi, size=(n, 6))
    if margin > 0:
        for j in (2, 4):
            bad = np.abs(np.sin(q[:, j])) < math.sin(margin)
            while bad.any():
                q[bad, j] = rng.uniform(-np.pi, np.pi, size=int(bad.sum()))
                bad = np.abs(np.sin(q[:, j])) < math.sin(margin)
    return q


def nearest_copy(q: ArrayLike, ref: ArrayLike, model: ArmModel | None = None) -> Arr:
    """Each joint of ``q`` turned by whole turns to the copy nearest ``ref`` (broadcast); with a
    ``model``, a copy outside its limits is stepped one turn back inside where that helps (the
    copy a joint move takes; the one place this rule is written)."""
    q = np.asarray(q, float)
    cand = q + 2 * np.pi * np.round((np.asarray(ref, float) - q) / (2 * np.pi))
    if model is not None:
        lo, hi = _limits(model)
        cand = np.where(cand < lo, cand + 2 * np.pi, cand)
        cand = np.where(cand > hi, cand - 2 * np.pi, cand)
    return cand


def on_branch(model: ArmModel, R: ArrayLike, p: ArrayLike, branch_index: ArrayLike,
              current: ArrayLike, *, fold: bool = True) -> tuple[Arr, NDArray[np.bool_]]:
    """The solution on branch ``branch_index`` (..., as in :func:`inverse`) for each pose, each
    joint turned to the 2π copy nearest the ``current`` joints (..., 6). With ``fold`` (a joint
    move, URScript ``movej`` to ``get_inverse_kin(p, qnear=current)``) a copy outside the limits
    is taken one turn back inside; without it (a linear move, ``movel``, which follows the
    joints continuously and cannot change branch or turn) it is not, and such a pose is not
    found. Returns ``(q (..., 6), found (...))``; ``found`` False where that branch does not
    reach the pose within the limits (the move is refused, never approximated)."""
    cur = np.asarray(current, float)
    qb, ok = inverse_on_branch(model, R, p, branch_index, cur[..., 5])
    lead = ok.shape
    cur_b = np.broadcast_to(cur, (*lead, 6))
    cand = nearest_copy(qb, cur_b, model if fold else None)
    lo, hi = _limits(model)
    ok = ok & np.all((cand >= lo) & (cand <= hi), axis=-1)
    return np.where(ok[..., None], cand, cur_b), ok


def on_branch_one(model: ArmModel, R: Arr, p: Arr, branch_index: int, current: Arr, *,
                  fold: bool = True) -> tuple[Arr, bool]:
    """:func:`on_branch` for one pose ``R (3, 3)``, ``p (3,)`` with scalar arithmetic (the same
    closed form, only the requested branch: ~10× faster than the vectorised path for one move,
    the twin's per-move cost). Returns ``(q (6,), found)``; ``q`` is ``current`` if not found."""
    _check_structure(model)
    cur = np.asarray(current, float)
    d1, d4, d5, d6 = model.d[0], model.d[3], model.d[4], model.d[5]
    a2, a3 = model.a[1], model.a[2]
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, float).tolist()
    px, py, pz = np.asarray(p, float).tolist()
    sh, wr, el = branch_index >> 2, (branch_index >> 1) & 1, branch_index & 1
    x5, y5 = px - d6 * r02, py - d6 * r12
    r = math.hypot(x5, y5)
    if r < abs(d4):
        return cur, False
    psi, s = math.atan2(y5, x5), math.asin(d4 / r)
    th1 = psi + s if sh == 0 else psi + math.pi - s
    c1, s1 = math.cos(th1), math.sin(th1)
    # R16 = R10·R, R10 rows (c1, s1, 0), (0, 0, 1), (s1, −c1, 0)
    m = ((c1 * r00 + s1 * r10, c1 * r01 + s1 * r11, c1 * r02 + s1 * r12),
         (r20, r21, r22),
         (s1 * r00 - c1 * r10, s1 * r01 - c1 * r11, s1 * r02 - c1 * r12))
    h = math.hypot(m[2][0], m[2][1])
    t5 = math.atan2(h, m[2][2])
    th5, sign = (t5, -1.0) if wr == 0 else (-t5, 1.0)
    th6 = float(cur[5]) if h < WRIST_EPS else math.atan2(sign * m[2][1], -sign * m[2][0])
    c5, s5, c6, s6 = math.cos(th5), math.sin(th5), math.cos(th6), math.sin(th6)
    m00 = (m[0][0] * c6 - m[0][1] * s6) * c5 - m[0][2] * s5
    m10 = (m[1][0] * c6 - m[1][1] * s6) * c5 - m[1][2] * s5
    th234 = math.atan2(m10, m00)
    pz1 = pz - d1
    x16, y16 = c1 * px + s1 * py, pz1
    c234, s234 = math.cos(th234), math.sin(th234)
    ox, oz = -d6 * s5, d5
    x = x16 - (c234 * ox + s234 * oz)
    y = y16 - (s234 * ox - c234 * oz)
    c3 = (x * x + y * y - a2 * a2 - a3 * a3) / (2 * a2 * a3)
    if abs(c3) > 1.0 + 1e-12:
        return cur, False
    th3 = math.acos(max(-1.0, min(1.0, c3)))
    th3 = th3 if el == 0 else -th3
    th2 = math.atan2(y, x) - math.atan2(a3 * math.sin(th3), a2 + a3 * math.cos(th3))
    th4 = th234 - th2 - th3
    tau = 2 * math.pi
    q = [math.pi - (math.pi - x) % tau for x in (th1, th2, th3, th4, th5, th6)]  # _wrap
    Rq, pq = forward_one(model, q)
    rerr = math.sqrt(sum((a - b) ** 2 for a, b in zip(
        Rq, (r00, r01, r02, r10, r11, r12, r20, r21, r22), strict=True)))
    perr = math.sqrt((pq[0] - px) ** 2 + (pq[1] - py) ** 2 + (pq[2] - pz) ** 2)
    if not (perr <= SOLUTION_TOL_M and rerr <= SOLUTION_TOL_RAD):  # _verified_fk
        return cur, False
    lo, hi = _limits_one(model)
    cand = []
    for j, (x, ref) in enumerate(zip(q, cur.tolist(), strict=True)):  # nearest_copy
        c = x + tau * round((ref - x) / tau)
        if fold:
            c = c + tau if c < lo[j] else c
            c = c - tau if c > hi[j] else c
        if not lo[j] <= c <= hi[j]:
            return cur, False
        cand.append(c)
    return np.array(cand), True


Vec = tuple[float, float, float]


@lru_cache(maxsize=64)
def _twists(model: ArmModel) -> tuple[tuple[float, float] | None, ...]:
    """(cos α, sin α) of each link, None where α = 0 (cached per model)."""
    return tuple(None if al == 0.0 else (math.cos(al), math.sin(al)) for al in model.alpha)


def frames_one(model: ArmModel, q: Sequence[float]) -> list[tuple[Vec, Vec, Vec, Vec]]:
    """The frames after each link for one joint vector, (X, Y, Z axes, origin) in the base
    frame, in float arithmetic: :func:`forward`'s column-by-column composition step for step
    (its last frame is ``forward``'s pose bit for bit, the others :func:`joint_frames`' to
    rounding). The one-pose paths pay ~10 µs here against ~150 µs of numpy per-call overhead
    on (6,) arrays: :func:`on_branch_one`'s verification (three per simulated move) and the
    twin arm's gravity torques and true pose."""
    out: list[tuple[Vec, Vec, Vec, Vec]] = []
    cos, sin = math.cos, math.sin
    x0 = x1 = x2 = y0 = y1 = y2 = z0 = z1 = z2 = p0 = p1 = p2 = 0.0
    for i, (th0, di, ai, tw) in enumerate(zip(model.theta_offset, model.d, model.a,
                                               _twists(model), strict=True)):
        th = q[i] + th0
        c, s = cos(th), sin(th)
        if i == 0:  # the base frame is the identity
            x0, x1, x2, y0, y1, y2, z0, z1, z2 = c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0
            p0, p1, p2 = ai * x0 + di * z0, ai * x1 + di * z1, ai * x2 + di * z2
        else:
            x0, x1, x2, y0, y1, y2 = (x0 * c + y0 * s, x1 * c + y1 * s, x2 * c + y2 * s,
                                      y0 * c - x0 * s, y1 * c - x1 * s, y2 * c - x2 * s)
            p0, p1, p2 = (p0 + di * z0 + ai * x0, p1 + di * z1 + ai * x1,
                          p2 + di * z2 + ai * x2)
        if tw is not None:
            ca, sa = tw
            y0, y1, y2, z0, z1, z2 = (y0 * ca + z0 * sa, y1 * ca + z1 * sa, y2 * ca + z2 * sa,
                                      z0 * ca - y0 * sa, z1 * ca - y1 * sa, z2 * ca - y2 * sa)
        out.append(((x0, x1, x2), (y0, y1, y2), (z0, z1, z2), (p0, p1, p2)))
    return out


def forward_one(model: ArmModel, q: Sequence[float]) -> tuple[tuple[float, ...], Vec]:
    """:func:`forward` for one joint vector (the last of :func:`frames_one`):
    ``(R row-major (9,), p (3,))``."""
    X, Y, Z, p = frames_one(model, q)[-1]
    return (X[0], Y[0], Z[0], X[1], Y[1], Z[1], X[2], Y[2], Z[2]), p


@dataclass(frozen=True, eq=False)
class LinePath:
    """What :func:`follow_line` found: the path fractions of the samples ``s (n+1,)``, the
    joints ``q (k, 6)`` of the first k samples reached (k = n+1 when ``ok``), and for a path
    not followed the joint that would pass its limit at sample k (``limit_joint``, its index)
    or None when sample k has no solution on the branch at all."""

    s: Arr
    q: Arr
    ok: bool
    limit_joint: int | None = None


def follow_line(setup: ArmSetup, branch_index: int, R0: Arr, t0: Arr, R1: Arr, t1: Arr,
                q0: Arr, *, step_rad: float, step_m: float, min_steps: int = 1,
                max_steps: int | None = None) -> LinePath:
    """The joints a linear move (``movel``) of the flange from (R0, t0) to (R1, t1) (S2 in S1)
    passes through, started at joints ``q0``: the line sampled every ``step_rad`` of rotation
    (slerp) and ``step_m`` of translation (``min_steps`` to ``max_steps`` steps), each sample
    solved on branch ``branch_index`` with every joint the 2π copy nearest the previous
    sample's — a controller follows the line continuously and cannot change branch or a
    joint's turn. A sample out of the branch's reach, or whose joints would pass a limit,
    ends the path (:class:`LinePath`). Scalar IK per sample (the simulated controllers'
    per-move cost)."""
    R0, t0, R1, t1 = (np.asarray(a, float) for a in (R0, t0, R1, t1))
    w = log_map(R0.T @ R1)
    d = t1 - t0
    n = max(int(min_steps), 1, math.ceil(max(float(np.linalg.norm(w)) / step_rad,
                                             float(np.linalg.norm(d)) / step_m)))
    if max_steps is not None:
        n = min(n, int(max_steps))
    s = np.arange(n + 1) / n
    qs = np.empty((n + 1, 6))
    qs[0] = np.asarray(q0, float)
    for i in range(1, n + 1):
        Ri = R1 if i == n else R0 @ exp_map(w * s[i])
        ti = t1 if i == n else t0 + d * s[i]
        Rb, tb = setup.to_base(Ri, ti)
        q, ok = on_branch_one(setup.model, Rb, tb, branch_index, qs[i - 1], fold=False)
        if not ok:  # out of reach, or a joint's nearest copy past its limit (folded: a jump)
            folded, found = on_branch_one(setup.model, Rb, tb, branch_index, qs[i - 1])
            joint = int(np.argmax(np.abs(folded - qs[i - 1]))) if found else None
            return LinePath(s, qs[:i], False, joint)
        qs[i] = q
    return LinePath(s, qs, True)


@lru_cache(maxsize=64)
def _nominal(model: ArmModel) -> bool:
    return model.is_nominal_structure


@lru_cache(maxsize=64)
def _limits_one(model: ArmModel) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """:func:`_limits` as float tuples (cached)."""
    lo, hi = _limits(model)
    return tuple(lo.tolist()), tuple(hi.tolist())


@lru_cache(maxsize=64)
def _limits(model: ArmModel) -> tuple[Arr, Arr]:
    """(lower, upper) joint limits widened by :data:`LIMIT_TOL_RAD` (read-only, cached)."""
    lo, hi = model.lower - LIMIT_TOL_RAD, model.upper + LIMIT_TOL_RAD
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi
