"""The calibrate phase's "tolerance not reached" warning: given only when no try of a field came
within the tolerance, with the number compared first; the shipped sequences calibrate clean.

Before: the warning compared the re-measured error in arcsec with the tolerance in radians, so
every field of every run warned ("error 12.2″ ... tolerance 20.0″"), and full-bsdf's 20″ was
under what a corrected move repeats to on its grid."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from sequences import runner

ROOT = Path(__file__).resolve().parents[2]
WARNING = "calibration_tolerance_not_reached"


def _calibrate(tmp_path: Path, shipped: str, seed: int, **overrides: Any
               ) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Run the characterise and calibrate phases of a shipped sequence on the twin: (the
    warnings, the stored tries)."""
    data = yaml.safe_load((ROOT / "sequences" / shipped).read_text())
    data["phases"] = [p for p in data["phases"] if "acquire" not in p]
    for p in data["phases"]:
        if "calibrate" in p:
            p["calibrate"].update(overrides)
    seq = tmp_path / shipped
    seq.write_text(yaml.safe_dump(data, sort_keys=False))
    prepared = runner.prepare_new(seq, out=tmp_path / "run", seed=seed)
    outcome = runner.execute(prepared, console=None)
    assert outcome.state == "finished", outcome.error
    events = [json.loads(line) for line in
              (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    from bsdf_instrument.store import RunStore

    with RunStore.open(tmp_path / "run", read_only=True) as store:
        _, iterations = store.load_calibration()
    tries = [d for it in iterations if not it.get("verification") for d in it["details"]]
    return [e for e in events if e.get("event") == WARNING], tries


def test_the_warning_says_what_was_compared(tmp_path: Path) -> None:
    warnings, tries = _calibrate(tmp_path, "demo.yaml", seed=3, tolerance_arcsec=20.0,
                                 max_iterations=1)
    reached = {t["field_index"] for t in tries if t["error_arcsec"] <= 20.0}
    warned = {w["field"] for w in warnings}
    assert warned == {t["field_index"] for t in tries} - reached
    assert reached, "the twin should reach 20″ on some demo field within one correction"
    for w in warnings:
        best = min(t["error_arcsec"] for t in tries if t["field_index"] == w["field"])
        assert w["best_error_arcsec"] == best > w["tolerance_arcsec"] == 20.0
        assert w["corrections"] == 1
        assert "best try" in w["message"]


def test_full_bsdf_calibrates_clean(tmp_path: Path) -> None:
    warnings, tries = _calibrate(tmp_path, "full-bsdf.yaml", seed=11)
    assert len({t["field_index"] for t in tries}) == 48
    assert warnings == []


def test_demo_calibrates_clean(tmp_path: Path) -> None:
    warnings, _ = _calibrate(tmp_path, "demo.yaml", seed=7)
    assert warnings == []
