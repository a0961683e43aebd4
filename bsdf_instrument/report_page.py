"""The report's summary page: one self-contained HTML file (PNGs inline as base64, no external
asset) with the run's metadata, its findings (the closing summary and the warnings and errors of
``log.jsonl``), what the figures leave out, the error budget with the run's measured control
error, and the figures. Only reads the run; the log is scanned line by line with a substring
test before any JSON parsing, so a long log costs one pass and little memory.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .orientation_stats import COMPONENT_RMS, GEODESIC_RMS

#: at most this many warnings/errors listed on the page (the count of the rest is given)
MAX_MESSAGES = 50
_LEVELS = ("warning", "error", "critical")
_STANDARD = {"timestamp", "level", "event", "run_id", "phase", "field", "instrument", "logger"}


@dataclass(frozen=True)
class Message:
    """A warning or error of the run's log."""

    timestamp: str
    level: str
    event: str
    where: str
    detail: str


@dataclass(frozen=True)
class Findings:
    """The closing summary of the run's log (empty when the run wrote none: it did not end)
    and its warnings/errors, the first :data:`MAX_MESSAGES` of ``messages_total``."""

    summary: dict[str, Any]
    messages: tuple[Message, ...]
    messages_total: int


@dataclass(frozen=True)
class Figure:
    """A PNG for the page: its caption and bytes."""

    name: str
    caption: str
    png: bytes


#: the log lines worth parsing contain one of these (a JSON string token, quotes included)
_NEEDLES = (b'"summary"', *(b'"' + lv.encode() + b'"' for lv in _LEVELS))
_CHUNK = 8 << 20


def _candidate_lines(chunk: bytes) -> list[bytes]:
    """The lines of ``chunk`` (whole lines) holding a needle, in file order: ``bytes.find``
    over the chunk (C speed), no Python per line."""
    starts: set[int] = set()
    for needle in _NEEDLES:
        i = chunk.find(needle)
        while i >= 0:
            start = chunk.rfind(b"\n", 0, i) + 1
            starts.add(start)
            end = chunk.find(b"\n", i)
            i = chunk.find(needle, len(chunk) if end < 0 else end)
    out = []
    for start in sorted(starts):
        end = chunk.find(b"\n", start)
        out.append(chunk[start:] if end < 0 else chunk[start:end])
    return out


def read_findings(log_path: Path, max_messages: int = MAX_MESSAGES) -> Findings:
    """The last ``summary`` event and the warnings/errors of ``log.jsonl`` (absent: none).
    Read in chunks of whole lines; only the lines that name a level or the summary are
    parsed."""
    summary: dict[str, Any] = {}
    messages: list[Message] = []
    total = 0
    try:
        f = open(log_path, "rb")  # noqa: SIM115 - closed below; a missing log is no findings
    except OSError:
        return Findings({}, (), 0)
    with f:
        rest = b""
        while True:
            block = f.read(_CHUNK)
            data = rest + block
            if not block:
                rest, lines = b"", _candidate_lines(data)
            else:
                cut = data.rfind(b"\n") + 1
                rest, lines = data[cut:], _candidate_lines(data[:cut])
            for line in lines:
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue  # a line cut by a crash
                if not isinstance(obj, dict):
                    continue
                if obj.get("event") == "summary":
                    summary = obj
                elif obj.get("level") in _LEVELS:
                    total += 1
                    if len(messages) < max_messages:
                        messages.append(_message(obj))
            if not block:
                break
    return Findings(summary, tuple(messages), total)


def _message(obj: dict[str, Any]) -> Message:
    where = ", ".join(f"{k} {obj[k]}" for k in ("phase", "field", "instrument")
                      if obj.get(k) is not None)
    extra = {k: v for k, v in obj.items() if k not in _STANDARD}
    detail = json.dumps(extra, ensure_ascii=False, default=str)
    return Message(str(obj.get("timestamp", "")), str(obj.get("level", "")),
                   str(obj.get("event", "")), where, detail[:400])


def _num(value: Any, spec: str, unit: str = "") -> str:
    if isinstance(value, int | float) and math.isfinite(value):
        return f"{value:{spec}}{unit}"
    return "n/a"


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """The closing summary as (finding, value) rows, each statistic named."""
    s = summary
    rows: list[tuple[str, str]] = []
    if "state" in s:
        rows.append(("outcome", str(s["state"]) + (f": {s['error']}" if s.get("error") else "")))
    if "circle_rms_m" in s:
        rows.append(("characterisation: detector circle fit RMS",
                     _num(1e6 * s["circle_rms_m"], ".1f", " µm")))
    stat = s.get("orientation_statistic", COMPONENT_RMS.label)
    if "orientation_before_arcsec" in s:
        rows.append((f"orientation error, {stat} ({s.get('calibration_fields', '?')} fields, "
                     f"{s.get('calibration_iterations', '?')} iterations)",
                     f"{_num(s['orientation_before_arcsec'], '.1f', '″')} theoretical alignment"
                     f" → {_num(s.get('orientation_after_arcsec'), '.1f', '″')} after "
                     "compensation"))
    if "orientation_before_geodesic_rms_arcsec" in s:
        rows.append((f"orientation error, {GEODESIC_RMS.label}",
                     f"{_num(s['orientation_before_geodesic_rms_arcsec'], '.1f', '″')} → "
                     f"{_num(s.get('orientation_after_geodesic_rms_arcsec'), '.1f', '″')}"))
    if "calibration_from" in s:
        rows.append(("compensation table", str(s["calibration_from"])))
    for key, n in sorted((s.get("points") or {}).items()):
        planned = (s.get("points_planned") or {}).get(key, "?")
        rows.append((f"{key}: points measured", f"{n} of {planned}"))
    t = s.get("bsdf_vs_true")
    if isinstance(t, dict) and t:
        rows.append(("twin: measured/true BSDF − 1",
                     f"median {_num(t.get('median_rel'), '+.3%')}, worst "
                     f"{_num(t.get('max_abs_rel'), '.3%')} over {t.get('n', 0)} points "
                     f"(θ ≤ 45°: {_num(t.get('max_abs_rel_le45'), '.3%')}); within 2σ: "
                     f"{_num(t.get('within_2sigma'), '.0%')}"))
    return rows


def budget_rows(control_rad: float, source: str, theta_i_deg: float,
                theta_s_deg: float) -> list[tuple[str, str, str]]:
    """The paper's error budget (sec. 3–5, configuration 1 inputs) with this run's control
    error, at the run's largest (θi, θs): (quantity, value, source) rows."""
    from .error_model import budget

    ti, ts = min(theta_i_deg, 89.0), min(theta_s_deg, 89.0)
    d = budget(control_error=control_rad, theta_i=math.radians(ti),
               theta_s=math.radians(ts)).to_json_dict()
    return [
        ("frames S0..S3, orientation", _num(d["frames_total_arcsec"], ".2f", "″"), "eq. 9"),
        ("characterisation dθ_charac", _num(d["charac_arcsec"], ".2f", "″"), "sec. 4.2"),
        ("control dθ_control", _num(d["control_arcsec"], ".2f", "″"),
         f"this run: {source}" + ("" if d["control_floor_ok"] else
                                  " (below the S3 floor of eq. 18!)")),
        ("angle error", _num(d["angle_error_arcsec"], ".2f", "″"), "eq. 19"),
        (f"BSDF relative error, RSS, at θi = {ti:g}°, θs = {ts:g}°",
         _num(100 * float(d["bsdf_rel_error_rss"]), ".4f", " %"), "eq. 5, Lambertian"),
        ("BSDF relative error, algebraic sum", _num(100 * float(d["bsdf_rel_error_sum"]),
                                                    ".4f", " %"), "eq. 5, Lambertian"),
    ]


def point_budget_rows(point: Any) -> list[tuple[str, ...]]:
    """One point's uncertainty budget (:class:`~bsdf_instrument.uncertainty.PointBudget`):
    (component, quantity, u(x), sensitivity c, contribution |c|·u, share of u_c²) rows, then
    the combined and the expanded uncertainty."""
    b = point.budget
    shares = b.shares()
    rows: list[tuple[str, ...]] = [
        (c.name, c.quantity, f"{c.u:.3g} {c.unit}", f"{c.sensitivity:.4g} sr⁻¹/{c.unit}",
         f"{c.contribution:.3g} sr⁻¹", f"{shares[c.key]:.1%}") for c in b.components]
    rows.append(("combined standard uncertainty u_c", "BSDF", "", "",
                 f"{b.u_c:.3g} sr⁻¹ ({b.u_c / abs(b.bsdf):.2e} of the BSDF)"
                 if b.bsdf else f"{b.u_c:.3g} sr⁻¹", "100%"))
    rows.append((f"expanded uncertainty U (k = {b.k:g})", "BSDF", "", "",
                 f"{b.expanded:.3g} sr⁻¹", ""))
    return rows


POINT_BUDGET_HEAD = ("component", "quantity x", "u(x)", "sensitivity c = ∂BSDF/∂x",
                     "contribution |c|·u(x)", "share of u_c²")


def flatten(data: Any, prefix: str = "") -> list[tuple[str, str]]:
    """Nested metadata as ("a.b", value) rows."""
    if isinstance(data, dict):
        out: list[tuple[str, str]] = []
        for k, v in data.items():
            out += flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    text = data if isinstance(data, str) else json.dumps(data, ensure_ascii=False, default=str)
    return [(prefix, text[:300])]


def _table(rows: Sequence[Sequence[str]], head: Sequence[str]) -> str:
    e = html.escape
    th = "".join(f"<th>{e(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


_STYLE = """body{font-family:sans-serif;max-width:1400px;margin:1em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.2em}td,th{border:1px solid #ccc;padding:2px 8px;
text-align:left;vertical-align:top;font-size:90%}th{background:#eee}img{max-width:100%;
border:1px solid #ddd}figure{margin:1em 0}figcaption{font-size:90%;color:#444}
.warn{color:#a40}ul.notes li{margin:.2em 0}"""


def render(*, run_id: str, status: str, metadata: dict[str, Any], findings: Findings,
           notes: Sequence[str], budget: Sequence[Sequence[str]] | None, budget_note: str,
           figures: Sequence[Figure], point_budget: Sequence[Sequence[str]] | None = None,
           point_note: str = "") -> str:
    """The page's HTML text."""
    e = html.escape
    sample = metadata.get("sample")
    sample_id = sample.get("id", "?") if isinstance(sample, dict) else "?"
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>run {e(run_id)}</title><style>{_STYLE}</style></head><body>",
             f"<h1>Run {e(run_id)}</h1>",
             f"<p>status: <b>{e(status)}</b>; sample {e(str(sample_id))}; operator "
             f"{e(str(metadata.get('operator', '?')))}; started "
             f"{e(str(metadata.get('start_time', '?')))}</p>",
             "<h2>Findings</h2>"]
    rows = summary_rows(findings.summary)
    parts.append(_table(rows, ("finding", "value")) if rows else
                 "<p class='warn'>The run's log has no closing summary (the run did not end, "
                 "or its log is missing).</p>")
    if findings.messages_total:
        listed = len(findings.messages)
        parts.append(f"<h3>Warnings and errors ({findings.messages_total}"
                     + (f", the first {listed} listed" if listed < findings.messages_total
                        else "") + ")</h3>")
        parts.append(_table([(m.timestamp, m.level, m.event, m.where, m.detail)
                             for m in findings.messages],
                            ("time", "level", "event", "where", "detail")))
    else:
        parts.append("<p>No warnings or errors in the run's log.</p>")
    if notes:
        parts.append("<h3>Left out of the figures</h3><ul class='notes'>"
                     + "".join(f"<li>{e(n)}</li>" for n in notes) + "</ul>")
    parts.append("<h2>Figures</h2>")
    for fig in figures:
        data = base64.b64encode(fig.png).decode("ascii")
        parts.append(f"<figure id='{e(fig.name)}'><img alt='{e(fig.name)}' "
                     f"src='data:image/png;base64,{data}'><figcaption>{e(fig.name)}: "
                     f"{e(fig.caption)}</figcaption></figure>")
    parts.append("<h2>Error budget</h2>")
    if budget:
        parts.append(f"<p>{e(budget_note)}</p>")
        parts.append(_table(budget, ("quantity", "value", "source")))
    else:
        parts.append(f"<p>{e(budget_note)}</p>")
    parts.append("<h2>Uncertainty budget of one point</h2>")
    parts.append(f"<p>{e(point_note)}</p>")
    if point_budget:
        parts.append(_table(point_budget, POINT_BUDGET_HEAD))
    parts.append("<h2>Metadata</h2>")
    parts.append(_table(flatten(metadata), ("item", "value")))
    parts.append("<p style='font-size:80%'>″ = arcsec. Written by bsdf-bench report; "
                 "self-contained (no external asset).</p></body></html>")
    return "\n".join(parts)
