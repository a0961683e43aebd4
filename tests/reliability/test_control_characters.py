"""Control characters and line separators in text fields (issue 10 review, gap 9): a single-line
field (ids, names, operator, orientation mark...) takes no C0/C1 control character and no
U+2028/U+2029/U+0085; ``description`` (documented multi-line) takes newlines and tabs only. Each
refusal is one line naming the file, line and field, exit 2, before any run folder exists. A
lone surrogate in a run's metadata.json makes export name that file and field (it was a codec
error)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

DEMO = Path(__file__).resolve().parents[2] / "sequences" / "demo.yaml"
ORIGINALS = {"sample.id": "id: LAMBERTIAN-DEMO", "operator": "operator: technician",
             "sample.description": 'description: "twin Lambertian diffuser, rho = 0.98"'}


def _sequence(tmp_path: Path, field: str, yaml_value: str) -> Path:
    src = DEMO.read_text(encoding="utf-8")
    key = field.split(".")[-1]
    assert ORIGINALS[field] in src
    seq = tmp_path / "seq.yaml"
    seq.write_text(src.replace(ORIGINALS[field], f"{key}: {yaml_value}"), encoding="utf-8")
    return seq


@pytest.mark.parametrize("field", ["sample.id", "operator", "sample.description"])
@pytest.mark.parametrize("yaml_value", ['"X\\0Y"', '"X\\x1b[2J"', '"X\\u2028Y"', '"X\\u0085Z"',
                                        '"X\\u2029Y"', '"X\\x7fY"', '"X\\rY"'])
def test_control_characters_are_refused_naming_the_field(tmp_path: Path, cli, field: str,
                                                         yaml_value: str) -> None:
    seq = _sequence(tmp_path, field, yaml_value)
    rc, _out, err = cli("run", seq, "--out", tmp_path / "run", "--quiet")
    assert "Traceback" not in err and rc == 2, err
    line, = err.strip().splitlines()
    assert f"{seq}:" in line and f"{field}:" in line and "U+" in line, line
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("yaml_value", ['"X\\nY"', '"X\\tY"'])
def test_newlines_and_tabs_are_refused_in_single_line_fields_only(tmp_path: Path, cli,
                                                                  yaml_value: str) -> None:
    seq = _sequence(tmp_path, "sample.id", yaml_value)
    rc, _out, err = cli("sequence", "check", seq)
    assert rc == 2 and "sample.id:" in err, err
    seq = _sequence(tmp_path, "sample.description", yaml_value)
    rc, _out, err = cli("sequence", "check", seq)
    assert rc == 0, err



@pytest.mark.parametrize("fmt", ["zemax", "csv"])
def test_a_lone_surrogate_in_metadata_json_names_the_file_and_field(
        tmp_path: Path, finished_run: Path, cli, fmt: str) -> None:
    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    meta_path = run / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["sample"]["id"] = "\ud800X"
    meta_path.write_text(json.dumps(meta))  # ensure_ascii: written as the escape \ud800
    rc, _out, err = cli("export", run, "--format", fmt)
    # both carry the metadata: Zemax in its comments, CSV in its .meta.json's E2387 block
    assert "Traceback" not in err and rc == 2, err
    line, = err.strip().splitlines()
    assert f"{meta_path}: sample.id:" in line and "not valid Unicode" in line, line
