"""One definition per orientation statistic, named wherever a number is shown (issue 14)."""

from __future__ import annotations

import csv
import math
from types import SimpleNamespace

import numpy as np
import pytest

from bsdf_instrument.config.sequence import expand_axis
from bsdf_instrument.exports import export_csv
from bsdf_instrument.orientation_stats import (
    COMPONENT_RMS,
    GEODESIC_RMS,
    component_rms,
    component_rms_arcsec,
    geodesic_angles,
    geodesic_rms,
)
from bsdf_instrument.report import _angle_error, orientation_error_figure
from bsdf_instrument.store import PointRecord
from bsdf_instrument.units import ARCSEC
from sequences.phases.calibrate import rms_arcsec
from sequences.summary import format_summary


def _errors(seed: int = 5) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 10 * ARCSEC, (6, 3))


def test_the_two_statistics_and_their_relation() -> None:
    e = _errors()
    assert component_rms(e) == pytest.approx(math.sqrt(np.mean(e**2)))
    assert geodesic_angles(e) == pytest.approx(np.linalg.norm(e, axis=1))
    assert geodesic_rms(e) == pytest.approx(math.sqrt(3) * component_rms(e))
    # the calibrate phase's summary statistic is this one, not its own copy
    assert rms_arcsec(e) == component_rms_arcsec(e)
    assert math.isnan(component_rms(np.empty((0, 3))))


def test_console_summary_names_each_statistic() -> None:
    e = _errors()
    s = {"orientation_before_arcsec": component_rms_arcsec(e * 40),
         "orientation_after_arcsec": component_rms_arcsec(e),
         "orientation_before_geodesic_rms_arcsec": geodesic_rms(e * 40) / ARCSEC,
         "orientation_after_geodesic_rms_arcsec": geodesic_rms(e) / ARCSEC,
         "calibration_fields": 6, "calibration_iterations": 2}
    out = SimpleNamespace(run_id="r", state="finished", error=None, summary=s, run_dir="d")
    text = format_summary(out)
    line = next(ln for ln in text.splitlines() if "orientation error" in ln)
    assert COMPONENT_RMS.label in line and f"{component_rms_arcsec(e):.1f}″" in line
    geo = next(ln for ln in text.splitlines() if GEODESIC_RMS.label in ln)
    assert f"{geodesic_rms(e) / ARCSEC:.1f}″" in geo
    assert "(2 iterations)" in line
    one = format_summary(SimpleNamespace(**{**vars(out), "summary": {
        **s, "calibration_iterations": 1}}))
    assert "(1 iteration)" in one
    # the export hint names every format the export command takes
    hint = next(ln for ln in text.splitlines() if "bsdf-bench export" in ln)
    assert "bluesky-jsonl" in hint and "lbnl-xml" in hint


def test_orientation_plot_labels_its_series() -> None:
    its = [{"iteration": k, "orientation_error": _errors(k) * 10.0**-k} for k in range(3)]
    fig = orientation_error_figure(its)
    ax1 = fig.axes[0]
    lines = {ln.get_label(): ln.get_ydata() for ln in ax1.get_lines()}
    assert lines[COMPONENT_RMS.label] == pytest.approx(
        [component_rms_arcsec(it["orientation_error"]) for it in its])
    assert lines[GEODESIC_RMS.label] == pytest.approx(
        [geodesic_rms(it["orientation_error"]) / ARCSEC for it in its])


def test_error_map_uses_the_console_statistic_and_names_it(new_store) -> None:  # type: ignore[no-untyped-def]
    store = new_store()
    its = [{"iteration": k, "orientation_error": _errors(k)} for k in range(2)]
    err, source = _angle_error(store, ({}, its))
    assert err == pytest.approx(component_rms(its[-1]["orientation_error"]))
    assert COMPONENT_RMS.label in source


def test_points_fallback_says_estimated(new_store) -> None:  # type: ignore[no-untyped-def]
    store = new_store()
    store.add_point(PointRecord("acquire", 0, 0.0, 0.0, 0.1, math.pi, 0.1, 1e-9, 1e-12, 1e-6,
                                1e-13, 0.3, 0.003, 5 * ARCSEC))
    err, source = _angle_error(store, None)
    assert err == pytest.approx(5 * ARCSEC) and "estimated control error" in source


def test_a_range_axis_is_the_decimals_it_denotes() -> None:
    values = expand_axis({"start": 0.1, "stop": 0.7, "step": 0.1})
    assert values.tolist() == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]
    assert expand_axis({"start": 0, "stop": 70, "step": 10}).tolist() == list(range(0, 71, 10))


def test_csv_commanded_angles_exactly_as_given(new_store) -> None:  # type: ignore[no-untyped-def]
    """The fixture sequence's acquire grid: θi [0, 30, 45, 70] × θs 0..70 step 10; the stored
    radians converted back are not all the written degrees, the CSV's are."""
    store = new_store()
    grid = [(ti, 0.0, ts, 180.0) for ti in (0, 30, 45, 70) for ts in range(0, 71, 10)]
    for k, deg in enumerate(grid):
        r = [math.radians(v) for v in deg]
        store.add_point(PointRecord("acquire", k, *r, 0.5, 1e-9, 1e-12, 1e-6, 1e-13, 0.3,
                                    0.003, 4 * ARCSEC))
    noisy = [v for deg in grid for v in deg if math.radians(v) * (180 / math.pi) != v]
    assert noisy  # the round trip this test is about does lose the written values
    rows = list(csv.DictReader(export_csv(store).open()))
    got = [tuple(float(r[c]) for c in ("theta_i_deg", "phi_i_deg", "theta_s_deg", "phi_s_deg"))
           for r in rows]
    assert got == [tuple(float(v) for v in deg) for deg in grid]
    assert "orientation_error_arcsec" not in rows[0]
    assert float(rows[0]["control_error_estimated_arcsec"]) == pytest.approx(4)


def test_csv_point_of_another_field_keeps_its_stored_angles(new_store) -> None:  # type: ignore[no-untyped-def]
    store = new_store()
    store.add_point(PointRecord("acquire", 0, 0.0, 0.0, math.radians(12.5), math.pi, 0.5,
                                1e-9, 1e-12, 1e-6, 1e-13, 0.3, 0.003))
    row = next(csv.DictReader(export_csv(store).open()))
    assert float(row["theta_s_deg"]) == pytest.approx(12.5)  # not the grid's field 0 (θs 0)
