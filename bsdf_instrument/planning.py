"""From fields to robot and stage commands, vectorised (sec. 5), and back from measurements.

The chain, all in S0 once the bench is characterised:

1. eq. 11–12: the field (θi, φi, θs, φs) gives V_inc, V_obs in S3 and the angle α;
2. eq. 10 inverted: α gives the stage angle β and V_observation(β) (the characterised table);
3. eq. 13–14: the S3 orientation R_des (columns = S3 axes in S0) that puts V_inc on V_incident and
   V_obs on V_observation(β) — with S3 coincident with S0 as the "home" of the rotations;
4. eq. 15: the S3 origin on the detector rotation centre;
5. eq. 16–17: the commanded S3 placement is ``R_des·R_corr`` and ``centre + T_corr`` (R_corr on the
   right, in S3's own axes; T_corr in S0), with the correction of the nearest calibrated field;
6. the flange command S2 in S1 = S1⁻¹ ∘ S3_cmd ∘ tool⁻¹ (tool = S3 in S2, characterised at home).

Corrections come from a tracker measurement of S3 after a move: ``R_corr = R_cmdᵀ·R_meas ...``
see :func:`correction_for` for the exact rule and why it also converges when iterated.
Pure computation, no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument.alignment import (
    AlphaTable,
    angle_between,
    angles_from_vectors,
    field_vectors,
    two_rotation_alignment,
)
from bsdf_instrument.compensation import CompensationTable, keys_from_vectors
from bsdf_instrument.frames import Frame, FrameFit, fit_circle, fit_frame
from bsdf_instrument.geometry import BenchGeometry
from bsdf_instrument.rotations import orientation_error

Arr = NDArray[np.float64]


def _frame_dict(f: Frame) -> dict[str, Any]:
    return {"rotation": f.rotation.tolist(), "origin": f.origin.tolist(),
            "name": f.name, "parent": f.parent}


def _frame_from(d: Mapping[str, Any]) -> Frame:
    return Frame(np.asarray(d["rotation"], float), np.asarray(d["origin"], float),
                 str(d["name"]), str(d["parent"]))


@dataclass(frozen=True, eq=False)
class Characterisation:
    """What characterisation measured: the frames, the detector axis and the α(β) table.

    ``s0_in_tracker`` (S0 in T), ``s1_in_s0`` (S1 in S0), ``tool`` (S3 in S2). Vectors in S0.
    ``alpha_table`` carries V_observation(β) in S0.
    """

    s0_in_tracker: Frame
    s1_in_s0: Frame
    tool: Frame
    detector_centre_s0: Arr
    detector_axis_s0: Arr
    incident_s0: Arr
    alpha_table: AlphaTable
    circle_rms_m: float = 0.0
    frame_rms_m: dict[str, float] = field(default_factory=dict)
    #: 1σ per axis (RMS of the three) of S0's fitted orientation: every pose planned in S0
    #: carries it about the true S0 axes, whatever the fine control does (0: not known)
    s0_orientation_sigma_rad: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form for the run store (rad, m)."""
        obs = self.alpha_table.v_observation
        return {
            "s0_in_tracker": _frame_dict(self.s0_in_tracker),
            "s1_in_s0": _frame_dict(self.s1_in_s0),
            "tool": _frame_dict(self.tool),
            "detector_centre_s0": np.asarray(self.detector_centre_s0).tolist(),
            "detector_axis_s0": np.asarray(self.detector_axis_s0).tolist(),
            "incident_s0": np.asarray(self.incident_s0).tolist(),
            "beta": self.alpha_table.beta.tolist(),
            "alpha": self.alpha_table.alpha.tolist(),
            "observation_s0": None if obs is None else obs.tolist(),
            "circle_rms_m": float(self.circle_rms_m),
            "frame_rms_m": {k: float(v) for k, v in self.frame_rms_m.items()},
            "s0_orientation_sigma_rad": float(self.s0_orientation_sigma_rad),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Characterisation:
        obs = d.get("observation_s0")
        table = AlphaTable(np.asarray(d["beta"], float), np.asarray(d["alpha"], float),
                           np.asarray(d["incident_s0"], float),
                           None if obs is None else np.asarray(obs, float))
        return cls(
            _frame_from(d["s0_in_tracker"]), _frame_from(d["s1_in_s0"]), _frame_from(d["tool"]),
            np.asarray(d["detector_centre_s0"], float), np.asarray(d["detector_axis_s0"], float),
            np.asarray(d["incident_s0"], float), table, float(d.get("circle_rms_m", 0.0)),
            dict(d.get("frame_rms_m", {})), float(d.get("s0_orientation_sigma_rad", 0.0)),
        )


def characterise(
    geometry: BenchGeometry,
    *,
    s0_points: ArrayLike,
    s1_points: ArrayLike,
    detector_points: ArrayLike,
    detector_betas: ArrayLike,
    s3_home_points: ArrayLike,
    incident_s0: ArrayLike,
    observation_s0: ArrayLike,
    sigma_m: float,
) -> Characterisation:
    """Build the characterisation from tracker points (T coordinates, nominal layout order).

    S0 and S1 by least-squares fits of their layouts; the detector axis and centre by a circle fit
    of the detector SMR over ``detector_betas`` (axis sign from the nominal axis); the tool from S3
    measured at the commanded home pose. ``incident_s0`` and ``observation_s0`` (K,3) come from the
    theodolite (or a characterisation file), already in S0.
    """
    s0 = fit_frame(geometry.layouts["S0"].coords, s0_points, sigma_m, "S0", "T")
    s1 = fit_frame(geometry.layouts["S1"].coords, s1_points, sigma_m, "S1", "T")
    s3 = fit_frame(geometry.layouts["S3"].coords, s3_home_points, sigma_m, "S3", "T")
    s0_t = s0.frame
    s1_s0 = s1.frame.relative_to(s0_t)
    s3_s0 = s3.frame.relative_to(s0_t)
    hint_t = s0_t.vector_to_parent(geometry.detector_axis_s0)
    circle = fit_circle(np.asarray(detector_points, float), direction_hint=hint_t)
    centre_s0 = s0_t.from_parent(circle.centre)
    axis_s0 = s0_t.vector_from_parent(circle.axis)
    flange_home_s0 = s1_s0.compose(geometry.home)
    tool = flange_home_s0.inverse().compose(s3_s0)
    table = AlphaTable.from_vectors(detector_betas, incident_s0, observation_s0)
    return Characterisation(
        s0_t, s1_s0, tool, centre_s0, axis_s0, np.asarray(table.v_incident), table,
        circle.rms_m, {"S0": s0.rms_m, "S1": s1.rms_m, "S3": s3.rms_m},
        float(np.sqrt(np.mean(s0.orientation_sigma ** 2))),
    )


@dataclass(frozen=True, eq=False)
class FieldPlan:
    """Commands for N fields: β, the desired and commanded S3 placement in S0, the flange in S1."""

    fields: Arr  # (N, 4) rad
    alpha: Arr  # (N,)
    beta: Arr  # (N,)
    s3_rotation_s0: Arr  # (N, 3, 3) desired
    s3_origin_s0: Arr  # (N, 3) desired
    command_rotation_s0: Arr  # (N, 3, 3) S3 as commanded (desired · R_corr)
    command_origin_s0: Arr  # (N, 3)
    flange_rotation_s1: Arr  # (N, 3, 3)
    flange_translation_s1: Arr  # (N, 3)
    correction_index: NDArray[np.int64] | None = None

    def __len__(self) -> int:
        return int(self.fields.shape[0])

    def take(self, idx: ArrayLike) -> FieldPlan:
        """The plan of the fields ``idx`` only (in that order), bit for bit the same rows."""
        i = np.asarray(idx, np.int64)
        ci = None if self.correction_index is None else self.correction_index[i]
        return FieldPlan(self.fields[i], self.alpha[i], self.beta[i], self.s3_rotation_s0[i],
                         self.s3_origin_s0[i], self.command_rotation_s0[i],
                         self.command_origin_s0[i], self.flange_rotation_s1[i],
                         self.flange_translation_s1[i], ci)

    def pose(self, i: int) -> tuple[Arr, Arr]:
        """The flange command for field ``i``: (rotation 3x3, translation m), S2 in S1."""
        return self.flange_rotation_s1[i], self.flange_translation_s1[i]

    def correction(self, i: int) -> tuple[Arr, Arr]:
        """The correction in field ``i``'s command, from the command itself: (R_corr, T_corr)
        with commanded = desired · R_corr and commanded origin = desired origin + T_corr."""
        return (self.s3_rotation_s0[i].T @ self.command_rotation_s0[i],
                self.command_origin_s0[i] - self.s3_origin_s0[i])

    def corrections(self, idx: ArrayLike | None = None) -> tuple[Arr, Arr]:
        """:meth:`correction` of the fields ``idx`` (all when None), stacked (K,3,3), (K,3)."""
        sel = slice(None) if idx is None else np.asarray(idx, dtype=np.int64)
        return (np.swapaxes(self.s3_rotation_s0[sel], -1, -2) @ self.command_rotation_s0[sel],
                self.command_origin_s0[sel] - self.s3_origin_s0[sel])

    def desired_s3(self, i: int) -> Frame:
        return Frame(self.s3_rotation_s0[i], self.s3_origin_s0[i], "S3", "S0")

    def commanded_s3(self, i: int) -> Frame:
        return Frame(self.command_rotation_s0[i], self.command_origin_s0[i], "S3", "S0")


def s3_from_flange(char: Characterisation, R_f: Arr, t_f: Arr) -> tuple[Arr, Arr]:
    """S3 in S0 for flange poses (S2 in S1), through the characterised S1 and tool: the inverse
    of :func:`flange_from_s3` (vectorised)."""
    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    R2 = R1 @ np.asarray(R_f, float)
    return (R2 @ char.tool.rotation,
            o1 + np.asarray(t_f, float) @ R1.T + R2 @ char.tool.origin)


def flange_from_s3(char: Characterisation, R3: Arr, o3: Arr) -> tuple[Arr, Arr]:
    """S2 in S1 for S3 placements (R3, o3) in S0, through the characterised tool (vectorised)."""
    Rt, tt = char.tool.rotation, char.tool.origin
    Rs1, ts1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    R2_s0 = _stack_times(R3, Rt.T)
    o2_s0 = o3 - (R2_s0.reshape(-1, 3) @ tt).reshape(o3.shape)  # R2·t_tool, all rows at once
    R_fl = np.swapaxes(_stack_times(np.swapaxes(R2_s0, -1, -2), Rs1), -1, -2)  # (R2ᵀ·Rs1)ᵀ
    t_fl = (o2_s0 - ts1) @ Rs1  # Rs1ᵀ·(o − t)
    return R_fl, t_fl


def _stack_times(stack: Arr, M: Arr) -> Arr:
    """``stack (..., 3, 3) @ M (3, 3)`` as one (3N × 3)·(3 × 3) product: numpy's stacked matmul
    loops over the 3×3 matrices, a single BLAS call on the stacked rows is ~3× faster."""
    return (np.ascontiguousarray(stack).reshape(-1, 3) @ M).reshape(stack.shape)


#: the secant refinement of β stops when every field's α is matched to this (0.2 µarcsec): on a
#: twin-measured table the first residual is ~1e-3", the second ~3e-8"; on an exact one, zero
_BETA_CONVERGED_RAD = 1e-12


def _consistent_beta(
    char: Characterisation, alpha: Arr, branch: str | None, steps: int = 3
) -> tuple[Arr, Arr]:
    """β from the α(β) table, refined so the interpolated V_observation(β) makes exactly α.

    Interpolating α(β) and the observation vectors separately disagrees by up to ~1" between
    table nodes; a few secant steps on the vector interpolation remove that inconsistency, so
    the two-rotation alignment can put both vectors exactly. The steps stop once converged.
    """
    table = char.alpha_table
    beta = table.beta_for(alpha, branch=branch)
    lo, hi = table.beta[0], table.beta[-1]
    slope = np.gradient(table.alpha, table.beta)
    for _ in range(steps):
        obs = observation_slerp(table, beta)
        residual = alpha - angle_between(char.incident_s0, obs)
        if not np.any(np.abs(residual) > _BETA_CONVERGED_RAD):
            return beta, obs  # converged: the vectors at this β are the answer
        beta = np.clip(beta + residual / np.interp(beta, table.beta, slope), lo, hi)
    return beta, observation_slerp(table, beta)


def observation_slerp(table: AlphaTable, beta: ArrayLike) -> Arr:
    """V_observation(β) by spherical interpolation between the characterised nodes.

    The detector turns about an axis, so between two nodes its direction follows an arc: slerp
    is exact for a great circle at constant rate, where component-wise interpolation is off by
    up to ~1" at 4° node spacing.
    """
    if table.v_observation is None:
        raise ValueError("the alpha(beta) table carries no observation vectors")
    b = np.asarray(beta, dtype=float)
    nodes, vecs = table.beta, table.v_observation
    if np.any((b < nodes[0]) | (b > nodes[-1])):
        raise ValueError(
            f"beta outside the characterised range [{np.degrees(nodes[0]):.6g}, "
            f"{np.degrees(nodes[-1]):.6g}] deg"
        )
    # the arc of each node interval once (a handful), then gathered per query
    arc = np.arctan2(np.linalg.norm(np.cross(vecs[:-1], vecs[1:]), axis=-1),
                     np.sum(vecs[:-1] * vecs[1:], axis=-1))
    small_arc = arc < 1e-9
    sin_arc = np.where(small_arc, 1.0, np.sin(arc))
    j = np.clip(np.searchsorted(nodes, b, side="right") - 1, 0, len(nodes) - 2)
    t = ((b - nodes[j]) / (nodes[j + 1] - nodes[j]))[..., None]
    v0, v1 = vecs[j], vecs[j + 1]
    omega, small, so = arc[j][..., None], small_arc[j][..., None], sin_arc[j][..., None]
    w0 = np.where(small, 1 - t, np.sin((1 - t) * omega) / so)
    w1 = np.where(small, t, np.sin(t * omega) / so)
    v = w0 * v0 + w1 * v1
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def achieved_angles(char: Characterisation, s3_rotation_s0: ArrayLike, beta: ArrayLike
                    ) -> Arr:
    """The field angles ``(..., 4)`` (θi, φi, θs, φs, rad) that a sample at S3 rotation
    ``s3_rotation_s0`` (S3's axes in S0) and the stage at ``beta`` realise: V_incident and
    V_observation(β) of the characterisation taken into S3 and read back by eq. 11 inverted
    (:func:`~bsdf_instrument.alignment.angles_from_vectors`, φ in [0, 2π)). The inverse of what
    :func:`plan_fields` commands."""
    R = np.asarray(s3_rotation_s0, float)
    v_inc = np.broadcast_to(char.incident_s0, R.shape[:-1])
    v_obs = observation_slerp(char.alpha_table, beta)
    to_s3 = "...ji,...j->...i"  # Rᵀ·v: the vector in S3
    return angles_from_vectors(np.einsum(to_s3, R, v_inc), np.einsum(to_s3, R, v_obs))


def plan_fields(
    char: Characterisation,
    fields: ArrayLike,
    compensation: CompensationTable | None = None,
    *,
    method: str = "nearest",
    branch: str | None = None,
) -> FieldPlan:
    """Plan ``fields (N, 4)`` rad: β, the alignment, the correction lookup and the flange command.

    Raises ValueError naming the α of a field outside the characterised α(β) range.
    """
    f = np.atleast_2d(np.asarray(fields, dtype=float))
    if f.ndim != 2 or f.shape[1] != 4:
        raise ValueError(f"fields must have shape (N, 4) = (θi, φi, θs, φs), got {f.shape}")
    v_inc, v_obs = field_vectors(f[:, 0], f[:, 1], f[:, 2], f[:, 3])
    alpha = angle_between(v_inc, v_obs)  # eq. 12 (field_alpha, without recomputing eq. 11)
    beta, v_obs_s0 = _consistent_beta(char, alpha, branch)
    incident = np.broadcast_to(char.incident_s0, v_inc.shape)
    R_des = two_rotation_alignment(v_inc, v_obs, incident, v_obs_s0)
    o_des = np.broadcast_to(char.detector_centre_s0, (len(f), 3)).copy()
    index = None
    if compensation is not None:
        R_corr, T_corr, index = compensation.lookup_keys(keys_from_vectors(v_inc, v_obs),
                                                         method=method)
        R_cmd = R_des @ R_corr
        o_cmd = o_des + T_corr
    else:
        R_cmd, o_cmd = R_des, o_des
    R_fl, t_fl = flange_from_s3(char, R_cmd, o_cmd)
    return FieldPlan(f, alpha, beta, R_des, o_des, R_cmd, o_cmd, R_fl, t_fl, index)


def s3_from_points(
    char: Characterisation, geometry: BenchGeometry, points_tracker: ArrayLike, sigma_m: float
) -> FrameFit:
    """S3 measured by the tracker, as a fit expressed in S0 (covariance rotated into S0)."""
    fit = fit_frame(geometry.layouts["S3"].coords, points_tracker, sigma_m, "S3", "T")
    s0 = char.s0_in_tracker
    frame_s0 = fit.frame.relative_to(s0)
    cov_s0 = s0.rotation.T @ fit.covariance @ s0.rotation
    return FrameFit(frame_s0, cov_s0, fit.residuals, fit.rms_m)


def correction_for(plan: FieldPlan, i: int, measured_s3: Frame) -> tuple[Arr, Arr]:
    """(R_corr, T_corr) for field ``i`` after measuring S3, in the table's convention.

    With C the commanded S3 rotation, M the measured one and D the desired one, the next command
    is ``C·Mᵀ·D`` — it cancels a robot error acting on either side of the command (M = E·C or
    M = C·E) and iterates to D. In eq. 16's form (command = D·R_corr) that is
    ``R_corr = Dᵀ·C·Mᵀ·D``. T_corr moves the commanded origin by (desired − measured).
    """
    D = plan.s3_rotation_s0[i]
    C = plan.command_rotation_s0[i]
    M = measured_s3.rotation
    R_next = C @ M.T @ D
    R_corr = D.T @ R_next
    o_next = plan.command_origin_s0[i] + (plan.s3_origin_s0[i] - measured_s3.origin)
    return R_corr, o_next - plan.s3_origin_s0[i]


def replan_with(plan: FieldPlan, char: Characterisation, i: int, r_corr: Arr, t_corr: Arr
                ) -> tuple[Arr, Arr, Arr, Arr]:
    """Commanded S3 (R, o) and flange (R, t) for field ``i`` with a given correction."""
    R_cmd = plan.s3_rotation_s0[i] @ r_corr
    o_cmd = plan.s3_origin_s0[i] + t_corr
    R_fl, t_fl = flange_from_s3(char, R_cmd, o_cmd)
    return R_cmd, o_cmd, R_fl, t_fl


def orientation_error_s0(plan: FieldPlan, i: int, measured_s3: Frame) -> Arr:
    """Rotation vector of R_actual·R_desired⁻¹ on the S0 axes (rad), Table 2's statistic."""
    return orientation_error(measured_s3.rotation, plan.s3_rotation_s0[i])
