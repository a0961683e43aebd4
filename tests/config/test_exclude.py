"""``exclude:`` regions of a grid (issue 14, sequences): retro-reflection and specular cones and
named ranges drop fields before planning; the preflight reports the count per region; bad
regions are refused at their line."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.config import load_sequence
from bsdf_instrument.config.sequence import commanded_fields_deg, expand_grid
from drivers.errors import ConfigurationError

DOC = Path(__file__).parents[2] / "bsdf_instrument" / "docs" / "files.md"
GRID = {"theta_i_deg": [0, 20, 40], "phi_i_deg": [0],
        "theta_s_deg": [0, 10, 20, 30, 40, 50, 60], "phi_s_deg": [0, 180]}
SEQ = """\
name: ex
sample: {{id: X}}
phases:
  - characterise: {{}}
  - acquire:
      grid: {{theta_i_deg: [0, 20, 40], theta_s_deg: {{start: 0, stop: 60, step: 10}},
             phi_s_deg: [0, 180]}}
      exclude:
{regions}
      calibration: none
"""


def _write(tmp_path: Path, *regions: str) -> Path:
    p = tmp_path / "ex.yaml"
    p.write_text(SEQ.format(regions="\n".join(f"        - {r}" for r in regions)))
    return p


def _unit(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    t, p = np.radians(theta), np.radians(phi)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def test_cones_drop_the_fields_near_retro_and_specular(tmp_path: Path) -> None:
    seq = load_sequence(_write(tmp_path, "retro: {half_angle_deg: 12, name: detector shadow}",
                               "specular: {half_angle_deg: 3}"))
    spec = seq.phase("acquire")
    every = expand_grid(GRID)
    retro = _angle(_unit(every[:, 2], every[:, 3]), _unit(every[:, 0], every[:, 1]))
    specular = _angle(_unit(every[:, 2], every[:, 3]), _unit(every[:, 0], every[:, 1] + 180))
    keep = (retro > 12 + 1e-6) & (specular > 3 + 1e-6)
    np.testing.assert_allclose(np.degrees(spec.fields), every[keep], atol=1e-12)
    assert spec.n_listed == len(every) == 42
    assert [(e.label, e.count) for e in spec.excluded] == [
        ("retro-reflection cone 12° (detector shadow)", int(np.sum(retro <= 12 + 1e-6))),
        ("specular cone 3°", int(np.sum((retro > 12 + 1e-6) & (specular <= 3 + 1e-6))))]


def test_a_range_holds_phi_modulo_360_and_both_ends(tmp_path: Path) -> None:
    seq = load_sequence(_write(tmp_path, "range: {name: cable, theta_s_deg: [20, 40], "
                               "phi_s_deg: [-10, 10]}"))
    kept = np.degrees(seq.phase("acquire").fields)
    every = expand_grid(GRID)
    dropped = (every[:, 2] >= 20) & (every[:, 2] <= 40) & (every[:, 3] == 0)
    np.testing.assert_allclose(kept, every[~dropped], atol=1e-12)
    wrap = load_sequence(_write(tmp_path, "range: {phi_s_deg: [170, 190]}"))
    assert np.all(np.degrees(wrap.phase("acquire").fields)[:, 3] == 0)  # 180 is in [170, 190]
    minus = load_sequence(_write(tmp_path, "range: {phi_s_deg: [-190, -170]}"))
    assert np.all(np.degrees(minus.phase("acquire").fields)[:, 3] == 0)  # so is 180 = -180


def test_the_export_numbers_the_fields_as_the_phase_does(tmp_path: Path) -> None:
    seq = load_sequence(_write(tmp_path, "retro: {half_angle_deg: 12}"))
    np.testing.assert_allclose(commanded_fields_deg(seq.data)["acquire"],
                               np.degrees(seq.phase("acquire").fields), atol=1e-12)


@pytest.mark.parametrize(("region", "where", "words"), [
    ("retro: {half_angle_deg: 0}", "exclude[0].retro.half_angle_deg", "0 deg is out of range"),
    ("retro: {}", "exclude[0].retro", "missing required key 'half_angle_deg'"),
    ("cone: {half_angle_deg: 5}", "exclude[0].cone", "unknown region 'cone'"),
    ("range: {name: cable}", "exclude[0].range", "needs at least one interval"),
    ("range: {phi_s_deg: [330, 30]}", "exclude[0].range.phi_s_deg",
     "the interval [330, 30] has its end below its start (an interval across 0 is written "
     "[-30, 30])"),
    ("range: {theta_s_deg: [50, 40]}", "exclude[0].range.theta_s_deg", "write [40, 50]"),
    ("range: {phi_s_deg: [0, 360]}", "exclude[0].range.phi_s_deg", "spans a whole turn"),
    ("range: {theta_s_deg: [0, 60]}", "exclude", "drop all 42 fields of this acquire phase "
     "(range θs 0..60° 42)"),
])
def test_bad_regions_are_refused_at_their_line(tmp_path: Path, region: str, where: str,
                                               words: str) -> None:
    path = _write(tmp_path, region)
    with pytest.raises(ConfigurationError) as exc:
        load_sequence(path)
    line = 8 if where == "exclude" else 9
    assert str(exc.value).startswith(f"{path}:{line}: phases[1].acquire.{where}: ")
    assert words in str(exc.value)


def test_exclude_with_auto_fields_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "auto.yaml"
    p.write_text("sample: {id: X}\nphases:\n  - characterise: {}\n  - calibrate:\n"
                 "      fields: auto\n      exclude:\n        - retro: {half_angle_deg: 5}\n"
                 "  - acquire:\n      grid: {theta_i_deg: [0, 30], theta_s_deg: [30, 60]}\n")
    with pytest.raises(ConfigurationError, match=r"auto.yaml:6: phases\[1\]\.calibrate\."
                                                 r"exclude: .*move the exclude"):
        load_sequence(p)


def test_check_and_dry_run_report_the_counts(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """The files.md example: without its exclude the preflight refuses α = 0 at field 0."""
    from bsdf_instrument.cli.main import main

    block = re.findall(r"```yaml\n(.*?)```", DOC.read_text(), flags=re.S)
    example = next(b for b in block if "exclude:" in b)
    p = tmp_path / "shadow.yaml"
    p.write_text(example)
    assert main(["sequence", "check", str(p)]) == 0
    counts = ("12 of 42 fields excluded: retro-reflection cone 12° (detector shadow) 10, "
              "specular cone 3° (specular peak) 2")
    assert f"  acquire, 30 fields ({counts})" in capsys.readouterr().out
    assert main(["run", str(p), "--dry-run"]) == 0
    assert f"note: {p}:8: phases[1] acquire: {counts}" in capsys.readouterr().out
    bare = tmp_path / "bare.yaml"
    bare.write_text(re.sub(r"      exclude:\n(        - .*\n)+", "", example))
    assert main(["sequence", "check", str(bare)]) == 1
    assert "field 0 (θi, φi, θs, φs) = (0, 0, 0, 0) deg: α = 0 deg" in capsys.readouterr().err


def test_a_run_measures_exactly_the_kept_fields(tmp_path: Path) -> None:
    import csv

    from bsdf_instrument.exports import export_csv
    from bsdf_instrument.store import RunStore
    from sequences import runner

    p = tmp_path / "run.yaml"
    p.write_text("sample: {id: X}\nphases:\n  - characterise: {}\n  - acquire:\n"
                 "      grid: {theta_i_deg: [0, 30], theta_s_deg: [0, 15, 30, 45],"
                 " phi_s_deg: [0, 180]}\n      exclude:\n"
                 "        - retro: {half_angle_deg: 12}\n        - specular: {half_angle_deg: 1}\n"
                 "      samples: 2\n      calibration: none\n      reference: {samples: 2}\n"
                 "      dark: {samples: 2}\n")
    kept = commanded_fields_deg(load_sequence(p).data)["acquire"]  # as written: 15, not 14.99...
    assert 0 < len(kept) < 16
    prepared = runner.prepare_new(p, out=tmp_path / "run", seed=3)
    assert runner.execute(prepared, console=None).state == "finished"
    with RunStore.open(tmp_path / "run", read_only=True) as store:
        rows = list(csv.DictReader(export_csv(store).open()))
    got = sorted((int(r["field_index"]), *(float(r[k]) for k in (
        "theta_i_deg", "phi_i_deg", "theta_s_deg", "phi_s_deg"))) for r in rows)
    assert got == [(i, *map(float, f)) for i, f in enumerate(kept)]
