"""Read the sections the twin needs (``name``, ``geometry``, ``optics``, ``twin``) from a twin
profile — a bench file (app_api.md) — with the safe YAML loader.

This small reader keeps the twin independent of the full bench-file loader; it accepts exactly
the geometry/optics keys the bench-file schema defines and ignores the other sections
(``instruments``, ``limits``...), which belong to the application.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from bsdf_instrument.bsdf import solid_angle_from_pinhole
from bsdf_instrument.frames import Frame
from bsdf_instrument.geometry import BenchGeometry, BenchOptics, SmrLayout
from drivers.errors import ConfigurationError

BENCHES = Path(__file__).resolve().parent.parent / "benches"
SHIPPED = ("csl-config1.yaml", "csl-config2.yaml")


@dataclass(frozen=True, eq=False)
class Profile:
    """What a twin profile holds: its name, nominal geometry and optics, raw ``twin:`` section."""

    name: str
    path: Path | None
    geometry: BenchGeometry
    optics: BenchOptics
    twin: Mapping[str, Any]


def shipped_profiles() -> list[Path]:
    """The paper's two configurations, ``sim/benches/csl-config1.yaml`` and ``-config2.yaml``."""
    return [BENCHES / n for n in SHIPPED]


def _get(d: Mapping[str, Any], key: str, where: str, file: str) -> Any:
    if not isinstance(d, Mapping) or key not in d:
        raise ConfigurationError("missing key", file=file, field=f"{where}.{key}")
    return d[key]


def _vec(value: Any, where: str, file: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError("expected 3 numbers", file=file, field=where,
                                 value=value) from exc
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ConfigurationError("expected 3 finite numbers", file=file, field=where, value=value)
    return a


def _frame(d: Any, name: str, parent: str, where: str, file: str) -> Frame:
    rv = _vec(_get(d, "rotvec_deg", where, file), f"{where}.rotvec_deg", file)
    t = _vec(_get(d, "translation_m", where, file), f"{where}.translation_m", file)
    return Frame(Rotation.from_rotvec(np.radians(rv)).as_matrix(), t, name, parent)


def geometry_from_mapping(g: Mapping[str, Any], file: str = "<profile>") -> BenchGeometry:
    """``geometry:`` section → :class:`BenchGeometry` (deg in the file, SI out)."""
    smrs = _get(g, "smrs", "geometry", file)
    layouts = {}
    for frame, pts in dict(smrs).items():
        if not isinstance(pts, Mapping):
            raise ConfigurationError("expected a mapping SMR name -> [x, y, z]", file=file,
                                     field=f"geometry.smrs.{frame}", value=pts)
        coords = {n: _vec(v, f"geometry.smrs.{frame}.{n}", file) for n, v in pts.items()}
        layouts[str(frame)] = SmrLayout.from_mapping(str(frame), coords)
    det = _get(g, "detector", "geometry", file)
    try:
        return BenchGeometry(
            layouts=layouts,
            s0_in_tracker=_frame(_get(g, "s0_in_tracker", "geometry", file), "S0", "T",
                                 "geometry.s0_in_tracker", file),
            s1_in_s0=_frame(_get(g, "s1_in_s0", "geometry", file), "S1", "S0",
                            "geometry.s1_in_s0", file),
            tool=_frame(_get(g, "tool", "geometry", file), "S3", "S2", "geometry.tool", file),
            home=_frame(_get(g, "home", "geometry", file), "S2", "S1", "geometry.home", file),
            detector_smr=str(_get(det, "smr", "geometry.detector", file)),
            detector_smr_radius_m=float(_get(det, "radius_m", "geometry.detector", file)),
            detector_centre_s0=_vec(_get(det, "centre_s0_m", "geometry.detector", file),
                                    "geometry.detector.centre_s0_m", file),
            detector_axis_s0=_vec(_get(det, "axis_s0", "geometry.detector", file),
                                  "geometry.detector.axis_s0", file),
            incident_s0=_vec(_get(g, "incident_s0", "geometry", file), "geometry.incident_s0",
                             file),
            characterisation_betas=np.radians(np.asarray(
                _get(det, "characterisation_betas_deg", "geometry.detector", file), float)),
        )
    except ValueError as exc:
        raise ConfigurationError(str(exc), file=file, field="geometry") from exc


def optics_from_mapping(o: Mapping[str, Any] | None, file: str = "<profile>") -> BenchOptics:
    """``optics:`` section → :class:`BenchOptics` (Ω_det given, or from pin-hole and focal)."""
    o = dict(o or {})
    if "omega_det_sr" in o:
        omega = float(o["omega_det_sr"])
    elif "pinhole_diameter_m" in o and "focal_length_m" in o:
        omega = solid_angle_from_pinhole(float(o["pinhole_diameter_m"]),
                                         float(o["focal_length_m"]))
    else:
        raise ConfigurationError("give omega_det_sr or pinhole_diameter_m and focal_length_m",
                                 file=file, field="optics")
    return BenchOptics(
        omega_det_sr=omega,
        wavelength_m=float(o.get("wavelength_m", 633e-9)),
        bandwidth_m=float(o.get("bandwidth_m", 1e-9)),
        incident_polarisation=str(o.get("incident_polarisation", "unpolarised")),
        detected_polarisation=str(o.get("detected_polarisation", "unpolarised")),
        spot_diameter_m=float(o.get("spot_diameter_m", 0.0)),
        pinhole_diameter_m=o.get("pinhole_diameter_m"),
        focal_length_m=o.get("focal_length_m"),
    )


def load_profile(path: str | Path) -> Profile:
    """Read a twin profile (a bench file with a ``twin:`` section). ``extends`` is followed."""
    p = Path(path)
    data = _read(p, set())
    file = str(p)
    twin = data.get("twin") or {}
    if not isinstance(twin, Mapping):
        raise ConfigurationError("expected a mapping", file=file, field="twin", value=twin)
    return Profile(
        name=str(data.get("name", p.stem)),
        path=p,
        geometry=geometry_from_mapping(_get(data, "geometry", "<bench>", file), file),
        optics=optics_from_mapping(data.get("optics"), file),
        twin=twin,
    )


def _read(p: Path, seen: set[Path]) -> dict[str, Any]:
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigurationError(f"cannot read twin profile: {exc.strerror}", file=str(p)) from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigurationError(f"not valid YAML: {exc}".splitlines()[0], file=str(p)) from exc
    if not isinstance(data, dict):
        raise ConfigurationError("a bench file must be a mapping", file=str(p))
    parent = data.pop("extends", None)
    if parent is None:
        return data
    base_path = (p.parent / str(parent)).resolve()
    if base_path in seen:
        raise ConfigurationError("circular extends", file=str(p), field="extends", value=parent)
    base = _read(base_path, seen | {p.resolve()})
    base.update(data)  # every section given here replaces the inherited one
    return base
