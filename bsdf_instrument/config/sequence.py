"""Sequence files: the sample, the operator and the phases of a run (see docs/files.md).

``load_sequence(path)`` validates against :data:`~bsdf_instrument.config.schema.SEQUENCE` and
expands every ``grid:`` into an (N, 4) array of fields (θi, φi, θs, φs) in radians. Expansion
order is the cartesian product with θi outermost, then φi, θs, and φs innermost (so the detector
sweeps θs for one incidence before the sample moves to the next); explicit ``fields:`` keep their
order. A ``{start, stop, step}`` axis is start, start+step, ... up to stop inclusive (stop is
included when it lies within 1e-9·step of a step, and is then exactly stop: no value of a range
lies beyond its stop, so none beyond the bounds the schema checked stop against); its values
are rounded to the decimals of start and step (0.1 + 2 × 0.1 is 0.3).

A phase's ``exclude:`` regions (:func:`exclude_fields`) then drop fields before anything is
planned: a cone of half-angle ``half_angle_deg`` about the retro-reflection direction (the
scatter direction equal to the incidence direction, where the detector shadows the incident
beam) or the specular direction, or a named ``range`` of angle intervals. The fields kept keep
their expansion order and are numbered 0, 1, ... (the ``field_index`` of points and steps), the
same on resume (the run's copy of the file is expanded and excluded the same way).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import schema
from .yamlio import load_file

MAX_FIELDS = 1_000_000
_AXES = ("theta_i_deg", "phi_i_deg", "theta_s_deg", "phi_s_deg")
#: a field on a region's boundary (a cone's half-angle, an interval's end) is inside it: the
#: angles are compared with this slack (deg) for the round-off of the trigonometry
REGION_SLACK_DEG = 1e-9


@dataclass(frozen=True)
class Excluded:
    """What one ``exclude:`` region of a phase dropped: ``label`` in words (``retro-reflection
    cone 6° (detector shadow)``), ``count`` fields (a field inside several regions counts for
    the first), ``index`` its position in the list."""

    label: str
    count: int
    index: int


@dataclass(frozen=True, eq=False)
class PhaseSpec:
    """One phase: ``kind`` (characterise|calibrate|acquire), validated ``params`` (file units,
    defaults filled), ``fields`` (N, 4) rad or None, and ``label``: the kind, suffixed with
    ``-2``, ``-3`` ... when a kind repeats (the run store's phase key)."""

    kind: str
    params: dict[str, Any]
    fields: NDArray[np.float64] | None
    label: str
    index: int
    #: per ``exclude:`` region, what it dropped from the phase's fields (``fields`` is without)
    excluded: tuple[Excluded, ...] = ()
    #: the phase's fields before the exclusions (0 without fields)
    n_listed: int = 0


@dataclass(frozen=True, eq=False)
class SequenceConfig:
    name: str
    path: Path
    text: str
    sample: dict[str, Any]
    operator: str
    phases: tuple[PhaseSpec, ...]
    config_hash: str
    data: dict[str, Any]

    def phase(self, label: str) -> PhaseSpec:
        for p in self.phases:
            if p.label == label:
                return p
        raise KeyError(label)


def _decimals(*values: float) -> int:
    """The decimal places that write ``values`` exactly (their shortest repr), at most 12."""
    places = [-int(Decimal(repr(float(v))).as_tuple().exponent) for v in values]
    return min(12, max(0, *places))


def expand_axis(axis: object) -> NDArray[np.float64]:
    """A grid axis (number, list, or {start, stop, step}) → its values in degrees."""
    if isinstance(axis, dict):
        start, stop, step = float(axis["start"]), float(axis["stop"]), float(axis["step"])
        n = int(np.floor((stop - start) / step + 1e-9)) + 1
        # the values the file denotes, in its own decimals: 0.1 + 2 × 0.1 is 0.3, not
        # 0.30000000000000004 (the CSV export writes these commanded angles as they are)
        values = np.round(start + step * np.arange(n), _decimals(start, step))
        # an included stop is stop itself: start + k·step may exceed it by the tolerance or by
        # rounding, and a stop just inside a bound (θ < 90) must not become a value beyond it
        values[-1] = min(values[-1], stop)
        return values
    if isinstance(axis, list):
        return np.asarray(axis, float)
    return np.asarray([axis], float)


def expand_grid(grid: dict[str, Any]) -> NDArray[np.float64]:
    """Cartesian product θi (outermost), φi, θs, φs (innermost) → (N, 4) degrees."""
    axes = [expand_axis(grid[k]) for k in _AXES]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.ravel() for m in mesh], axis=-1)


def phase_labels(kinds: list[str]) -> list[str]:
    """A phase's label from its kind and rank: ``acquire``, ``acquire-2``, ... (the key of its
    points in the store and of ``export --phase``)."""
    counts: dict[str, int] = {}
    labels = []
    for kind in kinds:
        counts[kind] = counts.get(kind, 0) + 1
        labels.append(kind if counts[kind] == 1 else f"{kind}-{counts[kind]}")
    return labels


def _unit(theta_deg: NDArray[np.float64], phi_deg: NDArray[np.float64]
          ) -> NDArray[np.float64]:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """The angle between unit vectors, row by row (atan2: exact near 0 and 180°)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1),
                                 np.sum(a * b, axis=-1)))


def region_label(kind: str, body: dict[str, Any]) -> str:
    """A region in words, for the preflight's count: ``retro-reflection cone 6° (detector
    shadow)``, ``range θs 60..80°, φs 100..110° (cable)``."""
    if kind in ("retro", "specular"):
        what = "retro-reflection" if kind == "retro" else "specular"
        text = f"{what} cone {body['half_angle_deg']:g}°"
    else:
        names = {"theta_i_deg": "θi", "phi_i_deg": "φi", "theta_s_deg": "θs", "phi_s_deg": "φs"}
        text = "range " + ", ".join(f"{names[k]} {body[k][0]:g}..{body[k][1]:g}°"
                                    for k in _AXES if k in body)
    return f"{text} ({body['name']})" if body.get("name") else text


def region_mask(kind: str, body: dict[str, Any], fields_deg: NDArray[np.float64]
                ) -> NDArray[np.bool_]:
    """Which fields (N, 4) deg [θi, φi, θs, φs] lie in one ``exclude:`` region.

    ``retro``: the scatter direction (θs, φs) within ``half_angle_deg`` of the incidence
    direction (θi, φi), the retro-reflection; ``specular``: within it of (θi, φi + 180°).
    ``range``: every interval given holds the field's angle (θ: lo ≤ θ ≤ hi; φ modulo 360°:
    [-30, 30] holds 350)."""
    f = np.asarray(fields_deg, float).reshape(-1, 4)
    if kind in ("retro", "specular"):
        towards = _unit(f[:, 0], f[:, 1] + (180.0 if kind == "specular" else 0.0))
        angle = _angle_deg(_unit(f[:, 2], f[:, 3]), towards)
        return angle <= float(body["half_angle_deg"]) + REGION_SLACK_DEG
    inside = np.ones(len(f), bool)
    for col, key in enumerate(_AXES):
        if key not in body:
            continue
        lo, hi = (float(v) for v in body[key])
        if key.startswith("phi"):
            inside &= np.mod(f[:, col] - lo + REGION_SLACK_DEG, 360.0) <= hi - lo + 2 * \
                REGION_SLACK_DEG
        else:
            inside &= (f[:, col] >= lo - REGION_SLACK_DEG) & (f[:, col] <= hi + REGION_SLACK_DEG)
    return inside


def exclude_fields(fields_deg: NDArray[np.float64], regions: list[dict[str, Any]]
                   ) -> tuple[NDArray[np.float64], tuple[Excluded, ...]]:
    """``fields_deg`` (N, 4) without the fields inside any of ``regions`` (validated
    ``exclude:`` entries), in their order, and what each region dropped."""
    f = np.asarray(fields_deg, float).reshape(-1, 4)
    keep = np.ones(len(f), bool)
    out = []
    for i, entry in enumerate(regions):
        (kind, body), = entry.items()
        hit = region_mask(kind, body, f) & keep
        out.append(Excluded(region_label(kind, body), int(hit.sum()), i))
        keep &= ~hit
    return f[keep], tuple(out)


def phase_fields_deg(params: dict[str, Any]
                     ) -> tuple[NDArray[np.float64] | None, tuple[Excluded, ...], int]:
    """A validated phase's fields (N, 4) in degrees exactly as the file gives them, its grid
    expanded and its ``exclude:`` regions dropped; what each region dropped; the count before.
    None for a phase without fields (characterise, ``fields: auto``)."""
    if "grid" in params:
        listed = expand_grid(params["grid"])
    elif isinstance(params.get("fields"), list):
        listed = np.asarray(params["fields"], float).reshape(-1, 4)
    else:
        return None, (), 0
    kept, excluded = exclude_fields(listed, params.get("exclude") or [])
    return kept, excluded, len(listed)


def commanded_fields_deg(data: dict[str, Any]) -> dict[str, NDArray[np.float64]]:
    """Per phase label, the fields ``(N, 4)`` [θi, φi, θs, φs] in degrees exactly as the
    validated sequence ``data`` gives them (grids expanded, exclusions dropped, as
    :func:`load_sequence` numbers them; ``fields: auto`` left out)."""
    entries = [next(iter(e.items())) for e in data.get("phases", [])]
    out: dict[str, NDArray[np.float64]] = {}
    for label, (_, params) in zip(phase_labels([k for k, _ in entries]), entries, strict=True):
        fields, _, _ = phase_fields_deg(params)
        if fields is not None:
            out[label] = fields
    return out


def load_sequence(path: str | Path, *, relative_to: str | Path | None = None) -> SequenceConfig:
    """Load and validate a sequence file, expanding its grids; errors are ConfigurationErrors.

    ``relative_to``: the folder a relative ``calibration`` path starts from, when the file is a
    copy read elsewhere (a run folder's ``sequence.yaml`` on resume); default its own folder."""
    p = Path(path)
    folder = Path(relative_to) if relative_to is not None else p.parent
    doc = load_file(p)
    data = schema.validate("sequence", doc)
    ctx = schema.Context(doc)
    phases: list[PhaseSpec] = []
    labels = phase_labels([next(iter(e)) for e in data["phases"]])
    for i, entry in enumerate(data["phases"]):
        (kind, params), = entry.items()
        label = labels[i]
        if "grid" in params:
            sizes = [expand_axis(params["grid"][k]).size for k in _AXES]
            if int(np.prod(sizes, dtype=float)) > MAX_FIELDS:
                raise ctx.error(("phases", i, kind, "grid"),
                                f"the grid has {int(np.prod(sizes, dtype=float))} fields, more "
                                f"than {MAX_FIELDS}", sizes, hint="use coarser steps")
        # fields: auto is None here, placed on the next acquire's fields below
        deg, excluded, n_listed = phase_fields_deg(params)
        if deg is not None and n_listed and not len(deg):
            raise ctx.error(("phases", i, kind, "exclude"), f"the exclude regions drop all "
                            f"{n_listed} fields of this {kind} phase ("
                            + ", ".join(f"{e.label} {e.count}" for e in excluded) + ")",
                            [e.label for e in excluded],
                            hint="narrow the regions, or widen the grid")
        fields = None if deg is None else np.radians(deg)
        cal = params.get("calibration")
        if isinstance(cal, str) and cal not in ("this", "none"):
            q = Path(cal)
            params["calibration"] = str(q if q.is_absolute() else (folder / q))
        phases.append(PhaseSpec(kind, params, fields, label, i, excluded, n_listed))
    phases = _place_auto_fields(phases, ctx)
    _check_phase_order(phases, ctx)
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return SequenceConfig(
        name=data.get("name") or p.stem,
        path=p,
        text=doc.text,
        sample=data["sample"],
        operator=data["operator"],
        phases=tuple(phases),
        config_hash=hashlib.sha256(canonical.encode()).hexdigest(),
        data=data,
    )


def _place_auto_fields(phases: list[PhaseSpec], ctx: schema.Context) -> list[PhaseSpec]:
    """``calibrate: {fields: auto, count: N}``: N fields of the next acquire phase chosen by
    :func:`bsdf_instrument.placement.place_fields` (the choice's covering radius is kept in the
    phase's params as ``placement_radius``)."""
    from bsdf_instrument.placement import place_fields

    out = list(phases)
    for j, spec in enumerate(out):
        if spec.kind != "calibrate" or spec.params.get("fields") != "auto":
            continue
        target = next((p for p in out[j + 1:] if p.kind == "acquire" and p.fields is not None),
                      None)
        if target is None:
            raise ctx.error(("phases", spec.index, spec.kind, "fields"), "`auto` places the "
                            "calibration fields on the next acquire phase's fields, and there "
                            "is none after this calibrate", "auto",
                            hint="add an acquire phase after it, or list the fields")
        assert target.fields is not None
        placed = place_fields(target.fields, int(spec.params.get("count", 24)))
        params = {**spec.params, "placed_on": target.label,
                  "placement_radius": placed.covering_radius}
        out[j] = dataclasses.replace(spec, params=params, fields=target.fields[placed.index])
    return out


def _check_phase_order(phases: list[PhaseSpec], ctx: schema.Context) -> None:
    """What a phase needs from the phases before it, checked before any run starts.

    * one characterise and one calibrate at most: the run store keeps one of each, so a second
      would silently reuse the first's result (recalibrate in a new run instead);
    * calibrate needs an earlier characterise;
    * acquire needs an earlier characterise, or a calibration from another run (its
      characterisation is adopted); ``calibration: this`` needs an earlier calibrate;
    * characterise ``betas_deg`` strictly increasing (the α(β) table's abscissa).
    """
    seen: dict[str, int] = {}
    for spec in phases:
        where = ("phases", spec.index, spec.kind)
        if spec.kind in ("characterise", "calibrate") and spec.kind in seen:
            raise ctx.error(where, f"a second {spec.kind} phase would reuse the first's result "
                            "(a run keeps one)", spec.kind,
                            hint="start a new run for a new characterisation or calibration; an "
                                 "acquire can name this run's calibration by its folder")
        if spec.kind == "calibrate" and "characterise" not in seen:
            raise ctx.error(where, "calibrate needs an earlier characterise phase", spec.kind,
                            hint="put `- characterise: {}` before it")
        if spec.kind == "acquire":
            cal = spec.params.get("calibration", "this")
            if cal == "this" and "calibrate" not in seen:
                raise ctx.error((*where, "calibration"), "`this` names the calibrate phase of "
                                "this run, and there is none before this acquire", cal,
                                hint="add a calibrate phase before it, name an earlier run's "
                                     "folder, or write `none`")
            from_other_run = cal not in ("this", "none")
            if "characterise" not in seen and not from_other_run:
                raise ctx.error(where, "acquire needs an earlier characterise phase (or a "
                                "calibration from another run, whose characterisation it "
                                "adopts)", spec.kind, hint="put `- characterise: {}` first")
        if spec.kind == "characterise" and spec.params.get("betas_deg"):
            ctx.require_increasing((*where, "betas_deg"), spec.params["betas_deg"])
        seen[spec.kind] = spec.index
