"""A lent calibration whose table records a malformed characterisation (issue 10 review, gap 5)
is refused by the preflight, before anything is connected, with one line naming the run folder
and the sequence's ``phases.acquire.calibration`` — it was a raw ``KeyError: 'rotation'`` after
the motion had started."""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from .helpers import ACQUIRE_ONLY


def _drop_rotation(c: dict[str, Any]) -> object:
    del c["s1_in_s0"]["rotation"]
    return c


def _bad_origin(c: dict[str, Any]) -> object:
    c["tool"]["origin"] = "abc"
    return c


def _short_axis(c: dict[str, Any]) -> object:
    c["detector_axis_s0"] = [1.0, 0.0]
    return c


def _nan_incident(c: dict[str, Any]) -> object:
    c["incident_s0"] = [float("nan"), 0.0, 1.0]
    return c


EDITS: dict[str, Callable[[dict[str, Any]], object]] = {
    "no rotation": _drop_rotation, "origin not numbers": _bad_origin,
    "axis of 2 numbers": _short_axis, "nan": _nan_incident,
    "not a mapping": lambda c: 5, "absent": lambda c: None,
}


def _edited(src: Path, dst: Path, edit: Callable[[dict[str, Any]], object]) -> Path:
    shutil.copytree(src, dst)
    with contextlib.closing(sqlite3.connect(dst / "run.sqlite")) as con, con:
        row_id, text = con.execute(
            "SELECT id, table_json FROM calibration ORDER BY id DESC LIMIT 1").fetchone()
        table = json.loads(text)
        table["metadata"]["characterisation"] = edit(table["metadata"]["characterisation"])
        con.execute("UPDATE calibration SET table_json = ? WHERE id = ?",
                    (json.dumps(table), row_id))
    return dst


@pytest.mark.parametrize("edit", sorted(EDITS))
@pytest.mark.parametrize("command", ["run", "check"])
def test_a_malformed_lent_characterisation_is_refused_in_the_preflight(
        tmp_path: Path, calibrated: Path, cli, edit: str, command: str) -> None:
    cal = _edited(calibrated, tmp_path / "cal", EDITS[edit])
    seq = tmp_path / "reuse.yaml"
    seq.write_text(ACQUIRE_ONLY.format(calibration=cal), encoding="utf-8")
    out = tmp_path / "run"
    args = ("run", seq, "--out", out, "--quiet") if command == "run" else \
        ("sequence", "check", seq)
    rc, _out, err = cli(*args)
    assert "Traceback" not in err, err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert f"{seq}:6: phases[0].acquire.calibration:" in lines[0] and f"run {cal}" in lines[0]
    assert "characterisation" in lines[0]
    assert not out.exists()
