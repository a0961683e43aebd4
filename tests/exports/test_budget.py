"""The per-point uncertainty budget on the twin: every stored point carries its components,
they combine to its u(BSDF), and 95 % ± 3 % of the points lie within 2σ of the twin's truth
(the observer's ``true_bsdf``), pooled over seeds; the CSV carries the components, every
export the ASTM E2387 block, the report one point's budget as a table."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import pytest
import yaml

from bsdf_instrument import e2387
from bsdf_instrument.exports import (
    BUDGET_CSV_COLUMNS,
    lbnl_xml_metadata,
    write_csv,
    write_zemax_export,
)
from bsdf_instrument.store import RunStore
from bsdf_instrument.uncertainty import ANGLE_LAMBERTIAN, ANGLE_MEASURED, KEYS
from sequences import runner

BENCH = Path(__file__).parents[2] / "sim" / "benches" / "csl-config1.yaml"
THETA_I = [20, 45]
THETA_S = list(range(0, 75, 5))
SEEDS = range(1, 7)


def _files(tmp: Path) -> tuple[Path, Path]:
    """A lobe sample (the profile's slope matters) and a sequence that calibrates the fields it
    acquires (the control error acquire states is then the calibrated one, without the
    neighbour term of fields far from every calibrated one)."""
    b = yaml.safe_load(BENCH.read_text(encoding="utf-8"))
    b["twin"]["sample"]["model"] = "lambertian_lobe"
    bench = tmp / "bench.yaml"
    bench.write_text(yaml.safe_dump(b), encoding="utf-8")
    d = yaml.safe_load(runner.sequence_file("demo").read_text(encoding="utf-8"))
    fields = [[ti, 0, ts, 180] for ti in THETA_I for ts in THETA_S]
    for ph in d["phases"]:
        if "calibrate" in ph:
            ph["calibrate"]["fields"] = fields
        if "acquire" in ph:
            ph["acquire"]["grid"] = {"theta_i_deg": THETA_I, "phi_i_deg": [0],
                                     "theta_s_deg": THETA_S, "phi_s_deg": [180]}
    seq = tmp / "seq.yaml"
    seq.write_text(yaml.safe_dump(d), encoding="utf-8")
    return bench, seq


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    tmp = tmp_path_factory.mktemp("budget")
    bench, seq = _files(tmp)
    out = []
    for seed in SEEDS:
        run = tmp / f"run{seed}"
        runner.execute(runner.prepare_new(seq, bench, run, seed=seed), console=io.StringIO())
        out.append(run)
    return out


def test_95_percent_of_points_within_2_sigma_of_the_truth(runs: list[Path]) -> None:
    within, n, models = 0, 0, set()
    for run in runs:
        with RunStore.open(run, read_only=True) as store:
            points = store.points()
        assert len(points) == len(THETA_I) * len(THETA_S)
        for p in points:
            b = p.budget
            assert b is not None and tuple(c.key for c in b.components) == KEYS
            assert b.u_c == pytest.approx(p.bsdf_std, rel=1e-12) and b.k == 2.0
            assert sum(b.shares().values()) == pytest.approx(1.0)
            models.add(b.angle_model)
            assert p.true_bsdf is not None
            within += abs(p.bsdf - p.true_bsdf) <= 2 * p.bsdf_std
            n += 1
    share = within / n
    print(f"within 2 sigma: {within}/{n} = {share:.1%}")
    assert abs(share - 0.95) <= 0.03
    assert models == {ANGLE_MEASURED, ANGLE_LAMBERTIAN}  # first point of a series: eq. 5


def test_csv_carries_the_components_and_every_export_the_e2387_block(runs: list[Path]
                                                                      ) -> None:
    with RunStore.open(runs[0], read_only=True) as store:
        points = store.points()
        written = write_csv(store, runs[0].parent / "p.csv")
        zemax = write_zemax_export(store, runs[0].parent / "p.bsdf")
        xml, block = lbnl_xml_metadata(store, points, b'<?xml version="1.0"?>\n<Root/>\n')
    rows = list(csv.DictReader(written.path.read_text(encoding="utf-8").splitlines()))
    assert set(BUDGET_CSV_COLUMNS) <= set(rows[0])
    for row, p in zip(rows, points, strict=True):
        parts = [float(row[f"u_{k}_sr-1"]) for k in KEYS]
        assert math.sqrt(sum(v * v for v in parts)) == pytest.approx(
            float(row["bsdf_std_sr-1"]), rel=1e-9)
        assert float(row["U_bsdf_sr-1"]) == pytest.approx(2 * p.bsdf_std)
    for w in (written, zemax):
        meta = json.loads(w.metadata.read_text(encoding="utf-8"))["e2387"]
        assert e2387.missing(meta) == []
        assert meta["source"]["wavelength_m"] == 633e-9
        assert meta["sample"]["id"] == "LAMBERTIAN-DEMO"
        assert meta["uncertainty"]["coverage_factor"] == 2.0
    assert "E2387 source.wavelength_m: 6.33e-07" in zemax.path.read_text(encoding="utf-8")
    assert e2387.missing(block) == []
    text = xml.decode("utf-8")
    assert text.startswith('<?xml version="1.0"?>\n<!--') and text.rstrip().endswith("<Root/>")
    assert "u_bsdf_sr-1" in text and text.count("\n20 0 ") == len(THETA_S)
    comment = text[text.index("<!--") + 4:text.index("-->")]
    assert "--" not in comment


def test_the_report_shows_one_points_budget(runs: list[Path], tmp_path: Path) -> None:
    from bsdf_instrument.report import write_report

    page = write_report(runs[0], out_dir=tmp_path)[-1].read_text(encoding="utf-8")
    assert "Uncertainty budget of one point" in page
    table = page[page.index("Uncertainty budget of one point"):]
    for head in ("component", "u(x)", "sensitivity", "contribution", "share"):
        assert f"<th>{head}" in table
    assert "signal noise" in table and "combined" in table and "k = 2" in table


def test_the_angle_convention_stated_is_eq_11s(runs: list[Path]) -> None:
    """The E2387 block says where φ is measured from, and that is where eq. 11 puts φ = 0 (it
    had said "φ from +X" while eq. 11 points φ = 0 along +Y)."""
    import numpy as np

    from bsdf_instrument.alignment import field_vectors

    with RunStore.open(runs[0], read_only=True) as store:
        written = write_csv(store, runs[0].parent / "angles.csv")
    angles = json.loads(written.metadata.read_text(encoding="utf-8"))["e2387"]["measurement"][
        "angles"]
    v0, v90 = field_vectors(np.radians(90.0), 0.0, np.radians(90.0), np.radians(90.0))
    assert np.allclose(v0, [0, 1, 0]) and np.allclose(v90, [-1, 0, 0])
    assert "φ from +Y towards −X" in angles
