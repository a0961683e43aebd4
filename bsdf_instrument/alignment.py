"""Theoretical alignment and fine control of the sample (sec. 5, eq. 10–17).

Conventions (see docs/model.md):
- V_inc, V_obs (eq. 11) are unit vectors in the sample frame S3 pointing FROM the sample towards the
  source and towards the detector. V_incident and V_observation(β) must therefore also point from
  the detector-block rotation centre towards the source (against the light) and towards the
  pin-hole, so that α (eq. 12) and α(β) (eq. 10) are the same angle.
- Rotations act on column vectors in one common frame (the robot base S1 in the paper; the caller
  changes basis). The paper's R_tot = R1·R2 holds with R2 expressed in the sample's own (body)
  frame; in the fixed frame the same matrix is R2_fixed·R1.
- Fine control multiplies on the right: R' = R·R_corr (eq. 16), R_corr = R_measuredᵀ·R_desired
  with R_measured, R_desired the rotations from the home pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from bsdf_instrument.rotations import axis_angle_matrix

_EPS = 1e-12


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError(f"{what} must be non-zero vectors")
    return v / n


def field_vectors(
    theta_i: ArrayLike, phi_i: ArrayLike, theta_s: ArrayLike, phi_s: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 11: V_inc and V_obs in S3 (``(..., 3)`` each) from the field angles (rad)."""
    ti, pi, ts, ps = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in
                                           (theta_i, phi_i, theta_s, phi_s)))

    def vec(t: np.ndarray, p: np.ndarray) -> np.ndarray:
        st = np.sin(t)
        return np.stack([-st * np.sin(p), st * np.cos(p), np.cos(t)], axis=-1)

    return vec(ti, pi), vec(ts, ps)


def angles_from_vectors(v_inc_s3: ArrayLike, v_obs_s3: ArrayLike) -> np.ndarray:
    """Eq. 11 inverted: (θi, φi, θs, φs) rad, ``(..., 4)``, φ in [0, 2π), from vectors in S3
    (normalised here): the inverse of :func:`field_vectors`."""
    out = []
    for v in (np.asarray(v_inc_s3, float), np.asarray(v_obs_s3, float)):
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        theta = np.arccos(np.clip(v[..., 2], -1.0, 1.0))
        phi = np.mod(np.arctan2(-v[..., 0], v[..., 1]), 2 * np.pi)
        out += [theta, phi]
    return np.stack(out, axis=-1)


def angle_between(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Angle (rad) between vectors, accurate at 0 and π (atan2 of |a×b| and a·b)."""
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    return np.arctan2(np.linalg.norm(np.cross(a_, b_), axis=-1), np.sum(a_ * b_, axis=-1))


def field_alpha(
    theta_i: ArrayLike, phi_i: ArrayLike, theta_s: ArrayLike, phi_s: ArrayLike
) -> np.ndarray:
    """Eq. 12: α = acos(V_inc·V_obs), the angle the detector block must make with the source."""
    v_inc, v_obs = field_vectors(theta_i, phi_i, theta_s, phi_s)
    return angle_between(v_inc, v_obs)


def _any_perpendicular(v: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each v (for the antiparallel case of rotation 1)."""
    trial = np.where((np.abs(v[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    return _unit(np.cross(v, trial), "perpendicular")


#: below this sin γ with γ > 90°, rotation 1 goes through a half-turn (see two_rotation_factors)
_NEAR_ANTIPARALLEL = 1e-3


def two_rotation_factors(
    v_inc: ArrayLike, v_obs: ArrayLike, v_incident: ArrayLike, v_observation: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 14: the paper's two rotations, as fixed-frame matrices ``(R1, R2_fixed)``.

    R1 turns V_inc onto V_incident about u = V_inc × V_incident by γ = acos(V_incident·V_inc) (the
    cross product's direction makes the sign right). R2 turns about V_incident by the SIGNED angle
    from va = R1·V_obs × V_incident to vb = V_observation × V_incident — the paper's |acos| with
    u = −V_incident is correct for one sense only. The total is ``R2_fixed @ R1``.
    """
    a = _unit(np.asarray(v_inc, float), "V_inc")
    b = _unit(np.asarray(v_obs, float), "V_obs")
    n = _unit(np.asarray(v_incident, float), "V_incident")
    m = _unit(np.asarray(v_observation, float), "V_observation")
    a, b, n, m = np.broadcast_arrays(a, b, n, m)

    axis1 = np.cross(a, n)
    sin1 = np.linalg.norm(axis1, axis=-1)
    cos1 = np.sum(a * n, axis=-1)
    gamma1 = np.arctan2(sin1, cos1)
    small = sin1 < 1e-15
    axis1 = np.where(small[..., None], _any_perpendicular(a), axis1)
    gamma1 = np.where(small, 0.0, gamma1)  # parallel; antiparallel is taken by the flip below
    # Near antiparallel the axis a × n is mostly rounding (its direction errs by ~ε/sin γ, the
    # result by ~γ·ε/sin γ: 4.6" at sin γ = 1e-12). There, turn half a turn first (P·a = −a)
    # and then by π − γ, where the same axis error costs only ~ε. Any R1 that puts V_inc on
    # V_incident gives the same R2·R1.
    flip = (cos1 < 0) & (sin1 < _NEAR_ANTIPARALLEL)
    if np.any(flip):
        a_f, n_f = -a[flip], n[flip]
        axis_f = np.cross(a_f, n_f)
        sin_f = np.linalg.norm(axis_f, axis=-1)
        tiny = (sin_f < 1e-15)[..., None]
        u = _any_perpendicular(a[flip])  # the half-turn's axis, ⟂ V_inc
        axis1[flip] = np.where(tiny, u, axis_f)
        gamma1[flip] = np.where(tiny[..., 0], 0.0, np.arctan2(sin_f, np.sum(a_f * n_f, -1)))
    R1 = axis_angle_matrix(axis1, gamma1)
    if np.any(flip):  # R1 · (2uuᵀ − I): the half-turn about u, in closed form
        small_turn = R1[flip]
        Ru = np.einsum("...ij,...j->...i", small_turn, u)
        R1[flip] = 2.0 * Ru[..., :, None] * u[..., None, :] - small_turn

    b1 = np.einsum("...ij,...j->...i", R1, b)
    va = np.cross(b1, n)
    vb = np.cross(m, n)
    sin2 = np.sum(np.cross(va, vb) * n, axis=-1)
    cos2 = np.sum(va * vb, axis=-1)
    gamma2 = np.arctan2(sin2, cos2)  # 0 when either projection vanishes (α = 0 or π)
    R2 = axis_angle_matrix(n, gamma2)
    return R1, R2


def two_rotation_alignment(
    v_inc: ArrayLike, v_obs: ArrayLike, v_incident: ArrayLike, v_observation: ArrayLike
) -> np.ndarray:
    """Eq. 13–14: R mapping V_inc exactly onto V_incident and V_obs as close as possible onto
    V_observation (exactly when their angles agree), all in one common frame. ``(..., 3, 3)``.

    Equals ``Rotation.align_vectors([V_incident, V_observation], [V_inc, V_obs],
    weights=[inf, 1])``.
    """
    R1, R2 = two_rotation_factors(v_inc, v_obs, v_incident, v_observation)
    return R2 @ R1


@dataclass(frozen=True, eq=False)
class AlphaTable:
    """Characterised α(β) (eq. 10): β (rad, increasing) of the detector block and the angle α
    between V_incident and V_observation(β). Optionally keeps the observation vectors."""

    beta: np.ndarray
    alpha: np.ndarray
    v_incident: np.ndarray | None = None
    v_observation: np.ndarray | None = None

    def __post_init__(self) -> None:
        beta = np.array(self.beta, dtype=float)
        alpha = np.array(self.alpha, dtype=float)
        if beta.ndim != 1 or beta.shape != alpha.shape or beta.size < 2:
            raise ValueError(
                f"alpha table needs matching 1-D beta and alpha with 2+ entries, got "
                f"{beta.shape} and {alpha.shape}"
            )
        if np.any(np.diff(beta) <= 0):
            raise ValueError("alpha table beta values must be strictly increasing")
        for arr in (beta, alpha):
            arr.setflags(write=False)
        object.__setattr__(self, "beta", beta)
        object.__setattr__(self, "alpha", alpha)
        if self.v_observation is not None:
            obs = np.array(self.v_observation, dtype=float)
            if obs.shape != (beta.size, 3):
                raise ValueError(f"v_observation must have shape ({beta.size}, 3), got {obs.shape}")
            obs.setflags(write=False)
            object.__setattr__(self, "v_observation", obs)

    @classmethod
    def from_vectors(
        cls, beta: ArrayLike, v_incident: ArrayLike, v_observation: ArrayLike
    ) -> AlphaTable:
        """Eq. 10: α(β) = acos(V_incident·V_observation(β)) from characterised vectors in S0."""
        vi = _unit(np.asarray(v_incident, float), "V_incident")
        vo = _unit(np.asarray(v_observation, float), "V_observation")
        return cls(np.asarray(beta, float), angle_between(vi, vo), vi, vo)

    def _branch(self, branch: str | None) -> tuple[np.ndarray, np.ndarray]:
        d = np.diff(self.alpha)
        if branch is None:
            if np.all(d > 0) or np.all(d < 0):
                return self.beta, self.alpha
            raise ValueError(
                "alpha(beta) is not monotonic over the table; pass branch='increasing' or "
                "'decreasing' to choose a side of its extremum"
            )
        if branch not in ("increasing", "decreasing"):
            raise ValueError(f"branch must be 'increasing' or 'decreasing', got {branch!r}")
        good = d > 0 if branch == "increasing" else d < 0
        best, start, run_start = (0, 0), None, None
        for i, ok in enumerate(np.append(good, False)):
            if ok and run_start is None:
                run_start = i
            elif not ok and run_start is not None:
                if i - run_start > best[1] - best[0]:
                    best = (run_start, i)
                run_start = None
        start, stop = best
        if stop == start:
            raise ValueError(f"alpha(beta) has no {branch} segment")
        return self.beta[start:stop + 1], self.alpha[start:stop + 1]

    def beta_for(self, alpha: ArrayLike, branch: str | None = None) -> np.ndarray:
        """Eq. 10 inverted: the detector angle β (rad) giving the angle α (rad), by linear
        interpolation on a monotonic branch. ValueError naming α when outside the table."""
        b, a = self._branch(branch)
        if a[0] > a[-1]:
            a, b = a[::-1], b[::-1]
        q = np.asarray(alpha, dtype=float)
        bad = (q < a[0]) | (q > a[-1]) | ~np.isfinite(q)
        if np.any(bad):
            first = float(np.atleast_1d(q)[np.atleast_1d(bad)][0])
            raise ValueError(
                f"alpha = {np.degrees(first):.6g} deg is outside the characterised range "
                f"[{np.degrees(a[0]):.6g}, {np.degrees(a[-1]):.6g}] deg of the alpha(beta) table"
            )
        return np.interp(q, a, b)

    def observation_for(self, beta: ArrayLike) -> np.ndarray:
        """V_observation(β), interpolated component-wise on the table and renormalised."""
        if self.v_observation is None:
            raise ValueError("this alpha table was built without observation vectors")
        q = np.asarray(beta, dtype=float)
        if np.any((q < self.beta[0]) | (q > self.beta[-1])):
            raise ValueError(
                f"beta outside the characterised range [{np.degrees(self.beta[0]):.6g}, "
                f"{np.degrees(self.beta[-1]):.6g}] deg"
            )
        v = np.stack([np.interp(q, self.beta, self.v_observation[:, k]) for k in range(3)], -1)
        return _unit(v, "interpolated V_observation")


def translation_to_centre(
    R: ArrayLike, home_origin: ArrayLike, centre: ArrayLike, pivot: ArrayLike | None = None
) -> np.ndarray:
    """Eq. 15: Shift = r_Center − r_dif, with r_dif the home origin of S3 after the rotation.

    The motion model is p' = pivot + R·(p − pivot) + Shift in the frame in which ``home_origin``
    and ``centre`` are given (S1 in the paper), with the rotation about that frame's origin by
    default (``pivot`` = 0). Returns ``(..., 3)``.
    """
    Rm = np.asarray(R, float)
    h = np.asarray(home_origin, float)
    c = np.asarray(centre, float)
    pv = np.zeros(3) if pivot is None else np.asarray(pivot, float)
    r_dif = pv + np.einsum("...ij,...j->...i", Rm, h - pv)
    return c - r_dif


def fine_control(
    R: ArrayLike, R_corr: ArrayLike, T_I: ArrayLike, T_corr: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 16–17: R' = R·R_corr and T = T_I + T_corr."""
    return np.asarray(R, float) @ np.asarray(R_corr, float), np.asarray(T_I, float) + np.asarray(
        T_corr, float
    )


def correction_from_measurement(
    R_desired: ArrayLike,
    R_measured: ArrayLike,
    T_desired: ArrayLike,
    T_measured: ArrayLike,
    home_rotation: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """R_corr, T_corr for eq. 16–17 from a tracker measurement of S3 after a move.

    ``R_desired`` and ``R_measured`` are the rotations from the home pose (as R in eq. 14–16),
    or absolute S3 orientations when ``home_rotation`` (S3 at home) is given. R_corr =
    R_measuredᵀ·R_desired, so R_measured·R_corr = R_desired: commanding R' = R·R_corr cancels a
    repeatable error of the robot whether it acts before or after the commanded rotation (exactly
    when R_desired = R). T_corr = T_desired − T_measured (S3 origin positions, same frame).
    """
    Rd = np.asarray(R_desired, float)
    Rm = np.asarray(R_measured, float)
    if home_rotation is not None:
        Hh = np.asarray(home_rotation, float)
        Rd = Rd @ Hh.T
        Rm = Rm @ Hh.T
    R_corr = np.swapaxes(Rm, -1, -2) @ Rd
    T_corr = np.asarray(T_desired, float) - np.asarray(T_measured, float)
    return R_corr, T_corr
