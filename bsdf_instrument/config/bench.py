"""Bench files: instruments, nominal geometry and optics of one bench (see docs/files.md).

``load_bench(path)`` reads the file (and the chain of files it ``extends:``), validates the merged
content against :data:`~bsdf_instrument.config.schema.BENCH` and builds the frozen
:class:`BenchConfig` with SI values (``BenchGeometry``, ``BenchOptics``). Inheritance is by whole
top-level section: a section present in the child replaces the parent's. Relative paths
(``extends``, ``characterisation_file``, the file part of ``visa_library``) are relative to the
file that names them. ``config_hash`` is the sha256 of the canonical JSON of the merged, validated
content (defaults filled, ``extends`` dropped), so two files that mean the same bench hash alike.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bsdf_instrument import so3
from bsdf_instrument.frames import Frame
from bsdf_instrument.geometry import BenchGeometry, BenchOptics, SmrLayout
from bsdf_instrument.kinematics import ArmSetup
from bsdf_instrument.kinematics import arm as arm_model
from bsdf_instrument.limits import SafetyLimits
from drivers.errors import ConfigurationError

from . import schema
from .yamlio import Document, PathKey, load_file, path_problem

MAX_EXTENDS = 8


@dataclass(frozen=True)
class InstrumentSpec:
    """One instrument of the bench: its role, driver name, address, driver options and fault
    policy (``faults:``, file form; defaults are filled by ``sequences.faults``)."""

    role: str
    driver: str
    address: str
    options: dict[str, Any]
    faults: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class BenchConfig:
    """A validated bench file (SI inside). ``data`` is the merged validated content (file units),
    ``sources`` the files read (this one first, then what it extends)."""

    name: str
    path: Path
    text: str
    instruments: dict[str, InstrumentSpec]
    visa_library: str
    geometry: BenchGeometry | None
    optics: BenchOptics | None
    characterisation_file: Path | None
    limits: dict[str, Any]
    twin: dict[str, Any] | None
    config_hash: str
    data: dict[str, Any]
    sources: tuple[Path, ...]
    #: the ``limits:`` section parsed and validated at load time (empty: nothing configured)
    safety_limits: SafetyLimits = field(default_factory=SafetyLimits)
    #: the ``arm:`` section (None: no arm named, joint-space checks skipped)
    arm: ArmSetup | None = None
    #: top-level section -> the parsed file that gave it (for :meth:`locate`)
    origins: dict[str, Document] = field(default_factory=dict, repr=False)

    def locate(self, exc: ConfigurationError, prefix: str = "") -> ConfigurationError:
        """``exc``, raised by a layer that checks a free section (the twin's parameters, a
        driver's options) and knows only the field, located in this bench: the field gets
        ``prefix`` (``instruments.robot.``) unless it has it, and the file and line of the
        nearest key the file gives. An error that already has a line is returned as it is."""
        if exc.line is not None:
            return exc
        name = exc.field or ""
        if prefix and not name.startswith(prefix):
            name = prefix + name
        name = name.rstrip(".")
        if not name:
            return exc
        return _relocated(exc, name, lambda p: self.origins.get(str(p[0])) if p else None,
                          str(self.path))

    def require(self, *roles: str) -> None:
        """Raise a ConfigurationError naming the file if a needed role or section is missing."""
        for role in roles:
            if role in ("geometry", "optics"):
                if getattr(self, role) is None:
                    raise ConfigurationError(f"this bench has no `{role}:` section",
                                             file=str(self.path), field=role,
                                             hint=f"add a {role} section (see docs/files.md)")
            elif role not in self.instruments:
                raise ConfigurationError(f"no instrument for role {role!r}", file=str(self.path),
                                         field=f"instruments.{role}",
                                         hint=f"add instruments.{role}: {{driver: ..., "
                                              "address: ...}")


def _chain(path: Path, relative_to: Path | None = None) -> list[Document]:
    """The file and the files it extends, child first (the child's relative ``extends`` from
    ``relative_to`` when given)."""
    docs: list[Document] = []
    seen: list[Path] = []
    current = path
    while True:
        resolved = current.resolve()
        if resolved in seen:
            raise ConfigurationError("`extends:` loops back to a file already read",
                                     file=str(docs[-1].file), field="extends", value=str(current),
                                     hint=" -> ".join(str(p) for p in [*seen, resolved]))
        if len(seen) > MAX_EXTENDS:
            raise ConfigurationError(f"more than {MAX_EXTENDS} levels of `extends:`",
                                     file=str(current), field="extends")
        seen.append(resolved)
        doc = load_file(current)
        docs.append(doc)
        data = doc.data
        if not isinstance(data, dict) or "extends" not in data or data["extends"] is None:
            return docs
        ext = data["extends"]
        if not isinstance(ext, str) or not ext.strip():
            raise ConfigurationError(f"expected a file path, got {ext!r}", file=doc.file,
                                     line=doc.line_of(("extends",)), field="extends", value=ext)
        where = {"file": doc.file, "line": doc.line_of(("extends",)), "field": "extends",
                 "value": ext}
        problem = path_problem(ext)
        if problem is not None:
            raise ConfigurationError(f"{problem}: {ext[:57]!r}", hint="check the path", **where)
        nxt = Path(ext)
        base = relative_to if relative_to is not None and len(docs) == 1 else Path(doc.file).parent
        current = nxt if nxt.is_absolute() else base / nxt
        try:
            found = current.is_file()
        except (OSError, ValueError) as exc:
            raise ConfigurationError(f"cannot read the extended bench file {str(current)!r}: "
                                     f"{getattr(exc, 'strerror', None) or exc}",
                                     hint="check the path", **where) from None
        if not found:
            shipped = _shipped_bench(ext)
            if shipped is None:
                raise ConfigurationError(
                    f"the extended bench file {str(current)!r} does not exist",
                    file=doc.file, line=doc.line_of(("extends",)), field="extends", value=ext,
                    hint="the path is relative to this file; a bare name may also be a shipped "
                         "bench (csl-config1, csl-config2, emulators)")
            current = shipped


def _shipped_bench(name: str) -> Path | None:
    """The shipped bench ``name`` (``csl-config1`` or ``csl-config1.yaml``, as ``--bench``
    takes it) when ``name`` is a bare file name and no such file is next to the bench."""
    if Path(name).name != name:
        return None
    from sim.resources import packaged_bench

    try:
        return Path(packaged_bench(name))
    except ConfigurationError:
        return None


def _merge(docs: list[Document]) -> tuple[Document, dict[str, Document]]:
    """Top-level section merge, parent first; remembers which file gave each section."""
    merged: dict[str, Any] = {}
    origin: dict[str, Document] = {}
    for doc in reversed(docs):
        data = doc.data if isinstance(doc.data, dict) else {}
        if doc.data is not None and not isinstance(doc.data, dict):
            raise ConfigurationError("a bench file is a mapping of sections", file=doc.file,
                                     line=1, value=doc.data)
        for key, value in data.items():
            if key == "extends":
                continue
            merged[key] = value
            origin[key] = doc
    child = docs[0]
    return Document(merged, child.lines, child.file, child.text), origin


def load_bench(path: str | Path, *, relative_to: str | Path | None = None) -> BenchConfig:
    """Load, validate and build a bench file; every problem is a ConfigurationError.

    ``relative_to``: the folder the file's own relative paths start from, when it is a copy
    read elsewhere (a run folder's ``bench.yaml`` on resume: the original file's folder);
    default its own folder. Files it extends keep their own folders."""
    p = Path(path)
    base = Path(relative_to) if relative_to is not None else None
    docs = _chain(p, base)
    merged, origin = _merge(docs)

    def file_of(key_path: PathKey) -> Document:
        return origin.get(str(key_path[0]), docs[0]) if key_path else docs[0]

    data = schema.validate("bench", merged, file_of)
    ctx = schema.Context(merged, file_of)

    def rel(key: str, value: str) -> Path:
        q = Path(value)
        doc = file_of((key,))
        folder = base if base is not None and doc is docs[0] else Path(doc.file).parent
        return q if q.is_absolute() else folder / q

    instruments = {role: InstrumentSpec(role, s["driver"], s["address"], dict(s["options"]),
                                        dict(s.get("faults", {})))
                   for role, s in data["instruments"].items()}
    for role, spec in instruments.items():  # the twin has one instrument per role, nothing else
        if spec.driver == "sim" and spec.address not in ("", f"twin://{role}"):
            raise ctx.error(("instruments", role, "address"),
                            f"a sim {role} is at twin://{role}, not {spec.address!r}",
                            spec.address, hint=f"write `address: twin://{role}` or leave it out")
    safety = _safety_limits(data["limits"], file_of)
    geometry = _geometry(data["geometry"], ctx) if "geometry" in data else None
    optics = _optics(data["optics"]) if "optics" in data else None
    arm_setup = _arm(data["arm"]) if "arm" in data else None
    charac = rel("characterisation_file", data["characterisation_file"]) \
        if "characterisation_file" in data else None
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return BenchConfig(
        name=data.get("name") or p.stem,
        path=p,
        text=docs[0].text,
        instruments=instruments,
        visa_library=_visa_library(data["visa_library"], rel, ctx),
        geometry=geometry,
        optics=optics,
        characterisation_file=charac,
        limits=dict(data["limits"]),
        twin=data.get("twin"),
        arm=arm_setup,
        config_hash=hashlib.sha256(canonical.encode()).hexdigest(),
        data=data,
        sources=tuple(Path(d.file) for d in docs),
        safety_limits=safety,
        origins={key: origin[key] for key in data if key in origin},
    )


def _safety_limits(raw: dict[str, Any], file_of: Any) -> SafetyLimits:
    """``SafetyLimits.from_dict`` on the ``limits:`` section, its errors located at the line of
    the offending key (the field path ``limits.a.b`` is looked up in the file that gave it)."""
    doc = file_of(("limits",))
    try:
        return SafetyLimits.from_dict(raw, file=doc.file)
    except ConfigurationError as exc:
        if exc.field is None or exc.line is not None:
            raise
        raise _relocated(exc, exc.field, lambda _p: doc, doc.file) from None


def _relocated(exc: ConfigurationError, name: str, doc_of: Any, fallback: str
               ) -> ConfigurationError:
    """A copy of ``exc`` naming field ``name`` (dotted from the file's root) in the file
    ``doc_of(path)`` gives (else ``fallback``), at the line of its nearest key."""
    parts: tuple[str | int, ...] = tuple(name.split("."))
    doc: Document | None = doc_of(parts)
    line = None
    while doc is not None and parts and line is None:
        line = doc.lines.get(parts)
        parts = parts[:-1]
    message = _bare(exc)
    shown = schema.show(exc.value)
    if exc.value is not None and shown not in message and str(exc.value) not in message:
        message += f", got {shown}"
    return ConfigurationError(message, file=doc.file if doc is not None else fallback,
                              line=line, field=name, value=exc.value, hint=exc.hint)


def _bare(exc: ConfigurationError) -> str:
    """The message of a located ConfigurationError without its ``file: field:`` prefix."""
    text = exc.message
    for prefix in (f"{exc.file}: " if exc.file else None, f"{exc.field}: " if exc.field else None):
        if prefix and text.startswith(prefix):
            text = text[len(prefix):]
    return text


def _visa_library(value: str, rel: Any, ctx: schema.Context) -> str:
    """Resolve the file of ``<file>@sim`` against the bench file, then the working directory.

    ``packaged:NAME`` (a shipped pyvisa-sim file, resolved by ``sim.resources``) passes through.
    """
    if not value.endswith("@sim") or value == "@sim" or value.startswith("packaged:"):
        return value
    file_part = value[: -len("@sim")]
    for candidate in (rel("visa_library", file_part), Path(file_part)):
        if candidate.is_file():
            return f"{candidate.resolve()}@sim"
    raise ctx.error(("visa_library",), f"pyvisa-sim file {file_part!r} not found", value,
                    hint="the path is relative to the bench file")


def _arm(a: dict[str, Any]) -> ArmSetup:
    base = a.get("base_in_s1", {})
    rot = so3.rotvec_to_matrix(np.radians(np.asarray(base.get("rotvec_deg", [0.0, 0.0, 0.0]),
                                                      float)))
    return ArmSetup(arm_model(a["model"]), rot,
                    np.asarray(base.get("translation_m", [0.0, 0.0, 0.0]), float),
                    float(a.get("payload_kg", 0.0)),
                    np.asarray(a.get("payload_cog_m", [0.0, 0.0, 0.0]), float),
                    np.radians(np.asarray(a["home_joints_deg"], float)))


def _frame(pose: dict[str, Any], name: str, parent: str) -> Frame:
    rot = so3.rotvec_to_matrix(np.radians(np.asarray(pose["rotvec_deg"], float)))
    return Frame(rot, np.asarray(pose["translation_m"], float), name, parent)


def _geometry(g: dict[str, Any], ctx: schema.Context) -> BenchGeometry:
    layouts: dict[str, SmrLayout] = {}
    for frame in ("S0", "S1", "S3"):
        if frame not in g["smrs"]:
            raise ctx.error(("geometry", "smrs"), f"no SMR layout for frame {frame}", None,
                            hint=f"add geometry.smrs.{frame} with at least 3 SMRs")
    for frame, smrs in g["smrs"].items():
        layout = SmrLayout.from_mapping(frame, smrs)
        centred = layout.coords - layout.coords.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[1] <= 1e-6 * max(sv[0], 1e-12) or sv[0] < 1e-6:
            raise ctx.error(("geometry", "smrs", frame),
                            f"the SMRs of {frame} are collinear (or coincide): a frame needs "
                            "3 points that span a plane", list(smrs),
                            hint="move one SMR off the line through the others")
        layouts[frame] = layout
    det = g["detector"]
    axis, inc = np.asarray(det["axis_s0"], float), np.asarray(g["incident_s0"], float)
    cos = float(abs(axis @ inc) / (np.linalg.norm(axis) * np.linalg.norm(inc)))
    angle = math.degrees(math.acos(min(cos, 1.0)))
    if angle < schema.MIN_INCIDENT_AXIS_DEG:
        raise ctx.error(("geometry", "incident_s0"),
                        f"V_incident is {angle:.3g} deg from the detector axis "
                        f"{det['axis_s0']}: the detector could not turn to the fields' α "
                        f"(at least {schema.MIN_INCIDENT_AXIS_DEG:g} deg needed)",
                        g["incident_s0"],
                        hint="the beam is nominally perpendicular to the detector rotation axis")
    ctx.require_increasing(("geometry", "detector", "characterisation_betas_deg"),
                           det["characterisation_betas_deg"])
    try:
        return BenchGeometry(
            layouts=layouts,
            s0_in_tracker=_frame(g["s0_in_tracker"], "S0", "T"),
            s1_in_s0=_frame(g["s1_in_s0"], "S1", "S0"),
            tool=_frame(g["tool"], "S3", "S2"),
            home=_frame(g["home"], "S2", "S1"),
            detector_smr=det["smr"],
            detector_smr_radius_m=float(det["radius_m"]),
            detector_centre_s0=np.asarray(det["centre_s0_m"], float),
            detector_axis_s0=np.asarray(det["axis_s0"], float),
            incident_s0=np.asarray(g["incident_s0"], float),
            characterisation_betas=np.radians(det["characterisation_betas_deg"]),
        )
    except ValueError as exc:
        raise ctx.error(("geometry",), f"invalid geometry: {exc}", None) from None


def _optics(o: dict[str, Any]) -> BenchOptics:
    from bsdf_instrument.bsdf import solid_angle_from_pinhole

    if "omega_det_sr" in o:
        omega = float(o["omega_det_sr"])
    else:
        omega = solid_angle_from_pinhole(o["pinhole_diameter_m"], o["focal_length_m"])
    return BenchOptics(
        omega_det_sr=omega,
        wavelength_m=float(o.get("wavelength_m", math.nan)),
        bandwidth_m=float(o.get("bandwidth_m", math.nan)),
        incident_polarisation=o["incident_polarisation"],
        detected_polarisation=o["detected_polarisation"],
        spot_diameter_m=float(o["spot_diameter_m"]),
        pinhole_diameter_m=o.get("pinhole_diameter_m"),
        focal_length_m=o.get("focal_length_m"),
        source_drift_rel_per_h=float(o.get("source_drift_rel_per_h", 0.0)),
        omega_det_u_rel=float(o.get("omega_det_u_rel", 0.0)),
        detector_linearity_u_rel=float(o.get("detector_linearity_u_rel", 0.0)),
    )
