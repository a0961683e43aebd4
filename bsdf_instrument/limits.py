"""Safety limits, checked on every commanded pose and stage angle before anything moves.

The limits come from the bench file's ``limits:`` mapping (file units: m, deg, arcsec, m/s, m/s²;
SI inside) and cover, each optional:

* robot workspace — the flange origin (S2) in S1 inside an axis-aligned box and/or a sphere;
* sample envelope — the sample, a disc or rectangle in the XY plane of S3 centred on its origin,
  must stay inside a box in S0 and above a floor (S0 z, +Z up as the nominal detector axis);
* tool speed and acceleration — a requested value above the maximum is REFUSED (a violation), not
  clamped: a clamp would silently change the move timing and hide a wrong sequence or bench file;
* fine-control corrections — a correction larger than the bound (rotation angle, translation) means
  a tracker or frame error: fault, do not move;
* stage soft limits on β;
* keep-out between the detector arm and the sample/robot while the stage turns (see
  :func:`sweep_clearance` and docs/safety.md for the geometry).

Every ``check_*`` returns a list of :class:`Violation` (empty = allowed) and never raises on bad
numbers (a non-finite value is itself a violation); :func:`raise_if` turns them into a
:class:`drivers.errors.LimitViolation`. Pure computation, no I/O.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument import so3
from bsdf_instrument.joint_checks import (
    AMBIGUITY_RAD,
    JOINT_NAMES,
    JointLimits,
    JointPathResult,
    branch_text,
    joint_path_checks,
    parse_joint_limits,
)
from bsdf_instrument.kinematics import ArmSetup, forward
from bsdf_instrument.kinematics import branch as kinematic_branch
from bsdf_instrument.planning import Characterisation, FieldPlan, s3_from_flange
from bsdf_instrument.units import ARCSEC
from drivers.errors import ConfigurationError, LimitViolation

Arr = NDArray[np.float64]

KINDS: tuple[str, ...] = (
    "workspace_box", "workspace_sphere", "sample_box", "sample_floor", "speed", "acceleration",
    "correction_rotation", "correction_translation", "stage_beta", "keep_out", "non_finite",
    "alpha_range", "joint_reach", "branch_flip", "joint_path", "joint_limit", "singularity",
    "joint_move",
)
"""Every violation kind, in report order."""


# --- values --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lo <= p <= hi`` (m), in the frame its owner names."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def margin(self, points: Arr) -> tuple[Arr, Arr]:
        """Signed distance inside (m, >= 0 inside) and the axis (0..2) of the closest face."""
        p = np.asarray(points, float)
        per_axis = np.minimum(p - np.asarray(self.lo), np.asarray(self.hi) - p)
        return per_axis.min(axis=-1), per_axis.argmin(axis=-1)


@dataclass(frozen=True)
class Sphere:
    """Ball of ``radius`` (m) about ``centre``, in the frame its owner names."""

    centre: tuple[float, float, float]
    radius: float

    def margin(self, points: Arr) -> Arr:
        return self.radius - np.linalg.norm(np.asarray(points, float) - self.centre, axis=-1)


@dataclass(frozen=True)
class SampleEnvelope:
    """The sample as a flat ``disc`` (size = (diameter, diameter)) or ``rectangle`` (size along S3
    X, Y) centred on the S3 origin in its XY plane, and where it may go in S0."""

    shape: str
    size: tuple[float, float]
    box_s0: Box | None = None
    floor_z_s0: float | None = None

    def half_extent_s0(self, s3_rotation: Arr) -> Arr:
        """Half-extent (..., 3) of the sample along the S0 axes for S3 rotations (..., 3, 3).

        Exact: a rectangle's extreme points are corners; a disc of radius a with unit normal n
        reaches a·sqrt(1 − n_k²) along axis k.
        """
        R = np.asarray(s3_rotation, float)
        if self.shape == "disc":
            n = R[..., :, 2]
            return 0.5 * self.size[0] * np.sqrt(np.clip(1.0 - n * n, 0.0, 1.0))
        return 0.5 * (np.abs(R[..., :, 0]) * self.size[0] + np.abs(R[..., :, 1]) * self.size[1])

    def local_points(self, rings: int = 3, per_ring: int = 24) -> Arr:
        """Points covering the sample (S3 coordinates, z = 0) for the keep-out distance.

        Spacing at most ~size/(2·rings) radially and π·size/per_ring along the rim.
        """
        if self.shape == "disc":
            a = 0.5 * self.size[0]
            ang = np.linspace(0.0, 2 * np.pi, per_ring, endpoint=False)
            pts = [np.zeros((1, 3))]
            for k in range(1, rings + 1):
                r = a * k / rings
                pts.append(np.stack([r * np.cos(ang), r * np.sin(ang), np.zeros_like(ang)], -1))
            return np.concatenate(pts)
        n = 2 * rings + 1
        u = np.linspace(-0.5, 0.5, n)
        x, y = np.meshgrid(u * self.size[0], u * self.size[1])
        return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], -1)

    def cover_radius(self, rings: int = 3, per_ring: int = 24) -> float:
        """Every point of the sample lies within this distance of a :meth:`local_points` point,
        so inflating those points by it makes the keep-out distance a safe lower bound."""
        if self.shape == "disc":
            a = 0.5 * self.size[0]
            return math.hypot(0.5 * a / rings, a * math.pi / per_ring)
        n = 2 * rings
        return 0.5 * math.hypot(self.size[0] / n, self.size[1] / n)


@dataclass(frozen=True)
class KeepOut:
    """The detector arm: a segment along V_observation(β) from ``arm_inner_radius_m`` to
    ``arm_outer_radius_m`` from the rotation centre, shifted by ``arm_axial_offset_m`` along the
    detector axis, with a clearance radius ``clearance_m`` around it. The robot is the tool segment
    from the S3 origin to the flange origin, thickened by ``tool_radius_m`` (the sample holder),
    ending in a ball of ``flange_radius_m`` at the flange (make it cover the wrist)."""

    arm_inner_radius_m: float
    arm_outer_radius_m: float
    clearance_m: float
    arm_axial_offset_m: float = 0.0
    flange_radius_m: float = 0.0
    tool_radius_m: float = 0.0


@dataclass(frozen=True)
class SafetyLimits:
    """Every configured limit (SI). ``None`` = not configured, not checked (see :meth:`unchecked`).
    """

    workspace_box_s1: Box | None = None
    workspace_sphere_s1: Sphere | None = None
    sample: SampleEnvelope | None = None
    max_tool_speed_m_s: float | None = None
    max_tool_acceleration_m_s2: float | None = None
    max_correction_rotation_rad: float | None = None
    max_correction_translation_m: float | None = None
    beta_min_rad: float | None = None
    beta_max_rad: float | None = None
    keep_out: KeepOut | None = None
    #: ``limits.joints`` (margins of the joint-space checks; used when the bench names an arm)
    joints: JointLimits | None = None

    def unchecked(self) -> list[str]:
        """Names of the limits that are not configured (so a dry run cannot vouch for them)."""
        out = []
        if self.workspace_box_s1 is None and self.workspace_sphere_s1 is None:
            out.append("workspace")
        if self.sample is None or (self.sample.box_s0 is None and self.sample.floor_z_s0 is None):
            out.append("sample envelope")
        if self.max_tool_speed_m_s is None:
            out.append("speed.max_tool_speed_m_s")
        if self.max_tool_acceleration_m_s2 is None:
            out.append("speed.max_tool_acceleration_m_s2")
        if self.max_correction_rotation_rad is None:
            out.append("correction.max_rotation_arcsec")
        if self.max_correction_translation_m is None:
            out.append("correction.max_translation_m")
        if self.beta_min_rad is None and self.beta_max_rad is None:
            out.append("stage")
        if self.keep_out is None:
            out.append("keep_out")
        if self.joints is None:
            out.append("joints (singularity margins, joint move bound)")
        return out

    def correction_allowance_m(self, lever_m: float) -> float:
        """How far a point ``lever_m`` from the S3 origin may move because of an allowed
        correction (translation bound + rotation bound × lever); 0 if the bounds are unset."""
        return (self.max_correction_translation_m or 0.0) + (
            (self.max_correction_rotation_rad or 0.0) * lever_m)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, file: str | None = None) -> SafetyLimits:
        """Build from the bench file's ``limits:`` mapping (file units); see docs/safety.md."""
        return _parse(d or {}, file)

    def to_dict(self) -> dict[str, Any]:
        """The file form (file units), so ``from_dict(to_dict())`` round-trips."""
        out: dict[str, Any] = {}
        ws: dict[str, Any] = {}
        if self.workspace_box_s1 is not None:
            ws["box_s1_m"] = {"min": list(self.workspace_box_s1.lo),
                              "max": list(self.workspace_box_s1.hi)}
        if self.workspace_sphere_s1 is not None:
            ws["sphere_s1_m"] = {"centre": list(self.workspace_sphere_s1.centre),
                                 "radius": self.workspace_sphere_s1.radius}
        if ws:
            out["workspace"] = ws
        if self.sample is not None:
            s: dict[str, Any] = {"shape": self.sample.shape}
            if self.sample.shape == "disc":
                s["diameter_m"] = self.sample.size[0]
            else:
                s["size_m"] = list(self.sample.size)
            if self.sample.box_s0 is not None:
                s["box_s0_m"] = {"min": list(self.sample.box_s0.lo),
                                 "max": list(self.sample.box_s0.hi)}
            if self.sample.floor_z_s0 is not None:
                s["floor_z_s0_m"] = self.sample.floor_z_s0
            out["sample"] = s
        sp = {k: v for k, v in (("max_tool_speed_m_s", self.max_tool_speed_m_s),
                                ("max_tool_acceleration_m_s2", self.max_tool_acceleration_m_s2))
              if v is not None}
        if sp:
            out["speed"] = sp
        co: dict[str, Any] = {}
        if self.max_correction_rotation_rad is not None:
            co["max_rotation_arcsec"] = self.max_correction_rotation_rad / ARCSEC
        if self.max_correction_translation_m is not None:
            co["max_translation_m"] = self.max_correction_translation_m
        if co:
            out["correction"] = co
        st: dict[str, Any] = {}
        if self.beta_min_rad is not None:
            st["beta_min_deg"] = math.degrees(self.beta_min_rad)
        if self.beta_max_rad is not None:
            st["beta_max_deg"] = math.degrees(self.beta_max_rad)
        if st:
            out["stage"] = st
        if self.keep_out is not None:
            k = self.keep_out
            out["keep_out"] = {"arm_inner_radius_m": k.arm_inner_radius_m,
                               "arm_outer_radius_m": k.arm_outer_radius_m,
                               "clearance_m": k.clearance_m,
                               "arm_axial_offset_m": k.arm_axial_offset_m,
                               "flange_radius_m": k.flange_radius_m,
                               "tool_radius_m": k.tool_radius_m}
        if self.joints is not None:
            out["joints"] = self.joints.to_dict()
        return out


# --- parsing -------------------------------------------------------------------------------------
#: sanity bounds of the ``limits:`` numbers (docs/safety.md "Ranges"): every coordinate and length
#: within 1 km, every positive length (radii, clearance, correction translation) at least 1 µm,
#: speeds and accelerations at least 1e-6 and at most 100 m/s / 1000 m/s², the correction
#: rotation bound in [0.001, 648000] arcsec (half a turn)
MAX_LENGTH_M = 1000.0
MIN_LENGTH_M = 1e-6
MAX_SPEED_M_S = 100.0
MAX_ACCELERATION_M_S2 = 1000.0
MIN_RATE = 1e-6
CORRECTION_ARCSEC_RANGE = (1e-3, 648000.0)

_SCHEMA: dict[str, tuple[str, ...]] = {
    "": ("workspace", "sample", "speed", "correction", "stage", "keep_out", "joints"),
    "joints": ("singularity", "max_joint_move_deg", "limit_margin_deg", "path_samples",
               "unwind"),
    "joints.singularity": ("wrist_min_sin", "elbow_min_sin", "shoulder_min_m"),
    "workspace": ("box_s1_m", "sphere_s1_m"),
    "sample": ("shape", "diameter_m", "size_m", "box_s0_m", "floor_z_s0_m"),
    "speed": ("max_tool_speed_m_s", "max_tool_acceleration_m_s2"),
    "correction": ("max_rotation_arcsec", "max_translation_m"),
    "stage": ("beta_min_deg", "beta_max_deg"),
    "keep_out": ("arm_inner_radius_m", "arm_outer_radius_m", "clearance_m", "arm_axial_offset_m",
                 "flange_radius_m", "tool_radius_m"),
}


class _Reader:
    def __init__(self, file: str | None) -> None:
        self.file = file

    def fail(self, field: str, value: object, message: str, hint: str | None = None) -> NoReturn:
        raise ConfigurationError(message, file=self.file, field=field, value=value,
                                 hint=hint or "see bsdf_instrument/docs/safety.md")

    def section(self, d: Any, name: str) -> Mapping[str, Any]:
        path = f"limits.{name}" if name else "limits"
        if not isinstance(d, Mapping):
            self.fail(path, d, f"expected a mapping, got {d!r}")
        known = _SCHEMA[name]
        for key in d:
            if key not in known:
                close = difflib.get_close_matches(str(key), known, n=1)
                hint = f"did you mean {close[0]!r}?" if close else f"known keys: {', '.join(known)}"
                self.fail(f"{path}.{key}", d[key], "unknown key", hint)
        return d

    def req(self, d: Mapping[str, Any], key: str, path: str, *, positive: bool = False,
            lo: float | None = None, hi: float = MAX_LENGTH_M) -> float:
        v = self.num(d, key, path, positive=positive, required=True, lo=lo, hi=hi)
        if v is None:  # pragma: no cover - num() raises first
            self.fail(f"{path}.{key}", None, "is required")
        return v

    def num(self, d: Mapping[str, Any], key: str, path: str, *, positive: bool = False,
            required: bool = False, lo: float | None = None, hi: float = MAX_LENGTH_M
            ) -> float | None:
        """``d[key]`` as a finite float; ``positive``: > 0 and at least ``lo`` (default 1 µm);
        always within ±``hi`` (default 1 km), so no later product overflows."""
        if key not in d or d[key] is None:
            if required:
                self.fail(f"{path}.{key}", None, "is required")
            return None
        v = d[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            self.fail(f"{path}.{key}", v, f"expected a finite number, got {v!r}")
        if positive and v <= 0:
            self.fail(f"{path}.{key}", v, f"must be > 0, got {v!r}")
        floor = (MIN_LENGTH_M if lo is None else lo) if positive else -hi
        if not floor <= v <= hi:
            self.fail(f"{path}.{key}", v, f"must be in [{floor:g}, {hi:g}], got {v!r}")
        return float(v)

    def vec3(self, v: Any, field: str) -> tuple[float, float, float]:
        x, y, z = self.vec(v, field, 3)
        return x, y, z

    def vec(self, v: Any, field: str, n: int = 3) -> tuple[float, ...]:
        ok = isinstance(v, Sequence) and not isinstance(v, str) and len(v) == n and all(
            not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x) for x in v)
        if not ok:
            self.fail(field, v, f"expected {n} finite numbers, got {v!r}")
        if any(abs(x) > MAX_LENGTH_M for x in v):
            self.fail(field, v, f"coordinates must be within ±{MAX_LENGTH_M:g} m, got {v!r}")
        return tuple(float(x) for x in v)

    def box(self, v: Any, field: str) -> Box:
        if not isinstance(v, Mapping) or set(v) != {"min", "max"}:
            self.fail(field, v, "expected {min: [x, y, z], max: [x, y, z]}")
        lo, hi = self.vec3(v["min"], f"{field}.min"), self.vec3(v["max"], f"{field}.max")
        if not all(a < b for a, b in zip(lo, hi, strict=True)):
            self.fail(field, v, f"min must be below max on every axis, got min {list(lo)} "
                                f"max {list(hi)}")
        return Box(lo, hi)


def _parse(d: Mapping[str, Any], file: str | None) -> SafetyLimits:
    r = _Reader(file)
    top = r.section(d, "")
    kw: dict[str, Any] = {}
    if "workspace" in top:
        ws = r.section(top["workspace"], "workspace")
        if "box_s1_m" in ws:
            kw["workspace_box_s1"] = r.box(ws["box_s1_m"], "limits.workspace.box_s1_m")
        if "sphere_s1_m" in ws:
            f = "limits.workspace.sphere_s1_m"
            sph = ws["sphere_s1_m"]
            if not isinstance(sph, Mapping) or set(sph) != {"centre", "radius"}:
                r.fail(f, sph, "expected {centre: [x, y, z], radius: r}")
            radius = r.req(sph, "radius", f, positive=True)
            kw["workspace_sphere_s1"] = Sphere(r.vec3(sph["centre"], f"{f}.centre"), radius)
    if "sample" in top:
        s = r.section(top["sample"], "sample")
        shape = s.get("shape", "disc")
        if shape not in ("disc", "rectangle"):
            r.fail("limits.sample.shape", shape, "expected 'disc' or 'rectangle'")
        if shape == "disc":
            if "size_m" in s:
                r.fail("limits.sample.size_m", s["size_m"], "a disc takes diameter_m, not size_m")
            dia = r.req(s, "diameter_m", "limits.sample", positive=True)
            size: tuple[float, float] = (dia, dia)
        else:
            if "diameter_m" in s:
                r.fail("limits.sample.diameter_m", s["diameter_m"],
                       "a rectangle takes size_m: [x, y], not diameter_m")
            if "size_m" not in s:
                r.fail("limits.sample.size_m", None, "is required for a rectangle")
            w, h = r.vec(s["size_m"], "limits.sample.size_m", 2)
            size = (w, h)
            if min(size) < MIN_LENGTH_M:
                r.fail("limits.sample.size_m", s["size_m"], f"sides must be >= {MIN_LENGTH_M:g} m")
        box = r.box(s["box_s0_m"], "limits.sample.box_s0_m") if "box_s0_m" in s else None
        kw["sample"] = SampleEnvelope(shape, size, box, r.num(s, "floor_z_s0_m", "limits.sample"))
    if "speed" in top:
        sp = r.section(top["speed"], "speed")
        kw["max_tool_speed_m_s"] = r.num(sp, "max_tool_speed_m_s", "limits.speed", positive=True,
                                         lo=MIN_RATE, hi=MAX_SPEED_M_S)
        kw["max_tool_acceleration_m_s2"] = r.num(sp, "max_tool_acceleration_m_s2", "limits.speed",
                                                 positive=True, lo=MIN_RATE,
                                                 hi=MAX_ACCELERATION_M_S2)
    if "correction" in top:
        co = r.section(top["correction"], "correction")
        rot = r.num(co, "max_rotation_arcsec", "limits.correction", positive=True,
                    lo=CORRECTION_ARCSEC_RANGE[0], hi=CORRECTION_ARCSEC_RANGE[1])
        kw["max_correction_rotation_rad"] = None if rot is None else rot * ARCSEC
        kw["max_correction_translation_m"] = r.num(co, "max_translation_m", "limits.correction",
                                                   positive=True)
    if "stage" in top:
        st = r.section(top["stage"], "stage")
        lo = r.num(st, "beta_min_deg", "limits.stage", hi=math.inf)
        hi = r.num(st, "beta_max_deg", "limits.stage", hi=math.inf)
        if lo is not None and hi is not None and not lo < hi:
            r.fail("limits.stage", dict(st), f"beta_min_deg ({lo}) must be below beta_max_deg "
                                             f"({hi})")
        for name, v in (("beta_min_deg", lo), ("beta_max_deg", hi)):
            if v is not None and abs(v) > 360:
                r.fail(f"limits.stage.{name}", v, "must be within ±360 deg")
        kw["beta_min_rad"] = None if lo is None else math.radians(lo)
        kw["beta_max_rad"] = None if hi is None else math.radians(hi)
    if "keep_out" in top:
        k = r.section(top["keep_out"], "keep_out")
        p = "limits.keep_out"
        inner = r.req(k, "arm_inner_radius_m", p)
        outer = r.req(k, "arm_outer_radius_m", p, positive=True)
        if not 0 <= inner < outer:
            r.fail(f"{p}.arm_inner_radius_m", inner,
                   f"must be >= 0 and below arm_outer_radius_m ({outer})")
        clearance = r.req(k, "clearance_m", p, positive=True)
        radii = {}
        for name in ("flange_radius_m", "tool_radius_m"):
            radii[name] = r.num(k, name, p) or 0.0
            if radii[name] < 0:
                r.fail(f"{p}.{name}", radii[name], "must be >= 0")
        kw["keep_out"] = KeepOut(inner, outer, clearance,
                                 r.num(k, "arm_axial_offset_m", p) or 0.0, **radii)
    if "joints" in top:
        kw["joints"] = parse_joint_limits(top["joints"], r)
    return SafetyLimits(**kw)


# --- violations ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Violation:
    """One refused command: what (``kind``), for which field, the value against the limit."""

    kind: str
    message: str
    value: float
    limit: float
    unit: str
    index: int | None = None
    field_deg: tuple[float, float, float, float] | None = None
    phase: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe (non-finite numbers become None)."""
        def fin(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {"kind": self.kind, "message": self.message, "value": fin(self.value),
                "limit": fin(self.limit), "unit": self.unit, "index": self.index,
                "field_deg": None if self.field_deg is None else list(self.field_deg),
                "phase": self.phase}


def raise_if(violations: Sequence[Violation]) -> None:
    """Raise :class:`LimitViolation` with the first message and the count; nothing if empty."""
    if violations:
        n = len(violations)
        raise LimitViolation(
            f"{violations[0].message} ({n} limit violation{'s' if n > 1 else ''} in all); "
            "nothing was moved",
            hint="run the sequence with --dry-run to list every violation, then fix the sequence "
                 "or the bench file's limits",
        )


@dataclass(frozen=True)
class _Where:
    """Labels of N commands: field indices, field angles (rad) and phase name(s)."""

    index: NDArray[np.int64] | None
    fields: Arr | None
    phase: str | Sequence[str] | None
    #: per command, the step's name in the report (``phases[2] acquire, field 14``, ``park
    #: pose``) instead of "<phase> field|step <index>"; None: that default
    steps: Sequence[str | None] | None = None
    #: row j of the checked arrays is command ``offset + j`` of these labels (a chunk's rows)
    offset: int = 0

    @classmethod
    def of(cls, n: int, index: ArrayLike | None, fields: ArrayLike | None,
           phase: str | Sequence[str] | None) -> _Where:
        idx = None if index is None else np.broadcast_to(np.asarray(index, np.int64), (n,))
        f = None if fields is None else np.broadcast_to(np.asarray(fields, float), (n, 4))
        return cls(idx, f, phase)

    def label(self, j: int) -> tuple[str, dict[str, Any]]:
        j += self.offset
        kw: dict[str, Any] = {}
        parts = []
        phase = self.phase if isinstance(self.phase, str) or self.phase is None else self.phase[j]
        step = None if self.steps is None else self.steps[j]
        if phase is not None:
            kw["phase"] = phase
            if step is None:
                parts.append(f"{phase} ")
        if step is not None:
            parts.append(f"{step} ")
        if self.index is not None:
            kw["index"] = int(self.index[j])
            has_field = self.fields is None or bool(np.all(np.isfinite(self.fields[j])))
            if step is None:
                parts.append(f"{'field' if has_field else 'step'} {int(self.index[j])} ")
        if self.fields is not None and np.all(np.isfinite(self.fields[j])):
            deg = tuple(round(math.degrees(float(a)), 4) for a in self.fields[j])
            kw["field_deg"] = deg
            parts.append("(θi, φi, θs, φs) = ({:g}, {:g}, {:g}, {:g}) deg ".format(*deg))
        text = "".join(parts).strip() or "command"
        return text, kw


def _emit(where: _Where, kind: str, bad: Arr, value: Arr, limit: float | Arr, unit: str,
          what: str, extra: Callable[[int], str] | None = None) -> list[Violation]:
    """One Violation per flagged command; ``what`` is formatted with value/limit/unit and
    ``extra(row)`` is appended to the message."""
    out = []
    lim = np.broadcast_to(np.asarray(limit, float), np.shape(bad))
    for j in np.flatnonzero(bad):
        text, kw = where.label(int(j))
        v, li = float(value[j]), float(lim[j])
        msg = f"{text}: {what.format(value=v, limit=li, unit=unit)}"
        if extra is not None:
            msg += extra(int(j))
        out.append(Violation(kind, msg, v, li, unit, **kw))
    return out


def _finite_rows(*arrays: Arr) -> Arr:
    ok = np.ones(np.shape(arrays[0])[0], bool)
    for a in arrays:
        ok &= np.all(np.isfinite(np.asarray(a, float).reshape(len(ok), -1)), axis=1)
    return ok


# --- single checks (vectorised over a leading axis) -----------------------------------------------
def check_pose(limits: SafetyLimits, flange_R: ArrayLike, flange_t: ArrayLike, s3_R: ArrayLike,
               s3_o: ArrayLike, *, field: ArrayLike | None = None,
               index: ArrayLike | None = None, phase: str | None = None) -> list[Violation]:
    """Workspace (flange origin in S1) and sample envelope (S3 placement in S0) of one pose or a
    stack of N poses. ``field`` (4,) or (N, 4) rad and ``index`` label the messages. A non-finite
    pose is a violation. ``flange_R`` is checked for finiteness only (no orientation limits)."""
    fR = np.asarray(flange_R, float).reshape(-1, 3, 3)
    ft = np.asarray(flange_t, float).reshape(-1, 3)
    R3 = np.asarray(s3_R, float).reshape(-1, 3, 3)
    o3 = np.asarray(s3_o, float).reshape(-1, 3)
    where = _Where.of(len(ft), index, field, phase)
    return _pose_checks(limits, fR, ft, R3, o3, where)[0]


def _pose_checks(limits: SafetyLimits, fR: Arr, ft: Arr, R3: Arr, o3: Arr, where: _Where
                 ) -> tuple[list[Violation], dict[str, float]]:
    ok = _finite_rows(fR, ft, R3, o3)
    out = _emit(where, "non_finite", ~ok, np.full(len(ok), np.nan), np.nan, "",
                "the pose is not finite (planning produced NaN/inf); refused")
    margins: dict[str, float] = {}
    ft = np.where(ok[:, None], ft, 0.0)
    R3 = np.where(ok[:, None, None], R3, np.eye(3))
    o3 = np.where(ok[:, None], o3, 0.0)
    if limits.workspace_box_s1 is not None:
        m, ax = limits.workspace_box_s1.margin(ft)
        m = np.where(ok, m, np.inf)
        margins["workspace_box"] = float(m.min(initial=np.inf))
        value, face = _box_face(limits.workspace_box_s1, ft, ft, ax)
        out += _emit(where, "workspace_box", m < 0, value, face, "m",
                     "flange origin outside the workspace box in S1", _axis_text(ax, value, face))
    if limits.workspace_sphere_s1 is not None:
        sph = limits.workspace_sphere_s1
        m = np.where(ok, sph.margin(ft), np.inf)
        margins["workspace_sphere"] = float(m.min(initial=np.inf))
        out += _emit(where, "workspace_sphere", m < 0, sph.radius - m, sph.radius, "m",
                     "flange origin {value:.4g} m from the workspace sphere centre in S1, beyond "
                     "its radius {limit:.4g} m")
    env = limits.sample
    if env is not None and (env.box_s0 is not None or env.floor_z_s0 is not None):
        half = env.half_extent_s0(R3)
        if env.box_s0 is not None:
            low, high = o3 - half, o3 + half
            per = np.minimum(low - np.asarray(env.box_s0.lo), np.asarray(env.box_s0.hi) - high)
            m = np.where(ok, per.min(-1), np.inf)
            ax = per.argmin(-1)
            margins["sample_box"] = float(m.min(initial=np.inf))
            value, face = _box_face(env.box_s0, low, high, ax)
            out += _emit(where, "sample_box", m < 0, value, face, "m",
                         "the sample leaves its box in S0", _axis_text(ax, value, face))
        if env.floor_z_s0 is not None:
            lowest = o3[:, 2] - half[:, 2]
            m = np.where(ok, lowest - env.floor_z_s0, np.inf)
            margins["sample_floor"] = float(m.min(initial=np.inf))
            out += _emit(where, "sample_floor", m < 0, lowest, env.floor_z_s0, "m",
                         "the sample's lowest point z = {value:.4g} m in S0 is below the floor "
                         "z = {limit:.4g} m")
    return out, margins


def _box_face(box: Box, low: Arr, high: Arr, ax: NDArray[np.int64]) -> tuple[Arr, Arr]:
    """The offending extreme coordinate and the face it crosses, on each row's worst axis."""
    rows = np.arange(len(ax))
    lo, hi = np.asarray(box.lo)[ax], np.asarray(box.hi)[ax]
    below = low[rows, ax] - lo < hi - high[rows, ax]
    return np.where(below, low[rows, ax], high[rows, ax]), np.where(below, lo, hi)


def _axis_text(ax: NDArray[np.int64], value: Arr, face: Arr) -> Callable[[int], str]:
    def text(j: int) -> str:
        rel = "<" if value[j] < face[j] else ">"
        return f": {'xyz'[int(ax[j])]} = {value[j]:.4g} m {rel} {face[j]:.4g} m"
    return text


def check_correction(limits: SafetyLimits, r_corr: ArrayLike, t_corr: ArrayLike, *,
                     field: ArrayLike | None = None, index: ArrayLike | None = None,
                     phase: str | None = None) -> list[Violation]:
    """A fine-control correction (R_corr (…,3,3), T_corr (…,3) m) larger than the bound means a
    tracker or frame error: a violation (fault, do not move). Non-finite is a violation too."""
    R = np.asarray(r_corr, float).reshape(-1, 3, 3)
    t = np.asarray(t_corr, float).reshape(-1, 3)
    where = _Where.of(len(t), index, field, phase)
    return _correction_checks(limits, R, t, where)[0]


def rotation_angle(R: ArrayLike) -> Arr:
    """Rotation angle (rad, 0..π) of matrices (…,3,3), robust at 0 and π (atan2 form)."""
    m = np.asarray(R, float)
    axis = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], -1)
    return np.arctan2(0.5 * np.linalg.norm(axis, axis=-1),
                      0.5 * (np.trace(m, axis1=-2, axis2=-1) - 1.0))


def _correction_checks(limits: SafetyLimits, R: Arr, t: Arr, where: _Where
                       ) -> tuple[list[Violation], dict[str, float]]:
    ok = _finite_rows(R, t)
    out = _emit(where, "non_finite", ~ok, np.full(len(ok), np.nan), np.nan, "",
                "the fine-control correction is not finite (tracker or frame error); fault")
    margins: dict[str, float] = {}
    R = np.where(ok[:, None, None], R, np.eye(3))
    t = np.where(ok[:, None], t, 0.0)
    if limits.max_correction_rotation_rad is not None:
        ang = rotation_angle(R)
        lim = limits.max_correction_rotation_rad
        margins["correction_rotation"] = float((lim - ang).min(initial=np.inf)) / ARCSEC
        out += _emit(where, "correction_rotation", ang > lim, ang / ARCSEC, lim / ARCSEC,
                     "arcsec", "correction of {value:.4g} arcsec exceeds the plausible "
                     "{limit:.4g} arcsec: tracker or frame error, fault (do not move)")
    if limits.max_correction_translation_m is not None:
        d = np.linalg.norm(t, axis=-1)
        lim = limits.max_correction_translation_m
        margins["correction_translation"] = float((lim - d).min(initial=np.inf))
        out += _emit(where, "correction_translation", d > lim, d, lim, "m",
                     "correction of {value:.4g} m exceeds the plausible {limit:.4g} m: tracker "
                     "or frame error, fault (do not move)")
    return out, margins


def check_stage(limits: SafetyLimits, beta: ArrayLike, *, field: ArrayLike | None = None,
                index: ArrayLike | None = None, phase: str | None = None) -> list[Violation]:
    """Stage soft limits on β (rad, scalar or (N,)); a non-finite β is a violation."""
    b = np.atleast_1d(np.asarray(beta, float))
    return _stage_checks(limits, b, _Where.of(len(b), index, field, phase))[0]


def _stage_checks(limits: SafetyLimits, b: Arr, where: _Where
                  ) -> tuple[list[Violation], dict[str, float]]:
    ok = np.isfinite(b)
    out = _emit(where, "non_finite", ~ok, b, np.nan, "deg", "the stage angle is not finite")
    margins: dict[str, float] = {}
    bb = np.where(ok, b, 0.0)
    m = np.full(len(b), np.inf)
    if limits.beta_min_rad is not None:
        m = np.minimum(m, bb - limits.beta_min_rad)
        out += _emit(where, "stage_beta", ok & (bb < limits.beta_min_rad), np.degrees(bb),
                     math.degrees(limits.beta_min_rad), "deg",
                     "β = {value:.4g} deg is below the stage soft limit {limit:.4g} deg")
    if limits.beta_max_rad is not None:
        m = np.minimum(m, limits.beta_max_rad - bb)
        out += _emit(where, "stage_beta", ok & (bb > limits.beta_max_rad), np.degrees(bb),
                     math.degrees(limits.beta_max_rad), "deg",
                     "β = {value:.4g} deg is above the stage soft limit {limit:.4g} deg")
    if limits.beta_min_rad is not None or limits.beta_max_rad is not None:
        margins["stage_beta"] = math.degrees(float(np.where(ok, m, np.inf).min(initial=np.inf)))
    return out, margins


def check_speed(limits: SafetyLimits, speed: float | None, acceleration: float | None = None
                ) -> list[Violation]:
    """A requested tool speed (m/s) / acceleration (m/s²) above the maximum is refused (not
    clamped); a non-positive or non-finite request is refused too. ``None`` = not requested."""
    where = _Where(None, None, None)
    out: list[Violation] = []
    for kind, v, lim, unit in (("speed", speed, limits.max_tool_speed_m_s, "m/s"),
                               ("acceleration", acceleration, limits.max_tool_acceleration_m_s2,
                                "m/s²")):
        if v is None:
            continue
        val = np.array([float(v)])
        bad_value = ~np.isfinite(val) | (val <= 0)
        out += _emit(where, kind, bad_value, val, np.nan if lim is None else lim, unit,
                     f"requested tool {kind} {{value:.4g}} {{unit}} is not a positive finite "
                     "number; refused")
        if lim is not None:
            out += _emit(where, kind, ~bad_value & (val > lim), val, lim, unit,
                         f"requested tool {kind} {{value:.4g}} {{unit}} exceeds the maximum "
                         "{limit:.4g} {unit}; refused (lower the request, it is not clamped)")
    return out


# --- keep-out ------------------------------------------------------------------------------------
def _rotate_about(axis: Arr, v: Arr, angle: Arr) -> Arr:
    """Rodrigues: vectors v (…,3) turned by angle (…) about the unit axis (3,)."""
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + np.cross(axis, v) * s + np.outer(np.ravel(v @ axis), axis).reshape(v.shape) * (
        1 - c)


def arm_direction(char: Characterisation, beta: ArrayLike) -> Arr:
    """Direction of the detector arm at stage angle β (…): the characterised V_observation of the
    nearest table node, turned about the characterised axis by the remaining angle. Exact at the
    nodes, a rotation about the axis in between and beyond the table (so β = 0 works too)."""
    table = char.alpha_table
    b = np.asarray(beta, float)
    axis = np.asarray(char.detector_axis_s0, float)
    axis = axis / np.linalg.norm(axis)
    if table.v_observation is None:
        raise ValueError("the characterisation's alpha(beta) table carries no observation vectors")
    j = np.abs(b[..., None] - table.beta).argmin(-1)
    return _rotate_about(axis, table.v_observation[j], b - table.beta[j])


def _mul3(a: Arr, b: Arr) -> Arr:
    """The matrix product ``a @ b`` of (..., n, 3) and (..., 3, m), as three element-wise
    products summed in order: each element rounded the same whatever the leading shape."""
    return (a[..., :, 0, None] * b[..., None, 0, :] + a[..., :, 1, None] * b[..., None, 1, :]
            + a[..., :, 2, None] * b[..., None, 2, :])


def _arm_coordinates(x: Arr, y: Arr, theta: Arr) -> tuple[Arr, Arr]:
    """Points (x, y) (arm-plane coordinates) along the arm direction at angle ``theta`` and
    across it (the cross product of that direction with the point: > 0 counter-clockwise)."""
    c, s = np.cos(theta), np.sin(theta)
    return x * c + y * s, y * c - x * s


def _end_distance2(along: Arr, across: Arr, inner: float, outer: float) -> Arr:
    """Squared in-plane distance of points to the arm's segment from radius ``inner`` to
    ``outer`` at the angle their (``along``, ``across``) coordinates are taken at: the part
    along it clamped to the segment, and the perpendicular one (add h² for the 3-D distance)."""
    off = along - np.clip(along, inner, outer)
    return off * off + across * across


def _in_sector(left0: Arr, right1: Arr, along_sum: Arr, span: Arr) -> NDArray[np.bool_]:
    """Whether points lie in the angular sector the arm sweeps from its start direction d0
    through ``span`` (rad, ≥ 0, in the sweep's sense) to its end direction d1, from the cross
    products taken in the sweep's sense (``left0`` = d0 × p ≥ 0: p is on the sweep's side of
    d0; ``right1`` = d1 × p ≤ 0: p is not past d1) and ``along_sum`` = p·(d0 + d1).

    A sector of at most π is the intersection of the two half-planes (a sector of 0 or nearly
    0 also needs p·(d0 + d1) ≥ 0, or it would take in the opposite ray: used up to π/2, where
    the bisector is well defined); a larger one is their union (the complement of a convex
    sector); a whole turn or more holds every point. Boundary points may fall either way by a
    rounding: there the distance inside the sector and to that end segment are the same."""
    convex = span <= np.pi
    cone = (left0 >= 0) & (right1 <= 0) & ((span > np.pi / 2) | (along_sum >= 0))
    return np.where(convex, cone, (left0 >= 0) | (right1 <= 0)) | (span >= 2 * np.pi)


def _wrap(x: Arr) -> Arr:
    """Angles wrapped to [−π, π)."""
    return (x + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True, eq=False)
class _ArmPlane:
    """The plane the arm sweeps: base point, axis, in-plane basis, and the cone allowance (the
    characterised arm directions' largest axial component times the outer radius)."""

    base: Arr
    axis: Arr
    e1: Arr
    e2: Arr
    cone_m: float

    @classmethod
    def of(cls, keep: KeepOut, char: Characterisation) -> _ArmPlane:
        axis = np.asarray(char.detector_axis_s0, float)
        axis = axis / np.linalg.norm(axis)
        obs = char.alpha_table.v_observation
        if obs is None:
            raise ValueError("the characterisation's alpha(beta) table carries no observation "
                             "vectors")
        ref = obs[0] - (obs[0] @ axis) * axis
        e1 = ref / np.linalg.norm(ref)
        cone = float(np.max(np.abs(obs @ axis))) * keep.arm_outer_radius_m
        base = np.asarray(char.detector_centre_s0, float) + keep.arm_axial_offset_m * axis
        return cls(base, axis, e1, np.cross(axis, e1), cone)

    def angle(self, v: Arr) -> Arr:
        return np.arctan2(v @ self.e2, v @ self.e1)


#: poses per vectorised chunk of :func:`sweep_clearance`: its temporaries are poses × points
#: (~130 on the shipped benches) × a few floats, ~30 kB a pose, so ~60 MB a chunk
SWEEP_CHUNK = 2048


def sweep_clearance(limits: SafetyLimits, char: Characterisation, s3_R: ArrayLike,
                    s3_o: ArrayLike, flange_o_s0: ArrayLike, beta_from: ArrayLike,
                    beta_to: ArrayLike) -> Arr:
    """Clearance (m, (N,); < 0 = collision) between the detector arm swept from ``beta_from`` to
    ``beta_to`` and the sample (S3 at ``s3_R``, ``s3_o`` in S0) and the tool segment from the S3
    origin to the flange origin (``flange_o_s0``, S0), each pose held during its sweep.

    The arm sweeps an annular sector (radii inner..outer, angles from its direction at
    ``beta_from`` to that at ``beta_to``) in the plane normal to the detector axis through the
    centre (+ axial offset); the distance of a point to that sector is exact (radial clamp inside
    the angular range, the end segments outside it). A characterised arm slightly out of that
    plane (a cone) is covered by subtracting outer radius × its largest axial component.

    clearance = min over points of (distance to the swept arm − the point's radius) − the arm
    clearance radius; the point's radius is ``tool_radius_m`` along the tool, ``flange_radius_m``
    at the flange, 0 on the sample, each plus the spacing allowance of the sampled points
    (tool: half its step, ≤ clearance/16; sample: :meth:`SampleEnvelope.cover_radius`), so the
    result is a lower bound of the true clearance, within that allowance of it. inf when no
    keep-out is configured. Nominally the flange is behind the sample (tool along −Z of S3), so
    the arm, which looks at the front, stays clear.

    Rows are processed in chunks of :data:`SWEEP_CHUNK` (:func:`sweep_clearances`), so the
    temporaries (rows × points) stay bounded whatever N; the result does not depend on it.
    """
    return sweep_clearances(limits, char, s3_R, s3_o, flange_o_s0, [(beta_from, beta_to)])[0]


def sweep_clearances(limits: SafetyLimits, char: Characterisation, s3_R: ArrayLike,
                     s3_o: ArrayLike, flange_o_s0: ArrayLike,
                     sweeps: Sequence[tuple[ArrayLike, ArrayLike]], *,
                     tool_length_m: float | None = None) -> list[Arr]:
    """:func:`sweep_clearance` of each pose held through each of the ``sweeps`` (β_from,
    β_to), one array per sweep: a pose's sample and tool points are placed once for all of
    them, in chunks of :data:`SWEEP_CHUNK` poses. ``tool_length_m``: the length the tool's
    sampling is made for (default the longest of these rows; a caller checking a stream in
    parts gives the longest of the stream, so each part is sampled as the whole)."""
    R3 = np.asarray(s3_R, float).reshape(-1, 3, 3)
    o3 = np.asarray(s3_o, float).reshape(-1, 3)
    fo = np.asarray(flange_o_s0, float).reshape(-1, 3)
    n = len(o3)
    keep = limits.keep_out
    if keep is None:
        return [np.full(n, np.inf) for _ in sweeps]
    plane = _ArmPlane.of(keep, char)
    angles = []
    for b_from, b_to in sweeps:
        b0 = np.broadcast_to(np.asarray(b_from, float), (n,))
        b1 = np.broadcast_to(np.asarray(b_to, float), (n,))
        th0 = plane.angle(arm_direction(char, b0))
        th1 = plane.angle(arm_direction(char, b1))
        span = (b1 - b0) + _wrap((th1 - th0) - (b1 - b0))  # signed, follows the stage (may be > π)
        angles.append((th0, th1, span))
    # the tool's sampling from the longest tool of all rows: the same points in every chunk
    length = (float(np.max(np.linalg.norm(fo - o3, axis=-1), initial=0.0))
              if tool_length_m is None else float(tool_length_m))
    n_tool = int(min(400, max(2, math.ceil(8 * length / keep.clearance_m) + 1)))
    tool_s = np.linspace(0.0, 1.0, n_tool)
    half_step = 0.5 * length / (n_tool - 1)  # every tool point is this close to a sampled one
    radii = [np.where(tool_s < 1.0, keep.tool_radius_m + half_step,
                      max(keep.flange_radius_m, keep.tool_radius_m + half_step))]
    local = None
    if limits.sample is not None:
        local = limits.sample.local_points()
        radii.append(np.full(len(local), limits.sample.cover_radius()))
    radius = np.concatenate(radii)
    cut = np.flatnonzero(np.diff(radius)) + 1  # runs of points with one radius
    runs = [(slice(int(a), int(b)), float(radius[a]))
            for a, b in zip(np.r_[0, cut], np.r_[cut, len(radius)], strict=True)]
    out = [np.empty(n) for _ in sweeps]
    basis = np.stack([plane.e1, plane.e2, plane.axis])  # rows: S0 → the arm plane's (x, y, h)
    ri, ro = keep.arm_inner_radius_m, keep.arm_outer_radius_m
    n_t = len(tool_s)
    lx = None if local is None else [c if np.any(c) else None for c in local.T]  # z = 0: none
    for a in range(0, n, SWEEP_CHUNK):
        sl = slice(a, min(n, a + SWEEP_CHUNK))
        # every point in the arm plane's coordinates (x, y, h), each (C, P), placed from its
        # pose's frame taken into them (sums written out, not matrix products: a product's
        # rounding may depend on how many rows it is given, and the result must not depend on
        # the chunking)
        qo = _mul3(o3[sl] - plane.base, basis.T)  # (C, 3): the S3 origin
        qf = _mul3(fo[sl] - plane.base, basis.T)  # the flange origin
        M = None if lx is None else _mul3(basis[None], R3[sl])  # (C, 3, 3): S3 → plane axes
        xyh = []
        for i in range(3):
            c = np.empty((sl.stop - sl.start, len(radius)))
            c[:, :n_t] = qo[:, i, None] + tool_s * (qf - qo)[:, i, None]
            if M is not None and lx is not None:
                pts = qo[:, i, None]
                for j, lj in enumerate(lx):
                    if lj is not None:
                        pts = pts + M[:, i, j, None] * lj
                c[:, n_t:] = pts
            xyh.append(c)
        x, y, h = xyh
        h2 = h * h
        rho = np.sqrt(x * x + y * y)
        radial = rho - np.clip(rho, ri, ro)  # how far outside the radii (signed)
        inside2 = radial * radial + h2  # squared distance to the sector, inside its angles
        for (th0, th1, span), res in zip(angles, out, strict=True):
            sp = span[sl, None]
            sign = np.where(sp < 0, -1.0, 1.0)
            along0, perp0 = _arm_coordinates(x, y, th0[sl, None])
            along1, perp1 = _arm_coordinates(x, y, th1[sl, None])
            inside = _in_sector(sign * perp0, sign * perp1, along0 + along1, np.abs(sp))
            ends = np.minimum(_end_distance2(along0, perp0, ri, ro),
                              _end_distance2(along1, perp1, ri, ro))
            d2 = np.where(inside, inside2, ends + h2)
            # min over points of (distance − radius): per run of points of one radius, the
            # root of the least square less that radius (√ is monotonic: the same minimum)
            res[sl] = np.min([np.sqrt(d2[:, run].min(axis=1)) - r for run, r in runs], axis=0)
    return [r - keep.clearance_m - plane.cone_m for r in out]


#: most halvings of a robot move's sampling step in :func:`overlap_clearance` (2⁵ + 1 = 33 poses)
OVERLAP_MAX_LEVEL = 5
#: the fixed sampling the overlap check was first written with, kept as its last resort: the
#: count for the longest move of the call, a half step of at most a quarter of the keep-out
#: clearance, at most this many poses
OVERLAP_MAX_SAMPLES = 24
#: rows (moves × samples) per :func:`sweep_clearance` call in :func:`overlap_clearance`
OVERLAP_CHUNK = 2048


def overlap_samples(travel_m: ArrayLike, clearance_m: float) -> NDArray[np.int64]:
    """Poses sampled along a robot move whose body points travel at most ``travel_m`` (m) by
    the fixed rule: a half step of at most a quarter of ``clearance_m`` (the keep-out
    clearance), at least the two ends, at most :data:`OVERLAP_MAX_SAMPLES`."""
    t = np.asarray(travel_m, float)
    return np.clip(np.ceil(t / (clearance_m / 2)) + 1, 2, OVERLAP_MAX_SAMPLES).astype(np.int64)


def overlap_fractions(level: int) -> Arr:
    """The fractions of a move first sampled at halving ``level`` of :func:`overlap_clearance`:
    its two ends at level 0, then the odd multiples of 2^-level."""
    if level == 0:
        return np.array([0.0, 1.0])
    return np.arange(1, 2**level, 2) / 2**level


def overlap_clearance(limits: SafetyLimits, char: Characterisation, R_from: ArrayLike,
                      t_from: ArrayLike, R_to: ArrayLike, t_to: ArrayLike,
                      beta_from: ArrayLike, beta_to: ArrayLike) -> Arr:
    """Clearance (m, (N,); < 0 = not clear) of the robot and the stage moving at the same time:
    the flange going linearly (``movel``: translation along the line, rotation about one axis
    at a steady rate) from (``R_from``, ``t_from``) to (``R_to``, ``t_to``) in S1 while the
    detector arm sweeps from ``beta_from`` to ``beta_to``, whatever their relative timing.

    Every pose sampled along the robot move is checked against the arm's whole sweep
    (:func:`sweep_clearance`), so any pairing of a robot pose with a stage angle is covered;
    between two samples a point of the sample or tool at lever r from the flange origin moves
    at most |Δt| + r·Δθ (the step), so it is within half a step of a sampled pose's point, and
    the clearance (a least distance less radii) changes by at most that: a move sampled at
    fractions 2^-L apart has the bound (sampled minimum) − travel·2^-(L+1), a lower bound of the
    true clearance. Each move is sampled at its ends first, and its step halved (the new
    samples between the old) while its bound is negative and every sample so far is clear, up
    to :data:`OVERLAP_MAX_LEVEL` halvings: a short or well-clear move costs its two ends, a
    sample that collides stops at once. A move still not clear although its samples are is
    sampled once more at the fixed count of the longest move of the call
    (:func:`overlap_samples`, the check as first written) and keeps the larger of the two
    bounds (both sound), so it passes whenever that sampling passes it. A long move may come
    out not clear (it runs in sequence). inf without a keep-out; -inf for a non-finite row."""
    Ra = np.asarray(R_from, float).reshape(-1, 3, 3)
    Rb = np.asarray(R_to, float).reshape(-1, 3, 3)
    ta = np.asarray(t_from, float).reshape(-1, 3)
    tb = np.asarray(t_to, float).reshape(-1, 3)
    n = len(ta)
    b0 = np.broadcast_to(np.asarray(beta_from, float), (n,))
    b1 = np.broadcast_to(np.asarray(beta_to, float), (n,))
    keep = limits.keep_out
    if keep is None:
        return np.full(n, np.inf)
    out = np.full(n, -np.inf)
    good = (_finite_rows(Ra, ta, Rb, tb) & np.isfinite(b0) & np.isfinite(b1))
    if not good.any():
        return out
    g = np.flatnonzero(good)
    Ra, Rb, ta, tb, b0, b1 = Ra[g], Rb[g], ta[g], tb[g], b0[g], b1[g]
    rel = so3.matrix_to_rotvec(np.swapaxes(Ra, -1, -2) @ Rb)  # in the flange frame
    angle = np.linalg.norm(rel, axis=-1)
    dist = np.linalg.norm(tb - ta, axis=-1)
    extent = 0.0
    if limits.sample is not None:
        extent = float(np.max(np.linalg.norm(limits.sample.local_points(), axis=-1)))
    lever = float(np.linalg.norm(char.tool.origin)) + extent
    travel = dist + lever * angle  # the most any body point moves over the whole move
    # the tool's sampling from the (rigid) tool's length: the same points for every move
    tool_m = float(np.linalg.norm(char.tool.origin))

    def sampled(rows: NDArray[np.int64], s: Arr) -> Arr:
        return _sampled_overlap(limits, char, Ra[rows], ta[rows], rel[rows], tb[rows],
                                b0[rows], b1[rows], s, tool_m)

    least = np.full(len(g), np.inf)  # the least sampled clearance of each move so far
    bound = np.full(len(g), -np.inf)
    active = np.arange(len(g))
    for level in range(OVERLAP_MAX_LEVEL + 1):
        least[active] = np.minimum(least[active], sampled(active, overlap_fractions(level)))
        bound[active] = least[active] - travel[active] / 2 ** (level + 1)
        active = active[(bound[active] < 0) & (least[active] >= 0)]
        if not len(active):
            break
    if len(active):  # the fixed sampling as first written, the last resort
        S = int(overlap_samples(travel.max(initial=0.0), keep.clearance_m))
        fixed = sampled(active, np.linspace(0.0, 1.0, S)) - 0.5 * travel[active] / (S - 1)
        bound[active] = np.maximum(bound[active], fixed)
    out[g] = bound
    return out


def _sampled_overlap(limits: SafetyLimits, char: Characterisation, Ra: Arr, ta: Arr, rel: Arr,
                     tb: Arr, b0: Arr, b1: Arr, s: Arr, tool_m: float) -> Arr:
    """The least :func:`sweep_clearance` over the poses at fractions ``s`` of each move (the
    flange turning by ``rel`` (flange frame) and translating ``ta`` → ``tb``), each against the
    move's whole sweep ``b0`` → ``b1``; -inf where not finite."""
    S = len(s)
    R_s = Ra[:, None] @ so3.rotvec_to_matrix(s[None, :, None] * rel[:, None, :])
    t_s = ta[:, None] + s[None, :, None] * (tb - ta)[:, None]
    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    Rt, ot = char.tool.rotation, char.tool.origin
    R2 = R1 @ R_s.reshape(-1, 3, 3)
    fo = t_s.reshape(-1, 3) @ R1.T + o1
    s3_R, s3_o = R2 @ Rt, fo + R2 @ ot
    bb0, bb1 = np.repeat(b0, S), np.repeat(b1, S)
    c = np.empty(len(fo))
    for a in range(0, len(fo), OVERLAP_CHUNK):
        sl = slice(a, a + OVERLAP_CHUNK)
        c[sl] = sweep_clearances(limits, char, s3_R[sl], s3_o[sl], fo[sl], [(bb0[sl], bb1[sl])],
                                 tool_length_m=tool_m)[0]
    return np.where(np.isfinite(c), c, -np.inf).reshape(len(Ra), S).min(axis=1)


def check_keep_out(limits: SafetyLimits, char: Characterisation, plan: FieldPlan, i: int,
                   beta_from: float, *, beta_to: float | None = None,
                   phase: str | None = None) -> list[Violation]:
    """Keep-out for turning the stage from ``beta_from`` to ``beta_to`` (default: β of field i)
    with the robot holding the COMMANDED pose of field i. For the other motion order (stage turns
    while the previous pose is held) call it with that field's index and ``beta_to``."""
    bt = plan.beta[i] if beta_to is None else beta_to
    fo = char.s1_in_s0.to_parent(plan.flange_translation_s1[i])
    c = sweep_clearance(limits, char, plan.command_rotation_s0[i], plan.command_origin_s0[i], fo,
                        beta_from, bt)
    return _keep_out_violations(limits, c, _Where.of(1, [i], plan.fields[i], phase),
                                np.atleast_1d(beta_from), np.atleast_1d(bt))


def _keep_out_violations(limits: SafetyLimits, clearance: Arr, where: _Where, b0: Arr, b1: Arr
                         ) -> list[Violation]:
    if limits.keep_out is None:
        return []
    ok = np.isfinite(clearance)
    out = _emit(where, "non_finite", ~ok, clearance, np.nan, "m",
                "the keep-out clearance is not finite (non-finite pose or stage angle)")
    def sweep(j: int) -> str:
        if b0[j] == b1[j]:
            return f" at β = {math.degrees(b1[j]):.4g} deg"
        return (f" while the stage turns from β = {math.degrees(b0[j]):.4g} to "
                f"{math.degrees(b1[j]):.4g} deg")

    return out + _emit(where, "keep_out", ok & (clearance < 0), clearance, 0.0, "m",
                       "keep-out: clearance {value:.4g} m (< 0) between the detector arm and "
                       "the sample or robot", sweep)


# --- whole plans ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanCheck:
    """Result of checking a sequence of commands: every violation, the smallest margin per kind
    (in the kind's unit: m, arcsec, deg), and the keep-out clearance per command (m)."""

    violations: tuple[Violation, ...]
    margins: dict[str, float]
    clearance_m: Arr
    #: per command, True where the robot move is an unwinding joint move (None: no joint checks)
    joint_moves: NDArray[np.bool_] | None = None


@dataclass(frozen=True, eq=False)
class Commands:
    """N commands in motion order: stage β, flange (S2 in S1), commanded S3 in S0, and the
    correction applied (R_corr, T_corr), with labels. Built from a FieldPlan or by hand (home)."""

    beta: Arr
    flange_R_s1: Arr
    flange_t_s1: Arr
    s3_R: Arr
    s3_o: Arr
    r_corr: Arr
    t_corr: Arr
    index: NDArray[np.int64]
    fields: Arr | None = None
    phase: tuple[str, ...] | None = None
    #: robot moves that take the home joints' turns (the park move: see joint_path_checks)
    home_turns: NDArray[np.bool_] | None = None
    #: per command, the step's name in violation messages (``phases[2] acquire, field 14``,
    #: ``phases[2] acquire, park pose``); None: "<phase> field|step <index>"
    steps: Sequence[str | None] | None = None

    @classmethod
    def from_plan(cls, plan: FieldPlan, index: ArrayLike | None = None,
                  phase: str | None = None) -> Commands:
        n = len(plan)
        r_corr, t_corr = plan.corrections()
        idx = np.arange(n) if index is None else np.asarray(index, np.int64)
        return cls(plan.beta, plan.flange_rotation_s1, plan.flange_translation_s1,
                   plan.command_rotation_s0, plan.command_origin_s0, r_corr, t_corr, idx,
                   plan.fields, None if phase is None else (phase,) * n)


#: commands per chunk of :func:`check_commands`' per-command checks (their temporaries are a
#: few dozen floats per command; the keep-out sweep chunks further, :data:`SWEEP_CHUNK`)
CHECK_CHUNK = 32768


def _min_margins(into: dict[str, float], more: Mapping[str, float]) -> None:
    for k, v in more.items():
        into[k] = min(into.get(k, math.inf), v)


def check_commands(limits: SafetyLimits, char: Characterisation, cmds: Commands, *,
                   beta_start: float | None = None, arm: ArmSetup | None = None,
                   joints_start: ArrayLike | None = None, chunk: int | None = None) -> PlanCheck:
    """Every limit over a command sequence. The keep-out of command i covers the stage turning
    from the previous β (``beta_start`` for the first; none if None) to β_i with either pose
    i−1 or pose i held, so both motion orders (robot first or stage first) are covered. With
    an ``arm`` and ``limits.joints``, the robot moves are also followed in joint space from
    ``joints_start`` (default the arm's home joints): :func:`joint_checks`.

    The per-command checks run over chunks of ``chunk`` commands (default
    :data:`CHECK_CHUNK`), so the memory they take beyond the commands themselves is bounded
    whatever their number; the violations, margins and clearances do not depend on it."""
    n = len(cmds.beta)
    size = max(1, int(CHECK_CHUNK if chunk is None else chunk))
    where = _Where(cmds.index, cmds.fields, cmds.phase, cmds.steps)
    out: list[Violation] = []
    margins: dict[str, float] = {}
    joint_moves = None
    for a in range(0, n, size):
        sl = slice(a, min(n, a + size))
        w = dataclasses.replace(where, offset=a)
        for viol, marg in (
                _pose_checks(limits, cmds.flange_R_s1[sl], cmds.flange_t_s1[sl], cmds.s3_R[sl],
                             cmds.s3_o[sl], w),
                _correction_checks(limits, cmds.r_corr[sl], cmds.t_corr[sl], w),
                _stage_checks(limits, cmds.beta[sl], w)):
            out += viol
            _min_margins(margins, marg)
    if arm is not None and limits.joints is not None and n:
        jv, jm, res = joint_checks(limits, arm, cmds.flange_R_s1, cmds.flange_t_s1, where,
                                   joints_start, cmds.home_turns)
        out += jv
        margins.update(jm)
        held = np.concatenate([[np.nan if beta_start is None else beta_start], cmds.beta[:-1]])
        out += joint_move_sweeps(limits, char, arm, res, held, where)
        joint_moves = res.joint_move
    clearance = np.full(n, np.inf)
    if limits.keep_out is not None and n:
        clearance = _keep_out_clearance(limits, char, cmds, beta_start, size)
        margins["keep_out"] = float(clearance.min(initial=np.inf))
        beta = np.where(np.isfinite(cmds.beta), cmds.beta, 0.0)
        b0 = np.concatenate([[beta[0] if beta_start is None else beta_start], beta[:-1]])
        out += _keep_out_violations(limits, clearance, where, b0, beta)
    return PlanCheck(tuple(in_motion_order(out, cmds.phase or ())), margins, clearance,
                     joint_moves)


def _keep_out_clearance(limits: SafetyLimits, char: Characterisation, cmds: Commands,
                        beta_start: float | None, size: int) -> Arr:
    """Per command i, the least clearance of the stage turning from β_{i−1} to β_i with pose i
    held and with pose i−1 held (inf for a non-finite command), over chunks of ``size``: each
    pose's points are placed once for its own turn and the next command's."""
    n = len(cmds.beta)
    beta = np.where(np.isfinite(cmds.beta), cmds.beta, 0.0)
    b0 = np.concatenate([[beta[0] if beta_start is None else beta_start], beta[:-1]])
    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    length = 0.0  # the longest tool of the stream: every chunk sampled as the whole
    for a in range(0, n, size):
        sl = slice(a, min(n, a + size))
        d = np.linalg.norm(cmds.flange_t_s1[sl] @ R1.T + o1 - cmds.s3_o[sl], axis=-1)
        good = np.isfinite(d) & np.isfinite(cmds.beta[sl]) & _finite_rows(cmds.s3_R[sl])
        length = max(length, float(np.max(d[good], initial=0.0)))
    clearance = np.empty(n)
    before, good_before = math.inf, False  # the previous chunk's last pose through the next turn
    for a in range(0, n, size):
        sl = slice(a, min(n, a + size))
        nxt = slice(a + 1, min(n, a + size) + 1)  # the next command's turn (none after the last)
        fo = cmds.flange_t_s1[sl] @ R1.T + o1
        good = _finite_rows(cmds.s3_R[sl], cmds.s3_o[sl], fo) & np.isfinite(cmds.beta[sl])
        R3 = np.where(good[:, None, None], cmds.s3_R[sl], np.eye(3))
        o3 = np.where(good[:, None], cmds.s3_o[sl], 0.0)
        fo = np.where(good[:, None], fo, 0.0)
        m = sl.stop - sl.start
        pad = m - len(beta[nxt])
        held_now, held_next = sweep_clearances(
            limits, char, R3, o3, fo,
            [(b0[sl], beta[sl]), (np.r_[b0[nxt], np.zeros(pad)], np.r_[beta[nxt], np.zeros(pad)])],
            tool_length_m=length)
        held_before = np.concatenate([[before if good_before else math.inf],
                                      np.where(good[:-1], held_next[:-1], np.inf)])
        if a == 0:
            held_before[0] = math.inf  # nothing held before the first command
        clearance[sl] = np.where(good, np.minimum(held_now, held_before), np.inf)
        before, good_before = float(held_next[-1]), bool(good[-1])
    return clearance


def check_joints(limits: SafetyLimits, arm: ArmSetup, R_s1: ArrayLike, t_s1: ArrayLike, *,
                 index: ArrayLike | None = None, field: ArrayLike | None = None,
                 phase: str | None = None, joints_start: ArrayLike | None = None,
                 home_turns: ArrayLike | None = None
                 ) -> tuple[list[Violation], dict[str, float], JointPathResult]:
    """:func:`joint_checks` for flange poses ``(…,3,3)``, ``(…,3)`` labelled like the other
    ``check_*`` functions (``index``, ``field``, ``phase``)."""
    R = np.asarray(R_s1, float).reshape(-1, 3, 3)
    t = np.asarray(t_s1, float).reshape(-1, 3)
    ht = None if home_turns is None else np.broadcast_to(np.asarray(home_turns, bool), len(t))
    return joint_checks(limits, arm, R, t, _Where.of(len(t), index, field, phase), joints_start,
                        ht)


def joint_checks(limits: SafetyLimits, arm: ArmSetup, R_s1: Arr, t_s1: Arr, where: _Where,
                 joints_start: ArrayLike | None = None,
                 home_turns: NDArray[np.bool_] | None = None
                 ) -> tuple[list[Violation], dict[str, float], JointPathResult]:
    """The robot moves to the flange poses ``R_s1``, ``t_s1`` (motion order) followed in joint
    space (:func:`bsdf_instrument.joint_checks.joint_path_checks`) against ``limits.joints``:
    reach, branch, the straight path, joint limits, singularity margins, joint excursion.
    Returns the violations, the margins and the followed joints."""
    jl = limits.joints or JointLimits()
    q0 = arm.home_joints if joints_start is None else np.asarray(joints_start, float)
    finite = _finite_rows(R_s1, t_s1)
    R = np.where(finite[:, None, None], R_s1, np.eye(3))
    t = np.where(finite[:, None], t_s1, 0.0)
    res = joint_path_checks(arm, jl, R, t, q0, home_turns)
    b = arm.branch if joints_start is None else int(kinematic_branch(arm.model, q0))
    nan = np.full(len(t), np.nan)
    out = _emit(where, "joint_reach", finite & ~res.reach, nan, np.nan, "",
                f"the flange pose is out of the {arm.model.name}'s reach (no IK solution on any "
                "branch)")
    out += _emit(where, "branch_flip", finite & res.reach & ~res.on_branch, nan, np.nan, "",
                 f"reachable only on another IK branch than the arm's {branch_text(b)}: the arm "
                 "would have to flip (a large joint move through a singularity)")
    ok = finite & res.on_branch
    out += _emit(where, "joint_path", ok & ~res.path_ok, nan, np.nan, "",
                 f"the straight move to it leaves the arm's {branch_text(b)} on the way (a "
                 "singularity or out of reach between the two poses)")
    margin_deg = math.degrees(jl.limit_margin_rad)
    names = JOINT_NAMES

    def joint_of(arr: NDArray[np.int64]) -> Callable[[int], str]:
        return lambda j: f" ({names[int(arr[j])]} joint)"

    out += _emit(where, "joint_limit", ok & (res.limit_excess_rad > 0),
                 np.degrees(res.limit_excess_rad), margin_deg, "deg",
                 "a joint passes its limit less the {limit:g} deg margin by {value:.4g} deg",
                 joint_of(res.limit_joint))
    margins: dict[str, float] = {}
    if len(t):
        margins["joint_limit"] = float(-np.degrees(res.limit_excess_rad[ok]).max(initial=-np.inf))
    for key, vals, lim, what, unit in (
            ("wrist", res.wrist, jl.wrist_min_sin, "wrist singularity: |sin q5| = {value:.4g} "
             "is below the margin {limit:g}", ""),
            ("elbow", res.elbow, jl.elbow_min_sin, "elbow singularity: |sin q3| = {value:.4g} "
             "is below the margin {limit:g}", ""),
            ("shoulder", res.shoulder_m, jl.shoulder_min_m, "shoulder singularity: the wrist "
             "point is {value:.4g} m from the joint-1 cylinder, below the margin {limit:g} m",
             "m")):
        if lim is None:
            continue
        margins[f"singularity_{key}"] = float((vals[ok] - lim).min(initial=np.inf))
        out += _emit(where, "singularity", ok & (vals < lim), vals, lim, unit,
                     f"{what} along the move")
    if jl.max_joint_move_rad is not None:
        lim = math.degrees(jl.max_joint_move_rad)
        mv = np.degrees(res.move_rad)
        line = ok & ~res.joint_move  # an unwinding joint move turns a joint by design
        margins["joint_move"] = float((lim - mv[line]).min(initial=np.inf))
        out += _emit(where, "joint_move", line & (mv > lim), mv, lim, "deg",
                     "a joint turns {value:.4g} deg in one move, above the {limit:g} deg bound",
                     joint_of(res.move_joint))
    return out, margins, res


def check_joint_move_paths(limits: SafetyLimits, char: Characterisation, arm: ArmSetup,
                           res: JointPathResult, beta_held: ArrayLike, *,
                           index: ArrayLike | None = None, field: ArrayLike | None = None,
                           phase: str | None = None) -> list[Violation]:
    """:func:`joint_move_sweeps` labelled like the other ``check_*`` functions."""
    return joint_move_sweeps(limits, char, arm, res, beta_held,
                             _Where.of(len(res.joints), index, field, phase))


def joint_move_sweeps(limits: SafetyLimits, char: Characterisation, arm: ArmSetup,
                      res: JointPathResult, beta_held: ArrayLike, where: _Where
                      ) -> list[Violation]:
    """The unwinding joint moves of ``res`` along their joint-interpolated paths
    (``limits.joints.path_samples`` points each): the workspace and sample envelope at every
    point, and the keep-out with the stage held at ``beta_held[k]`` (NaN: unknown, not checked).
    A straight move's path is not swept (the keep-out covers its two ends); a joint move's
    flange path is a curve, and the sample turns with wrist 3, so it is."""
    out = _joint_move_sweeps(limits, char, arm, res, beta_held, where, False)
    return out + _joint_move_sweeps(limits, char, arm, res, beta_held, where, True)


def _joint_move_sweeps(limits: SafetyLimits, char: Characterisation, arm: ArmSetup,
                       res: JointPathResult, beta_held: ArrayLike, where: _Where,
                       alternatives: bool) -> list[Violation]:
    jl = limits.joints or JointLimits()
    S = max(int(jl.path_samples), 1)
    k, qs = res.joint_move_samples(S, alternatives=alternatives)
    if not len(k):
        return []
    rows = np.repeat(k, S)
    Rf, tf = arm.from_base(*forward(arm.model, qs.reshape(-1, 6)))
    R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
    s3_R, s3_o = s3_from_flange(char, Rf, tf)
    phase = where.phase
    sub = _Where(None if where.index is None else where.index[rows],
                 None if where.fields is None else where.fields[rows],
                 phase if isinstance(phase, str) or phase is None else [phase[r] for r in rows],
                 None if where.steps is None else [where.steps[r] for r in rows])
    found = _pose_checks(limits, Rf, tf, s3_R, s3_o, sub)[0]
    b = np.repeat(np.broadcast_to(np.asarray(beta_held, float), (len(res.joints),))[k], S)
    known = np.isfinite(b)
    if limits.keep_out is not None and known.any():
        c = sweep_clearance(limits, char, s3_R, s3_o, tf @ R1.T + o1, np.where(known, b, 0.0),
                            np.where(known, b, 0.0))
        found += _keep_out_violations(limits, np.where(known, c, np.inf), sub, b, b)
    seen: set[tuple[str, int | None, str | None]] = set()
    out = []
    for v in found:  # the first point of each move that breaks a limit, per kind
        key = (v.kind, v.index, v.phase)
        if key not in seen:
            seen.add(key)
            what = ("on the path of the unwinding joint move the run may make instead of the "
                    "straight move to it: a joint ends within "
                    f"{math.degrees(AMBIGUITY_RAD):g} deg of the unwinding threshold, and the "
                    "measured characterisation decides" if alternatives else
                    "on the path of the unwinding joint move to it")
            out.append(dataclasses.replace(v, message=f"{v.message} ({what})"))
    return out


def in_motion_order(violations: Sequence[Violation], phases: Sequence[str]) -> list[Violation]:
    """Violations sorted as the run would meet them: by phase (in ``phases`` order), field index,
    then kind (:data:`KINDS` order)."""
    rank = {p: j for j, p in enumerate(dict.fromkeys(phases))}
    kinds = {k: j for j, k in enumerate(KINDS)}
    return sorted(violations, key=lambda v: (rank.get(v.phase or "", -1),
                                             -1 if v.index is None else v.index,
                                             kinds.get(v.kind, len(kinds))))


def check_plan(limits: SafetyLimits, plan: FieldPlan, char: Characterisation, *,
               beta_start: float | None = None, phase: str | None = None) -> list[Violation]:
    """Every limit for a whole :class:`FieldPlan`, in field order (see :func:`check_commands`)."""
    return list(check_commands(limits, char, Commands.from_plan(plan, phase=phase),
                               beta_start=beta_start).violations)


#: the unit of a ``limits:`` key, from its name's suffix (longest first)
_UNIT_SUFFIXES = (("_m_s2", "m/s²"), ("_m_s", "m/s"), ("_arcsec", "arcsec"), ("_deg", "deg"),
                  ("_sin", ""), ("_m", "m"))


def schema_rows() -> list[tuple[str, str, str, object, str]]:
    """Every key of the ``limits:`` section as (dotted sub-path, type, unit, default, meaning)
    for ``bsdf-bench sequence schema``: the sections of :data:`_SCHEMA` and their keys."""
    rows: list[tuple[str, str, str, object, str]] = []

    def walk(section: str) -> None:
        for key in _SCHEMA[section]:
            sub = f"{section}.{key}" if section else key
            if sub in _SCHEMA:
                rows.append((sub, "mapping", "", None, "see docs/safety.md"))
                walk(sub)
                continue
            unit = next((u for suffix, u in _UNIT_SUFFIXES if key.endswith(suffix)), "")
            rows.append((sub, "value", unit, None, "see docs/safety.md"))

    walk("")
    return rows
