"""The ASTM E2387 (Standard Practice for Goniometric Optical Scatter Measurements) items every
export carries: sample, wavelength and bandwidth, polarisation, beam and detector geometry,
the measured quantity and its normalisation, and the uncertainty statement.

They come from the run's metadata (``metadata.json``, written from the bench and sequence files
when the run was created, :func:`bsdf_instrument.store.build_metadata`). An item the bench file
does not state is written as :data:`NOT_STATED` rather than left out, so a reader sees that it
is missing. Where each format puts them: docs/exports.md ("ASTM E2387 metadata").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any
from xml.sax.saxutils import escape

from .uncertainty import COMPONENTS, COVERAGE_K

NOT_STATED = "not stated in the bench file"
#: the sections and items :func:`e2387_metadata` fills (the test of every export checks them)
REQUIRED = {
    "sample": ("id", "description"),
    "source": ("wavelength_m", "bandwidth_m", "incident_polarisation", "spot_diameter_m"),
    "detector": ("detected_polarisation", "omega_det_sr", "pinhole_diameter_m",
                 "focal_length_m", "geometry"),
    "measurement": ("quantity", "angles", "scale", "incidences"),
    "uncertainty": ("statement", "coverage_factor", "combination", "components"),
}


def _stated(value: object) -> object:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return NOT_STATED
    if isinstance(value, str) and not value.strip():
        return NOT_STATED
    return value


def uncertainty_statement() -> dict[str, Any]:
    """The statement every export carries (the per-point figures are in the points)."""
    return {
        "statement": (
            "u(BSDF) per point is the combined standard uncertainty of eq. 1 after the GUM "
            "(JCGM 100:2008): the root-sum-square of the uncorrelated components' "
            "contributions |c|·u(x), each with its sensitivity coefficient c = dBSDF/dx; the "
            f"expanded uncertainty is U = k·u(BSDF) with k = {COVERAGE_K:g} (about 95 % for a "
            "normal distribution). The angle term propagates the field-angle error (eq. 19) "
            "through the local slope of the measured profile, or the Lambertian eq. 5 where no "
            "neighbouring point of the series was measured."),
        "coverage_factor": COVERAGE_K,
        "combination": "root-sum-square of uncorrelated standard uncertainties (GUM eq. 10)",
        "components": [{"key": k, "name": n, "quantity": q, "unit": u}
                       for k, n, q, u in COMPONENTS],
    }


def e2387_metadata(metadata: dict[str, Any], incidences: Sequence[tuple[float, float]] = ()
                   ) -> dict[str, Any]:
    """The E2387 items of a run (its ``metadata``) for an export of ``incidences`` ((θi, φi)
    in degrees)."""
    m = metadata
    sample = m.get("sample") if isinstance(m.get("sample"), dict) else {}
    out: dict[str, Any] = {
        "standard": "ASTM E2387 (goniometric optical scatter measurements)",
        "sample": {"id": _stated(sample.get("id")),
                   "description": _stated(sample.get("description")),
                   "orientation_mark": _stated(sample.get("orientation_mark"))},
        "source": {"wavelength_m": _stated(m.get("wavelength_m")),
                   "bandwidth_m": _stated(m.get("bandwidth_m")),
                   "incident_polarisation": _stated(m.get("incident_polarisation")),
                   "spot_diameter_m": _stated(m.get("spot_diameter_m")),
                   "stated_drift_rel_per_h": _stated(m.get("source_drift_rel_per_h"))},
        "detector": {"detected_polarisation": _stated(m.get("detected_polarisation")),
                     "omega_det_sr": _stated(m.get("omega_det_sr")),
                     "omega_det_u_rel": _stated(m.get("omega_det_u_rel")),
                     "linearity_u_rel": _stated(m.get("detector_linearity_u_rel")),
                     "pinhole_diameter_m": _stated(m.get("pinhole_diameter_m")),
                     "focal_length_m": _stated(m.get("focal_length_m")),
                     "geometry": "pin-hole at the focus of an off-axis parabola on a rotation "
                                 "stage about the sample; the detector field of view overfills "
                                 "the illuminated spot (BSDF = S_scat/(S_src·Ω_det·cos θi))"},
        "measurement": {"quantity": _stated(m.get("quantity")),
                        "angles": _stated(m.get("angles")),
                        "scale": _stated(m.get("scale")),
                        "incidences": [{"theta_i_deg": t, "phi_i_deg": p}
                                       for t, p in incidences] or NOT_STATED},
        "uncertainty": uncertainty_statement(),
        "run": {"run_id": _stated(m.get("run_id")), "start_time": _stated(m.get("start_time")),
                "operator": _stated(m.get("operator")),
                "software": _stated(m.get("software"))},
    }
    return out


def missing(meta: dict[str, Any]) -> list[str]:
    """The :data:`REQUIRED` items absent from an E2387 block ("section.item")."""
    out = []
    for section, items in REQUIRED.items():
        block = meta.get(section)
        for item in items:
            if not isinstance(block, dict) or item not in block or block[item] in (None, ""):
                out.append(f"{section}.{item}")
    return out


def comment_lines(meta: dict[str, Any]) -> list[str]:
    """The block as "E2387 section.item: value" lines (formats that take comments)."""
    lines = [f"E2387 {meta.get('standard', '')}"]
    for section, items in REQUIRED.items():
        block = meta.get(section, {})
        for item in items:
            value = block.get(item, NOT_STATED)
            if section == "uncertainty" and item == "components":
                value = ", ".join(c["name"] for c in value)
            lines.append(f"E2387 {section}.{item}: {value}")
    return lines


def xml_comment(meta: dict[str, Any], points: Sequence[Any] = ()) -> str:
    """An XML comment holding the E2387 block and the measured points with u(BSDF) and the
    expanded U (k = 2), for the LBNL XML export to put after its declaration (XML comments
    are ignored by WINDOW and Radiance). No "--" inside, as XML requires."""
    rows = ["theta_i_deg phi_i_deg theta_s_deg phi_s_deg bsdf_sr-1 u_bsdf_sr-1 "
            f"U_k{COVERAGE_K:g}_sr-1"]
    d = 180.0 / math.pi
    for p in points:
        rows.append(f"{p.theta_i * d:.6g} {p.phi_i * d % 360:.6g} {p.theta_s * d:.6g} "
                    f"{p.phi_s * d % 360:.6g} {p.bsdf:.8g} {p.bsdf_std:.4g} "
                    f"{COVERAGE_K * p.bsdf_std:.4g}")
    body = "\n".join([*comment_lines(meta),
                      "measured points (the tensor tree interpolates them):", *rows])
    return "<!--\n" + escape(body).replace("--", "- -") + "\n-->\n"


def with_xml_comment(xml: bytes, comment: str) -> bytes:
    """``xml`` with ``comment`` after its XML declaration (or first, without one)."""
    data = comment.encode("utf-8")
    if xml.startswith(b"<?xml"):
        end = xml.index(b"?>") + 2
        return xml[:end] + b"\n" + data + xml[end:].lstrip(b"\r\n")
    return data + xml
