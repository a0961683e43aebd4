"""Sequence files: grid expansion order, units, located errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.config import expand_grid, load_sequence, schema_fields, schema_text
from drivers.errors import ConfigurationError

FIX = Path(__file__).parent / "fixtures"


def _seq(tmp_path: Path, old: str, new: str) -> Path:
    text = (FIX / "sequence.yaml").read_text()
    assert old in text, old
    p = tmp_path / "s.yaml"
    p.write_text(text.replace(old, new))
    return p


def test_fixture_expands() -> None:
    s = load_sequence(FIX / "sequence.yaml")
    assert s.name == "demo" and s.operator == "technician"
    assert s.sample == {"id": "SPL-001", "orientation_mark": "notch at +X of S3",
                        "description": "test diffuser"}
    kinds = [p.kind for p in s.phases]
    assert kinds == ["characterise", "calibrate", "acquire", "acquire"]
    assert [p.label for p in s.phases] == ["characterise", "calibrate", "acquire", "acquire-2"]
    assert s.phases[0].fields is None and s.phases[0].params["smr_samples"] == 1
    cal = s.phases[1]
    assert cal.fields is not None and cal.fields.shape == (6, 4)
    assert cal.params["tolerance_arcsec"] == 20.0 and cal.params["max_iterations"] == 3
    acq = s.phases[2]
    assert acq.fields is not None and acq.fields.shape == (4 * 8, 4)
    # θi outermost, θs innermost; degrees → radians
    np.testing.assert_allclose(np.degrees(acq.fields[:9]),
                               [[0, 0, t, 180] for t in range(0, 80, 10)] + [[30, 0, 0, 180]],
                               atol=1e-12)
    assert acq.params["reference"] == {"samples": 10, "every_min": 30.0}
    assert acq.params["dark"] == {"samples": 10}
    assert acq.params["range_a"] == "auto" and acq.params["compensation"] == "nearest"
    acq2 = s.phases[3]
    np.testing.assert_allclose(acq2.fields, np.radians([[0, 0, 30, 180], [45, 0, 20, 180]]))
    assert acq2.params["calibration"] == str(FIX / "../runs/run-001")
    assert acq2.params["samples"] == 5  # default


def test_expand_grid_is_cartesian_in_documented_order() -> None:
    f = expand_grid({"theta_i_deg": [0, 10], "phi_i_deg": 0,
                     "theta_s_deg": {"start": 5, "stop": 6, "step": 0.5}, "phi_s_deg": [90, 180]})
    assert f.shape == (2 * 1 * 3 * 2, 4)
    assert f[0].tolist() == [0, 0, 5, 90] and f[1].tolist() == [0, 0, 5, 180]
    assert f[2].tolist() == [0, 0, 5.5, 90] and f[-1].tolist() == [10, 0, 6, 180]
    # stop included when reached, excluded when the step overshoots it
    assert expand_grid({"theta_i_deg": 0, "phi_i_deg": 0, "phi_s_deg": 0,
                        "theta_s_deg": {"start": 0, "stop": 0.3, "step": 0.1}})[:, 2].size == 4
    assert expand_grid({"theta_i_deg": 0, "phi_i_deg": 0, "phi_s_deg": 0,
                        "theta_s_deg": {"start": 0, "stop": 0.35, "step": 0.1}})[:, 2].size == 4


@pytest.mark.parametrize(("old", "new", "field", "match"), [
    ("theta_i_deg: [0, 30, 45, 70]", "theta_i_deg: [0, 30, 45, 90]",
     "phases[2].acquire.grid.theta_i_deg[3]", "must be in"),
    ("theta_i_deg: [0, 30, 45, 70]", "theta_i_deg: [0, -1, 45, 70]",
     "phases[2].acquire.grid.theta_i_deg[1]", "must be in"),
    ("stop: 70", "stop: 95", "phases[2].acquire.grid.theta_s_deg.stop", "must be in"),
    ("step: 10}", "step: 0}", "phases[2].acquire.grid.theta_s_deg.step", "> 0"),
    ("start: 0, stop: 70", "start: 60, stop: 50", "phases[2].acquire.grid.theta_s_deg.stop",
     "below start"),
    ("[45, 0, 20, 180]", "[45, 0, 91, 180]", "phases[3].acquire.fields[1][2]", "must be in"),
    ("[45, 0, 20, 180]", "[45, 0, 20]", "phases[3].acquire.fields[1]", "4 numbers"),
    ("samples: 5", "samples: 0", "phases[2].acquire.samples", "out of range"),
    ("samples: 5", "samples: 2.5", "phases[2].acquire.samples", "integer"),
    ("samples: 5", "sampels: 5", "phases[2].acquire.sampels", "did you mean 'samples'"),
    ("range_a: auto", "range_a: automatic", "phases[2].acquire.range_a", "did you mean 'auto'"),
    ("range_a: auto", "range_a: -1e-6", "phases[2].acquire.range_a", "out of range"),
    ("- characterise:", "- characterize:", "phases[0].characterize",
     "did you mean 'characterise'"),
    ("tolerance_arcsec: 20", "tolerance_arcsec: twenty", "phases[1].calibrate.tolerance_arcsec",
     "expected a number"),
    ("      max_iterations: 3\n", "      max_iterations: 3\n      fields: [[0, 0, 30, 180]]\n",
     "phases[1].calibrate", "not both"),
    ("{id: SPL-001, ", "{", "sample", "missing required key 'id'"),
    ("operator: technician", "operator: [a]", "operator", "expected a string"),
])
def test_located_errors(tmp_path: Path, old: str, new: str, field: str, match: str) -> None:
    p = _seq(tmp_path, old, new)
    with pytest.raises(ConfigurationError, match=match) as exc:
        load_sequence(p)
    err = exc.value
    assert err.file == str(p) and err.field == field and err.line is not None
    assert str(p) in str(err) and field in str(err)


def test_error_line_points_at_the_item(tmp_path: Path) -> None:
    p = _seq(tmp_path, "grid: {theta_i_deg: [0, 45, 70], phi_i_deg: [0], theta_s_deg: [30, 60], "
             "phi_s_deg: [180]}", "grid:\n        theta_i_deg:\n          - 0\n          - 95\n"
             "        theta_s_deg: [30]")
    with pytest.raises(ConfigurationError) as exc:
        load_sequence(p)
    assert p.read_text().splitlines()[exc.value.line - 1].strip() == "- 95"
    assert exc.value.value == 95


def test_too_many_fields(tmp_path: Path) -> None:
    p = _seq(tmp_path, "theta_i_deg: [0, 30, 45, 70]",
             "theta_i_deg: {start: 0, stop: 80, step: 0.1}")
    p.write_text(p.read_text().replace("step: 10},", "step: 0.01},"))  # 801 × 7001 fields
    with pytest.raises(ConfigurationError, match="more than") as exc:
        load_sequence(p)
    assert exc.value.field == "phases[2].acquire.grid"


def test_schema_table_documents_every_validated_key() -> None:
    rows = {f.path: f for f in schema_fields()}
    assert rows["geometry.detector.radius_m"].unit == "m"
    assert rows["geometry.detector.radius_m"].required
    assert rows["phases[].acquire.samples"].default == 5
    assert rows["phases[].acquire.grid.theta_s_deg"].unit == "deg"
    text = schema_text()
    assert "# bench file" in text and "# sequence file" in text
    # every leaf used by the fixtures appears in the table
    s = load_sequence(FIX / "sequence.yaml")
    for p in s.phases:
        for key in p.params:
            assert f"phases[].{p.kind}.{key}" in rows
    assert math.isfinite(rows["optics.omega_det_sr"].default or 0.0)


PHASE_ORDER_CASES = [
    ("  - acquire:\n      fields: [[0, 0, 30, 180]]\n      calibration: none\n",
     "phases[0].acquire", "acquire needs an earlier characterise phase"),
    ("  - characterise: {}\n  - acquire:\n      fields: [[0, 0, 30, 180]]\n",
     "phases[1].acquire.calibration", "`this` names the calibrate phase of this run"),
    ("  - calibrate:\n      fields: [[0, 0, 30, 180]]\n",
     "phases[0].calibrate", "calibrate needs an earlier characterise phase"),
    ("  - characterise: {}\n  - characterise: {}\n",
     "phases[1].characterise", "a second characterise phase would reuse the first's result"),
    ("  - characterise: {}\n  - calibrate:\n      fields: [[0, 0, 30, 180]]\n"
     "  - calibrate:\n      fields: [[0, 0, 45, 180]]\n",
     "phases[2].calibrate", "a second calibrate phase"),
    ("  - characterise:\n      betas_deg: [10, 10, 40]\n",
     "phases[0].characterise.betas_deg", "strictly increasing"),
]


@pytest.mark.parametrize(("phases", "field", "message"), PHASE_ORDER_CASES)
def test_what_a_phase_needs_is_checked_when_the_file_loads(tmp_path: Path, phases: str,
                                                           field: str, message: str) -> None:
    path = tmp_path / "seq.yaml"
    path.write_text(f"name: order\nsample: {{id: S-1}}\nphases:\n{phases}")
    with pytest.raises(ConfigurationError) as info:
        load_sequence(path)
    text = str(info.value)
    assert str(path) in text and field in text and message in text


def test_an_acquire_with_another_runs_calibration_needs_no_characterise(tmp_path: Path) -> None:
    path = tmp_path / "seq.yaml"
    path.write_text("name: reuse\nsample: {id: S-1}\nphases:\n  - acquire:\n"
                    "      fields: [[0, 0, 30, 180]]\n      calibration: ../cal\n")
    assert load_sequence(path).phases[0].params["calibration"].endswith("cal")


_AUTO = """name: auto
sample: {id: X}
phases:
  - characterise: {}
  - calibrate: {fields: auto, count: COUNT}
  - acquire:
      grid: {theta_i_deg: [0, 20, 40, 60, 70], theta_s_deg: {start: 15, stop: 80, step: 5},
             phi_s_deg: [90, 120, 150, 180]}
"""


def test_calibration_fields_auto_cover_the_acquisition_grid(tmp_path: Path) -> None:
    """``fields: auto`` picks ``count`` of the next acquire's fields by farthest-point sampling:
    distinct acquisition fields, deterministic, and more of them cover the grid more tightly."""
    radius = []
    for count in (6, 24, 48):
        p = tmp_path / f"auto{count}.yaml"
        p.write_text(_AUTO.replace("COUNT", str(count)), encoding="utf-8")
        seq = load_sequence(p)
        cal, acq = seq.phase("calibrate"), seq.phase("acquire")
        assert cal.fields is not None and len(cal.fields) == count
        rows = {tuple(np.round(r, 12)) for r in acq.fields}
        assert all(tuple(np.round(r, 12)) in rows for r in cal.fields)
        assert len({tuple(np.round(r, 12)) for r in cal.fields}) == count
        assert cal.params["placed_on"] == "acquire"
        radius.append(cal.params["placement_radius"])
        again = load_sequence(p).phase("calibrate").fields
        assert np.array_equal(again, cal.fields)
    assert radius[0] > radius[1] > radius[2] > 0


def test_calibration_fields_auto_need_an_acquire_after(tmp_path: Path) -> None:
    p = tmp_path / "s.yaml"
    p.write_text("name: x\nsample: {id: X}\nphases:\n  - characterise: {}\n"
                 "  - calibrate: {fields: auto, count: 4}\n", encoding="utf-8")
    with pytest.raises(ConfigurationError, match="none after this calibrate") as e:
        load_sequence(p)
    assert e.value.field == "phases[1].calibrate.fields"
