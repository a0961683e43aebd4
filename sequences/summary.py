"""The closing summary a person reads at the end of ``run`` / ``resume``, and the exit code.

The numbers come from the phases (``RunContext.summary``): orientation error before and after
compensation (:data:`~bsdf_instrument.orientation_stats.COMPONENT_RMS`, the paper's Table 2
statistic, and :data:`~bsdf_instrument.orientation_stats.GEODESIC_RMS`, each named),
points measured against points planned, and on the twin the measured BSDF against the true one.
"""

from __future__ import annotations

from typing import Any

from bsdf_instrument.export_formats import FORMATS
from bsdf_instrument.orientation_stats import COMPONENT_RMS, GEODESIC_RMS

EXIT_CODES = {"finished": 0, "faulted": 1, "aborted": 130}


def exit_code(outcome: Any) -> int:
    return EXIT_CODES.get(outcome.state, 1)


def _count(n: Any, noun: str) -> str:
    """``1 iteration``, ``3 iterations``; ``? iterations`` when not known."""
    if not isinstance(n, int):
        return f"? {noun}s"
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{unit}"


def format_summary(outcome: Any) -> str:
    s: dict[str, Any] = outcome.summary
    lines = [f"run {outcome.run_id}: {outcome.state}"]
    if outcome.error:
        lines.append(f"  error: {outcome.error}")
    if "circle_rms_m" in s:
        lines.append(f"  characterisation: detector circle fit rms "
                     f"{_fmt(1e6 * s['circle_rms_m'], '.1f', ' µm')}")
    if "orientation_before_arcsec" in s:
        lines.append(
            f"  orientation error ({COMPONENT_RMS.label}, {s.get('calibration_fields', '?')} "
            f"fields): {_fmt(s['orientation_before_arcsec'], '.1f', '″')} theoretical alignment"
            f" → {_fmt(s.get('orientation_after_arcsec'), '.1f', '″')} after compensation "
            f"({_count(s.get('calibration_iterations'), 'iteration')})")
    if "orientation_before_geodesic_rms_arcsec" in s:
        lines.append(
            f"    {GEODESIC_RMS.label} (= √3 × the above, as in orientation_error.png): "
            f"{_fmt(s['orientation_before_geodesic_rms_arcsec'], '.1f', '″')} → "
            f"{_fmt(s.get('orientation_after_geodesic_rms_arcsec'), '.1f', '″')}")
    if "calibration_from" in s:
        lines.append(f"  compensation table: {s['calibration_from']}")
    for key, n in sorted(s.get("points", {}).items()):
        planned = s.get("points_planned", {}).get(key, "?")
        lines.append(f"  {key}: {n}/{planned} points measured")
    truth = s.get("bsdf_vs_true")
    if truth:
        lines.append(
            f"  twin: measured/true BSDF − 1: median {_fmt(truth.get('median_rel'), '+.3%')}, "
            f"worst {_fmt(truth.get('max_abs_rel'), '.3%')} over {truth.get('n', 0)} points; "
            f"θ ≤ 45°: worst {_fmt(truth.get('max_abs_rel_le45'), '.3%')}; "
            f"within 2σ: {_fmt(truth.get('within_2sigma'), '.0%')}")
    lines.append(f"results: {outcome.run_dir}  (run.sqlite, log.jsonl, metadata.json)")
    if outcome.state == "finished":
        lines.append(f"  plots:  bsdf-bench report {outcome.run_dir}")
        lines.append(f"  export: bsdf-bench export {outcome.run_dir} "
                     f"--format {'|'.join(FORMATS)}")
    else:
        lines.append(f"  continue: bsdf-bench resume {outcome.run_dir}")
    return "\n".join(lines)
