"""The paper's error model (sec. 3, 4, 5.2): from angle errors to BSDF error, and the budget.

All inputs and outputs in SI (m, rad) and fractions (not percent). See docs/model.md for which
combination (algebraic sum or RSS) reproduces each figure of the paper.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from bsdf_instrument.units import ARCSEC, DEGREE

_COMBINE = ("rss", "sum")


def _positive(name: str, value: ArrayLike) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive and finite, got {np.asarray(value).tolist()}")
    return arr


def _nonneg(name: str, value: ArrayLike) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(
            f"{name} must be non-negative and finite, got {np.asarray(value).tolist()}"
        )
    return arr


def _out(x: np.ndarray) -> float | np.ndarray:
    return float(x) if np.ndim(x) == 0 else x


# --- eq. 6-9: reference frames ----------------------------------------------------------------
def frame_orientation_error(A: ArrayLike, L: ArrayLike) -> float | np.ndarray:
    """Eq. 6: dθ = atan(√2·A/L), the tilt of a line between two SMRs L apart, each ±A laterally."""
    return _out(np.arctan(math.sqrt(2.0) * _nonneg("A", A) / _positive("L", L)))


def frame_position_error(A: ArrayLike) -> float | np.ndarray:
    """Eq. 7: dr = A."""
    return _out(_nonneg("A", A))


def frames_total_orientation_error(A: ArrayLike, baselines: Sequence[float] | ArrayLike) -> float:
    """Eq. 9: RSS over the frames of atan(√2·A/L_i); ``A`` scalar or one per frame."""
    per_frame = np.atleast_1d(frame_orientation_error(A, np.asarray(baselines, float)))
    return float(np.sqrt(np.sum(per_frame**2)))


def frames_total_position_error(A: ArrayLike, n_frames: int = 4) -> float:
    """Eq. 8: RSS of A over the frames (√(4·A²) = 2A for S0..S3); ``A`` scalar or per frame."""
    a = np.atleast_1d(_nonneg("A", A))
    if a.size == 1:
        a = np.repeat(a, int(n_frames))
    return float(np.sqrt(np.sum(a**2)))


# --- sec. 4.2: characterisation of the incident and observation vectors -------------------------
@dataclass(frozen=True)
class CharacterisationError:
    """Sec. 4.2 error terms (rad).

    - ``incident``: V_incident in the theodolite frame, ε_theo.
    - ``observation``: V_observation in the theodolite frame, RSS(ε_theo, ψ = atan(A/l)).
    - ``basis_change``: theodolite frame → S0, RSS(ε_theo, atan(A*/L)).
    - ``incident_s0``, ``observation_s0``: each vector in S0, RSS of its own term and the basis
      change (independent errors).
    - ``total``: the larger of the two vectors' errors in S0 — the error on any one field angle, as
      eq. 19 uses it. For the paper's inputs that is the observation vector.
    - ``rss_all``: RSS of all three terms, a more pessimistic reading, reported for comparison.
    """

    incident: float
    observation: float
    basis_change: float
    incident_s0: float
    observation_s0: float
    total: float
    rss_all: float


def characterisation_error(
    theodolite_rad: float,
    A: float,
    theodolite_distance: float,
    A_tof: float,
    mirror_distance: float,
) -> CharacterisationError:
    """Sec. 4.2 from its inputs: theodolite error ε_theo (rad), tracker error A (m) on the rotation
    centre seen from the theodolite at ``theodolite_distance`` l (m), time-of-flight tracker error
    A* (m), and ``mirror_distance`` — the paper's L, the distance between the SMR and its image
    through the autocollimation mirror (m)."""
    eps = float(_nonneg("theodolite error", theodolite_rad))
    a = float(_nonneg("A", A))
    a_tof = float(_nonneg("A_tof", A_tof))
    psi = math.atan(a / float(_positive("theodolite distance", theodolite_distance)))
    mirror = math.atan(a_tof / float(_positive("mirror distance", mirror_distance)))
    incident = eps
    observation = math.hypot(eps, psi)
    basis = math.hypot(eps, mirror)
    inc_s0 = math.hypot(incident, basis)
    obs_s0 = math.hypot(observation, basis)
    return CharacterisationError(
        incident=incident,
        observation=observation,
        basis_change=basis,
        incident_s0=inc_s0,
        observation_s0=obs_s0,
        total=max(inc_s0, obs_s0),
        rss_all=math.sqrt(incident**2 + observation**2 + basis**2),
    )


# --- eq. 18-19 ---------------------------------------------------------------------------------
def angle_error(control: ArrayLike, charac: ArrayLike) -> float | np.ndarray:
    """Eq. 19: √(dθ_control² + dθ_charac²), the errors being independent."""
    return _out(np.hypot(_nonneg("control error", control), _nonneg("charac error", charac)))


def control_floor_respected(control: float, frame3: float) -> bool:
    """Eq. 18: dθ_control >= dθ_frame3 (the verification measurement of S3 is the floor)."""
    return bool(control >= frame3)


# --- eq. 2-5: BSDF relative error ----------------------------------------------------------------
def _combine(terms: np.ndarray, combine: str) -> np.ndarray:
    if combine not in _COMBINE:
        raise ValueError(f"combine must be 'rss' or 'sum', got {combine!r}")
    if combine == "rss":
        return np.sqrt(np.sum(terms**2, axis=0))
    return np.sum(np.abs(terms), axis=0)


def relative_bsdf_error_terms(
    bsdf_fn: Callable[..., ArrayLike],
    theta_i: ArrayLike,
    phi_i: ArrayLike,
    theta_s: ArrayLike,
    phi_s: ArrayLike,
    d_theta_i: ArrayLike,
    d_phi_i: ArrayLike,
    d_theta_s: ArrayLike,
    d_phi_s: ArrayLike,
    step: float = 1e-6,
) -> np.ndarray:
    """Eq. 4 term by term, ``(4, ...)``: the signed contributions of dθi, dφi, dθs, dφs.

    ``bsdf_fn(θi, φi, θs, φs)`` is the scattering profile S_scat of eq. 3–4 (vectorised; any
    constant factor cancels), e.g. ``S0·cos θs`` for the paper's Lambertian sample with invariant
    hemispherical reflectance. The θi term holds tan θi (from the cos θi of eq. 1) plus the
    profile's own derivative; derivatives are central differences with ``step`` rad.
    """
    angles = np.broadcast_arrays(*(np.asarray(a, float) for a in (theta_i, phi_i, theta_s, phi_s)))
    errors = np.broadcast_arrays(*(np.asarray(e, float) for e in
                                   (d_theta_i, d_phi_i, d_theta_s, d_phi_s)))
    s0 = np.asarray(bsdf_fn(*angles), dtype=float)
    if np.any(s0 == 0) or not np.all(np.isfinite(s0)):
        raise ValueError("the scattering profile must be finite and non-zero at the field")
    terms = []
    for k in range(4):
        up = list(angles)
        down = list(angles)
        up[k] = angles[k] + step
        down[k] = angles[k] - step
        deriv = (np.asarray(bsdf_fn(*up), float) - np.asarray(bsdf_fn(*down), float)) / (2 * step)
        sens = deriv / s0
        if k == 0:
            sens = sens + np.tan(angles[0])
        terms.append(sens * errors[k])
    return np.stack(np.broadcast_arrays(*terms))


def relative_bsdf_error(
    bsdf_fn: Callable[..., ArrayLike],
    theta_i: ArrayLike,
    phi_i: ArrayLike,
    theta_s: ArrayLike,
    phi_s: ArrayLike,
    d_theta_i: ArrayLike,
    d_phi_i: ArrayLike,
    d_theta_s: ArrayLike,
    d_phi_s: ArrayLike,
    combine: str = "rss",
    step: float = 1e-6,
) -> float | np.ndarray:
    """Eq. 2–4 for any scattering profile: |dBSDF/BSDF| as a fraction.

    ``"sum"`` adds the magnitudes of the four angle terms (the algebraic bound); ``"rss"`` takes
    their root-sum-square (independent angle errors), as the paper recommends.
    """
    terms = relative_bsdf_error_terms(bsdf_fn, theta_i, phi_i, theta_s, phi_s,
                                      d_theta_i, d_phi_i, d_theta_s, d_phi_s, step=step)
    return _out(_combine(terms, combine))


def lambertian_relative_error(
    theta_i: ArrayLike,
    theta_s: ArrayLike,
    d_theta_i: ArrayLike,
    d_theta_s: ArrayLike,
    combine: str = "rss",
) -> float | np.ndarray:
    """Eq. 5: tan θi·dθi + tan θs·dθs (``"sum"``), or their RSS (``"rss"``). Fraction.
    Four scalars take float arithmetic (the same terms: the acquire phase's per-point call)."""
    args = (theta_i, theta_s, d_theta_i, d_theta_s)
    if (combine in _COMBINE and all(type(x) in (float, int, np.float64) for x in args)
            and all(0 <= t < math.pi / 2 for t in (theta_i, theta_s))):  # type: ignore[operator]
        a = math.tan(theta_i) * d_theta_i  # type: ignore[arg-type,operator]
        b = math.tan(theta_s) * d_theta_s  # type: ignore[arg-type,operator]
        return math.sqrt(a * a + b * b) if combine == "rss" else abs(a) + abs(b)
    ti, ts = np.asarray(theta_i, float), np.asarray(theta_s, float)
    for name, t in (("theta_i", ti), ("theta_s", ts)):
        if np.any((t < 0) | (t >= math.pi / 2)):
            raise ValueError(f"{name} must be in [0, 90) deg, got {np.degrees(t).tolist()} deg")
    terms = np.stack(np.broadcast_arrays(np.tan(ti) * np.asarray(d_theta_i, float),
                                         np.tan(ts) * np.asarray(d_theta_s, float)))
    return _out(_combine(terms, combine))


# --- the budget printed by `bsdf-bench budget` ---------------------------------------------------
@dataclass(frozen=True)
class Budget:
    """Every number of the paper's error budget for one configuration (SI: m, rad; fractions)."""

    tracker_error_m: float
    baselines_m: tuple[float, ...]
    theodolite_error_rad: float
    theodolite_distance_m: float
    tof_error_m: float
    mirror_distance_m: float
    control_error_rad: float
    theta_i_rad: float
    theta_s_rad: float
    frame_errors_rad: tuple[float, ...]
    frames_total_rad: float
    position_error_m: float
    charac: CharacterisationError
    angle_error_rad: float
    bsdf_rel_error_rss: float
    bsdf_rel_error_sum: float
    control_floor_ok: bool

    def to_json_dict(self) -> dict[str, object]:
        """The JSON object of ``bsdf-bench budget --json`` (arcsec unless a key says otherwise)."""
        return {
            "frame_errors_arcsec": [e / ARCSEC for e in self.frame_errors_rad],
            "frames_total_arcsec": self.frames_total_rad / ARCSEC,
            "position_error_m": self.position_error_m,
            "charac_arcsec": self.charac.total / ARCSEC,
            "charac_terms_arcsec": {
                "incident": self.charac.incident / ARCSEC,
                "observation": self.charac.observation / ARCSEC,
                "basis_change": self.charac.basis_change / ARCSEC,
                "incident_s0": self.charac.incident_s0 / ARCSEC,
                "observation_s0": self.charac.observation_s0 / ARCSEC,
                "rss_all": self.charac.rss_all / ARCSEC,
            },
            "control_arcsec": self.control_error_rad / ARCSEC,
            "control_floor_ok": self.control_floor_ok,
            "angle_error_arcsec": self.angle_error_rad / ARCSEC,
            "bsdf_rel_error_rss": self.bsdf_rel_error_rss,
            "bsdf_rel_error_sum": self.bsdf_rel_error_sum,
            "inputs": {
                "tracker_error_m": self.tracker_error_m,
                "baselines_m": list(self.baselines_m),
                "theodolite_error_arcsec": self.theodolite_error_rad / ARCSEC,
                "theodolite_distance_m": self.theodolite_distance_m,
                "tof_error_m": self.tof_error_m,
                "mirror_distance_m": self.mirror_distance_m,
                "theta_i_deg": self.theta_i_rad / DEGREE,
                "theta_s_deg": self.theta_s_rad / DEGREE,
            },
        }


def budget(
    tracker_error: float = 10e-6,
    baselines: Sequence[float] = (1.0, 1.0, 1.0, 0.6),
    theodolite_error: float = 3.0 * ARCSEC,
    theodolite_distance: float = 2.0,
    tof_error: float = 20e-6,
    mirror_distance: float = 2.0,
    control_error: float = 11.8 * ARCSEC,
    theta_i: float = 70.0 * DEGREE,
    theta_s: float = 70.0 * DEGREE,
) -> Budget:
    """The paper's error budget; defaults are its configuration 1 (SI inputs).

    The last baseline is the sample frame S3's, which is the floor of the control error (eq. 18).
    The BSDF error is eq. 5 at (θi, θs) with the eq. 19 angle error on both angles.
    """
    L = tuple(float(x) for x in baselines)
    if len(L) < 1:
        raise ValueError("baselines must list at least one SMR spacing")
    frame_errs = np.atleast_1d(frame_orientation_error(tracker_error, np.asarray(L)))
    charac = characterisation_error(theodolite_error, tracker_error, theodolite_distance,
                                    tof_error, mirror_distance)
    ang = float(angle_error(control_error, charac.total))
    return Budget(
        tracker_error_m=float(tracker_error),
        baselines_m=L,
        theodolite_error_rad=float(theodolite_error),
        theodolite_distance_m=float(theodolite_distance),
        tof_error_m=float(tof_error),
        mirror_distance_m=float(mirror_distance),
        control_error_rad=float(control_error),
        theta_i_rad=float(theta_i),
        theta_s_rad=float(theta_s),
        frame_errors_rad=tuple(float(e) for e in frame_errs),
        frames_total_rad=frames_total_orientation_error(tracker_error, L),
        position_error_m=frames_total_position_error(tracker_error, len(L)),
        charac=charac,
        angle_error_rad=ang,
        bsdf_rel_error_rss=float(lambertian_relative_error(theta_i, theta_s, ang, ang, "rss")),
        bsdf_rel_error_sum=float(lambertian_relative_error(theta_i, theta_s, ang, ang, "sum")),
        control_floor_ok=control_floor_respected(float(control_error), float(frame_errs[-1])),
    )
