"""The twin's robot as a 6-axis arm: the controller's nominal inverse kinematics, a perturbed
arm's forward kinematics, joint compliance under gravity, and the non-repeatable error.

A commanded flange pose (S2 in S1) becomes joints through the *nominal* model — the controller's
(``ArmSetup.model``, closed-form IK on the branch the arm is on, each joint continuous with the
current one: a linear move keeps its branch). The arm reaches the forward kinematics of *its own*
geometry at those joints deflected by gravity::

    q_act  = q_cmd + τ_g(q_cmd) / k                       (joint compliance, per joint)
    T_act  = base_in_s1 · FK(nominal ⊕ s·δ, q_act)          (per-unit DH offsets δ, scale s)
    R_act  = exp(ω_rep)·R(T_act),  t_act = t(T_act) + d_rep (non-repeatable, fresh every move)

δ = (δd, δa, δα, δθ) per joint is seeded with the sizes of ``shared/reference/kinematics.md`` §6
(``robot.arm_*_sigma_*``); the single factor ``s`` is solved so that the RMS of the systematic
rotation error components over the workspace equals ``robot.systematic_rot_arcsec`` (the
paper's ~390″), compliance included. τ_g comes from UR's published link masses and centres of
mass plus the bench's payload; k_i = max effort_i / ``robot.joint_deflection_arcsec`` (UR does
not publish joint stiffness: the deflection of a strain-wave joint at its rated torque is the
assumption). See docs/twin.md "The arm".

Vectorised over a leading pose axis; one move (a batch of one) takes the Python-float path
(:meth:`ArmErrorModel.actual_one`: the same formulas in scalar arithmetic, no numpy call per
link — numpy's per-call cost was most of a move's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument import so3
from bsdf_instrument.kinematics import ArmModel, ArmSetup, Vec, forward, frames_one, joint_frames
from bsdf_instrument.units import ARCSEC

Arr = NDArray[np.float64]
G = 9.80665  # m/s², standard gravity, along −z of the (upright) base

#: link masses (kg) and centres of mass (m, in DH frame i) from UR's page "DH parameters for
#: calculations of kinematics and dynamics" [S1]. UR10e link 6 (0.615 kg, [0, 0, −0.026]) was cut
#: off in the copy read here [U]; it moves the torques by < 0.2 N·m. Arms without an entry use
#: the UR10e's scaled by the ratio of their reach (an assumption, said in docs/twin.md).
LINKS: dict[str, tuple[tuple[float, ...], tuple[tuple[float, float, float], ...]]] = {
    "UR3e": ((1.98, 3.4445, 1.437, 0.871, 0.805, 0.261),
             ((0, -0.02, 0), (0.13, 0, 0.1157), (0.05, 0, 0.0238), (0, 0, 0.01), (0, 0, 0.01),
              (0, 0, -0.02))),
    "UR5e": ((3.761, 8.058, 2.846, 1.37, 1.3, 0.365),
             ((0, -0.02561, 0.00193), (0.2125, 0, 0.11336), (0.15, 0.0, 0.0265),
              (0, -0.0018, 0.01634), (0, 0.0018, 0.01634), (0, 0, -0.001159))),
    "UR10e": ((7.369, 13.051, 3.989, 2.1, 1.98, 0.615),
              ((0.021, 0.0, 0.027), (0.38, 0.0, 0.158), (0.24, 0.0, 0.068), (0.0, 0.007, 0.018),
               (0.0, 0.007, 0.018), (0.0, 0.0, -0.026))),
    "UR20": ((16.343, 29.632, 7.879, 3.054, 3.126, 0.846),
             ((0, -0.0610, 0.0062), (0.5226, 0, 0.2098), (0.3234, 0, 0.0604), (0, -0.0026, 0.0393),
              (0, 0.0024, 0.0379), (0, -0.0003, -0.0318))),
}


def link_masses(model: ArmModel) -> tuple[Arr, Arr]:
    """(masses (6,), centres of mass (6, 3) in frame i) of ``model`` (see :data:`LINKS`)."""
    if model.name in LINKS:
        m, c = LINKS[model.name]
        return np.array(m, float), np.array(c, float)
    m, c = LINKS["UR10e"]
    k = model.reach_m / 1.3
    return np.array(m, float) * k**3, np.array(c, float) * k


def gravity_torques(model: ArmModel, q: Arr, masses: Arr, coms: Arr, payload_kg: float,
                    payload_cog_m: Arr) -> Arr:
    """Gravity torque (N·m) about each joint axis for joints ``q (N, 6)``: Σ over the links
    beyond the joint (and the payload on the flange) of z_{i−1}·((c − o_{i−1}) × m·g), base
    upright (g along −z). The sign is the direction gravity turns the joint."""
    F = joint_frames(model, q)  # (N, 7, 4, 4)
    R, o = F[..., :3, :3], F[..., :3, 3]
    c = o[:, 1:] + (R[:, 1:] @ np.asarray(coms, float)[..., None])[..., 0]  # (N, 6, 3) CoMs
    cp = o[:, 6] + R[:, 6] @ np.asarray(payload_cog_m, float)
    w = np.concatenate([masses, [payload_kg]]) * G  # weights (N)
    # Σ_{k≥i} w_k·(r_kx z_y − r_ky z_x) with r_k = p_k − o_i splits into the suffix sums of
    # w_k·p_k and of w_k, minus o_i times the latter: no loop over the joints (per move)
    wp = np.concatenate([c, cp[:, None]], axis=1) * w[:, None]  # (N, 7, 3)
    S = np.cumsum(wp[:, ::-1], axis=1)[:, :0:-1]  # (N, 6, 3): Σ_{k≥i} w_k·p_k, i = 0..5
    W = np.cumsum(w[::-1])[:0:-1]  # (6,): Σ_{k≥i} w_k
    oi, z = o[:, :6], R[:, :6, :, 2]  # joint i's axis point (frame i−1 origin) and axis
    return (z[..., 1] * (S[..., 0] - oi[..., 0] * W)
            - z[..., 0] * (S[..., 1] - oi[..., 1] * W))


def _gravity_torques_1(model: ArmModel, q: list[float], weights: tuple[float, ...],
                       coms: tuple[Vec, ...]) -> list[float]:
    """:func:`gravity_torques` of one joint vector in Python floats: ``weights`` (7, N) and
    ``coms`` (7, in the frame each body rides in: links 1–6, then the payload on frame 6)."""
    F = frames_one(model, q)
    # the bodies' weighted centres w_k·p_k, p_k = o + X·cx + Y·cy + Z·cz in the base frame
    # (x, y only), links 1–6 on frames 1–6, the payload on frame 6
    wp = [((o[0] + (X[0] * cx + Y[0] * cy + Z[0] * cz)) * w,
           (o[1] + (X[1] * cx + Y[1] * cy + Z[1] * cz)) * w)
          for (X, Y, Z, o), (cx, cy, cz), w in zip((*F, F[5]), coms, weights, strict=True)]
    # suffix sums from the flange down (the order of the vectorised cumsum); the torque of
    # joint i about the axis z of frame i−1 through its origin (joint 1: vertical, none)
    tau = [0.0] * 6
    sx, sy, sw = wp[6][0], wp[6][1], weights[6]
    for k in range(5, 0, -1):
        sx, sy, sw = sx + wp[k][0], sy + wp[k][1], sw + weights[k]
        _, _, Z, o = F[k - 1]
        tau[k] = Z[1] * (sx - o[0] * sw) - Z[0] * (sy - o[1] * sw)
    return tau


@dataclass(frozen=True)
class ArmOffsets:
    """Per-unit DH offsets of one arm (6 each): δd, δa (m), δα, δθ (rad)."""

    dd: Arr
    da: Arr
    dalpha: Arr
    dtheta: Arr

    @classmethod
    def draw(cls, rng: np.random.Generator, length_sigma_m: float, twist_sigma_rad: float,
             parallel_twist_sigma_rad: float, zero_sigma_rad: float) -> ArmOffsets:
        """Seeded offsets: lengths and zeros alike on every joint; the twist α of the nominally
        parallel joints 2–4 with its own (larger) σ (kinematics.md §6)."""
        tw = np.array([twist_sigma_rad, *[parallel_twist_sigma_rad] * 3, twist_sigma_rad,
                       twist_sigma_rad])
        return cls(rng.normal(scale=length_sigma_m, size=6),
                   rng.normal(scale=length_sigma_m, size=6),
                   rng.normal(size=6) * tw, rng.normal(scale=zero_sigma_rad, size=6))

    def apply(self, model: ArmModel, scale: float) -> ArmModel:
        return model.perturbed(dd=scale * self.dd, da=scale * self.da,
                               dalpha=scale * self.dalpha, dtheta=scale * self.dtheta)


class UnreachablePose(ValueError):
    """The commanded flange pose has no solution on the arm's branch within its limits."""


@dataclass(frozen=True, eq=False)
class ArmErrorModel:
    """The twin's arm: the controller's nominal setup, the true (perturbed) arm, compliance,
    and the non-repeatable error (1σ per component, rad and m)."""

    setup: ArmSetup
    offsets: ArmOffsets
    scale: float
    true_model: ArmModel
    compliance_rad_per_nm: Arr  # (6,)
    masses: Arr
    coms: Arr
    repeat_rot_rad: float
    repeat_pos_m: float
    branch: int

    @classmethod
    def build(cls, setup: ArmSetup, rng: np.random.Generator, *, length_sigma_m: float,
              twist_sigma_arcsec: float, parallel_twist_sigma_arcsec: float,
              zero_sigma_arcsec: float, joint_deflection_arcsec: float,
              systematic_rot_arcsec: float, repeat_rot_arcsec: float, repeat_pos_m: float,
              workspace_R: Arr, workspace_t: Arr, tool_error: Arr | None = None,
              home: tuple[Arr, Arr] | None = None) -> ArmErrorModel:
        """Draw the offsets and solve the scale on the workspace (flange poses in S1; those the
        arm cannot reach on its branch are left out of the normalisation). ``tool_error``: the
        as-built tool's rotation relative to the nominal one, T_true·T_nomᵀ (identity by
        default): the scale then sets the error a theoretical alignment makes — arm and tool
        together — rather than the arm's alone. ``home``: the commanded home flange pose (R, t in
        S1) at which the characterise phase infers the tool; given, the scale sets the error a
        theoretical alignment makes *after* that characterisation (the arm's error relative to
        its error at home; the tool's error cancels), which is what a run measures as Table 2's
        "before" (docs/twin.md "The one size")."""
        off = ArmOffsets.draw(rng, length_sigma_m, twist_sigma_arcsec * ARCSEC,
                              parallel_twist_sigma_arcsec * ARCSEC, zero_sigma_arcsec * ARCSEC)
        masses, coms = link_masses(setup.model)
        comp = joint_deflection_arcsec * ARCSEC / np.asarray(setup.model.max_effort_nm)
        base = cls(setup, off, 0.0, setup.model, comp, masses, coms, repeat_rot_arcsec * ARCSEC,
                   repeat_pos_m, setup.branch)
        q, ok = base.joints(workspace_R, workspace_t, np.broadcast_to(setup.home_joints,
                                                                      (len(workspace_R), 6)))
        E = np.eye(3) if tool_error is None else np.asarray(tool_error, float)
        ref = None
        if home is not None:
            R_h = np.asarray(home[0], float).reshape(1, 3, 3)
            q_h, ok_h = base.joints(R_h, np.asarray(home[1], float).reshape(1, 3),
                                    np.asarray(setup.home_joints, float)[None])
            if ok_h[0]:
                ref = (q_h, R_h)
        scale = base.solve_scale(q[ok], workspace_R[ok], systematic_rot_arcsec * ARCSEC, E,
                                 ref)
        return base.with_scale(scale)

    def with_scale(self, scale: float) -> ArmErrorModel:
        return ArmErrorModel(self.setup, self.offsets, float(scale),
                             self.offsets.apply(self.setup.model, scale),
                             self.compliance_rad_per_nm, self.masses, self.coms,
                             self.repeat_rot_rad, self.repeat_pos_m, self.branch)

    def solve_scale(self, q: Arr, R_cmd: Arr, target_rad: float,
                    tool_error: Arr | None = None, home: tuple[Arr, Arr] | None = None
                    ) -> float:
        """The factor s on the offsets that makes the workspace RMS of the rotation error
        components ``target_rad`` (0 if compliance and tool alone exceed it): the error of the
        sample frame, R_act·E_tool·R_cmdᵀ; with ``home`` (joints (1, 6), commanded rotation
        (1, 3, 3)) the error after a characterisation that infers the tool there:
        E_p·(M·E_h·Mᵀ)ᵀ with E = R_act·R_cmdᵀ at the pose p and at home and M = R_cmd,p·R_cmd,hᵀ
        (the tool's own error cancels). The error is linear in s to first order,
        ω(s) ≈ c + s·g: solve the quadratic, then one secant step on the exact kinematics."""
        if len(q) == 0 or target_rad <= 0:
            return 0.0
        E = np.eye(3) if tool_error is None else tool_error
        Rt_cmd = np.swapaxes(R_cmd, -1, -2)

        def rms(s: float) -> tuple[float, Arr]:
            arm = self.with_scale(s)
            R, _ = arm.reached(q)
            if home is None:
                err = R @ E @ Rt_cmd
            else:
                R_h, _ = arm.reached(home[0])
                E_h = R_h[0] @ home[1][0].T
                M = R_cmd @ home[1][0].T
                err = R @ Rt_cmd @ M @ E_h.T @ np.swapaxes(M, -1, -2)
            w = so3.matrix_to_rotvec(err)
            return float(np.sqrt(np.mean(w**2))), w

        _, c = rms(0.0)
        r1, w1 = rms(1.0)
        g = w1 - c
        a, b, cc = np.mean(g**2), 2 * np.mean(c * g), np.mean(c**2) - target_rad**2
        if a <= 0 or cc >= 0:
            return 0.0
        s = float((-b + math.sqrt(b * b - 4 * a * cc)) / (2 * a))
        rs, _ = rms(s)
        if abs(rs - r1) > 0 and s != 1.0:  # secant between (1, r1) and (s, rs)
            s = s + (target_rad - rs) * (s - 1.0) / (rs - r1)
        return max(s, 0.0)

    # -- joints -------------------------------------------------------------------------------
    def joints(self, R_s1: Arr, t_s1: Arr, current: Arr) -> tuple[Arr, NDArray[np.bool_]]:
        """The controller's joints for flange poses in S1 on the arm's branch, continuous with
        ``current`` (N, 6): ``(q (N, 6), found (N,))``."""
        return self.setup.branch_joints(R_s1, t_s1, current)

    def deflection(self, q: Arr) -> Arr:
        """Joint compliance under gravity (rad, (N, 6)) at the commanded joints."""
        tau = gravity_torques(self.setup.model, q, self.masses, self.coms, self.setup.payload_kg,
                              self.setup.payload_cog_m)
        return tau * self.compliance_rad_per_nm

    def reached(self, q: Arr) -> tuple[Arr, Arr]:
        """The systematic flange poses (S1) the true arm reaches at commanded joints (N, 6)."""
        R, t = forward(self.true_model, q + self.deflection(q))
        return self.setup.from_base(R, t)

    def rotation_error(self, q: Arr, R_cmd: Arr) -> Arr:
        """Systematic rotation error vectors (N, 3, S1 axes, rad) at commanded joints."""
        R, _ = self.reached(q)
        return so3.matrix_to_rotvec(R @ np.swapaxes(R_cmd, -1, -2))

    def systematic(self, R_cmd: Arr, t_cmd: Arr, current: Arr | None = None
                   ) -> tuple[Arr, Arr, NDArray[np.bool_]]:
        """(ω_sys (N,3) rad, d_sys (N,3) m, reachable (N,)) at commanded poses in S1 (joints on
        the branch, continuous with ``current``, the home joints by default)."""
        Rc = np.asarray(R_cmd, float).reshape(-1, 3, 3)
        tc = np.asarray(t_cmd, float).reshape(-1, 3)
        cur = self.setup.home_joints if current is None else current
        q, ok = self.joints(Rc, tc, np.broadcast_to(cur, (len(Rc), 6)))
        R, t = self.reached(q)
        w = so3.matrix_to_rotvec(R @ np.swapaxes(Rc, -1, -2))
        return w, t - tc, ok

    def actual(self, q: Arr, rng: np.random.Generator | None) -> tuple[Arr, Arr]:
        """Actual flange poses (S1) at commanded joints ``q (N, 6)``: the systematic pose and a
        fresh non-repeatable error per pose from ``rng`` (None: systematic only). One pose
        takes :meth:`actual_one`."""
        q = np.asarray(q, float).reshape(-1, 6)
        if len(q) == 1:
            R1, t1 = self.actual_one(q[0], rng)
            return R1[None], t1[None]
        R, t = self.reached(q)
        if rng is None:
            return R, t
        w = rng.normal(scale=self.repeat_rot_rad, size=(len(R), 3))
        d = rng.normal(scale=self.repeat_pos_m, size=(len(R), 3))
        return so3.rotvec_to_matrix(w) @ R, t + d

    # -- one move in Python floats --------------------------------------------------------------
    @cached_property
    def _one(self) -> tuple[ArmModel, ArmModel, tuple[float, ...], tuple[Vec, ...],
                            tuple[float, ...], list[list[float]], list[float]]:
        """The constants of :meth:`actual_one`: the nominal and true arms, the bodies'
        weights and centres of mass (links, then the payload), the compliance, the base."""
        s = self.setup
        weights = tuple((np.concatenate([self.masses, [s.payload_kg]]) * G).tolist())
        coms = tuple(tuple(c) for c in np.vstack([np.asarray(self.coms, float),
                                                  np.asarray(s.payload_cog_m, float)]).tolist())
        return (s.model, self.true_model, weights, coms,
                tuple(np.asarray(self.compliance_rad_per_nm, float).tolist()),
                np.asarray(s.base_in_s1_rotation, float).tolist(),
                np.asarray(s.base_in_s1_origin, float).tolist())

    def actual_one(self, q: Arr, rng: np.random.Generator | None) -> tuple[Arr, Arr]:
        """:meth:`actual` of one commanded joint vector ``q (6,)`` in Python floats (the
        per-move path): ``(R (3, 3), t (3,))``, the same draws from ``rng``. The same
        formulas as :meth:`reached` (deflection, true forward kinematics, the base in S1) to
        rounding (tests/twin/test_arm_one.py)."""
        nominal, true, weights, coms, comp, Rb, ob = self._one
        qc = [float(x) for x in q]
        tau = _gravity_torques_1(nominal, qc, weights, coms)
        X, Y, Z, p = frames_one(true, [qc[i] + tau[i] * comp[i] for i in range(6)])[-1]
        # R = Rb·[X Y Z], t = Rb·p + ob
        R = [[r[0] * C[0] + r[1] * C[1] + r[2] * C[2] for C in (X, Y, Z)] for r in Rb]
        t = [r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + o for r, o in zip(Rb, ob, strict=True)]
        if rng is None:
            return np.array(R), np.array(t)
        w = rng.normal(scale=self.repeat_rot_rad, size=3)
        d = rng.normal(scale=self.repeat_pos_m, size=3)
        E = so3.rotvec_matrix_1(*w.tolist())
        cols = list(zip(*R, strict=True))
        return (np.array([[e[0] * c[0] + e[1] * c[1] + e[2] * c[2] for c in cols] for e in E]),
                np.array(t) + d)
