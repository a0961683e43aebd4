"""CSV export: one row per point in degrees; output path rules."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.exports import CSV_COLUMNS, export_csv
from drivers.errors import ConfigurationError

from .conftest import fill


def test_rows_in_degrees(new_store) -> None:  # type: ignore[no-untyped-def]
    store = new_store()
    n = fill(store, lambda ti, ts, ph: 0.1 + 0 * ts, [0, 45], np.array([10.0, 20.0]),
             np.array([180.0]), truth=False)
    path = export_csv(store)
    assert path == store.exports_dir / "acquire.csv"
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == n == 4
    assert tuple(rows[0]) == CSV_COLUMNS
    r = rows[3]
    assert float(r["theta_i_deg"]) == pytest.approx(45) and float(r["theta_s_deg"]) == 20
    assert float(r["phi_s_deg"]) == pytest.approx(180)
    assert float(r["bsdf_sr-1"]) == pytest.approx(0.1)
    assert float(r["bsdf_std_sr-1"]) == pytest.approx(0.001)
    assert float(r["beta_deg"]) == pytest.approx(math.degrees(0.5))
    assert float(r["control_error_estimated_arcsec"]) == \
        pytest.approx(3e-6 / math.radians(1 / 3600))
    assert r["true_bsdf_sr-1"] == ""  # no truth on a real bench
    assert float(r["s_src_A"]) == 1e-6


def test_output_paths(new_store, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    store = new_store()
    fill(store, lambda ti, ts, ph: 0.1 + 0 * ts, [0], np.array([10.0]), np.array([180.0]))
    # anywhere the caller asks, when not writing inside the run folder
    outside = tmp_path / "elsewhere" / "p.csv"
    assert export_csv(store, outside) == outside and outside.is_file()
    # inside the run folder: relative and confined
    assert export_csv(store, "exports/x/p.csv", within_run=True) == \
        store.run_dir / "exports/x/p.csv"
    for bad in ("../p.csv", str(outside), "exports/../../p.csv"):
        with pytest.raises(ConfigurationError, match="run folder"):
            export_csv(store, bad, within_run=True)
