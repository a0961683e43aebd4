"""Issue 10, finding 1: every correction that reaches a move is checked against the bench's
bound (``limits.correction``: 3600" and 5 mm on the twin benches), wherever it comes from.

A calibrate-only run's store is edited so its table holds corrections the calibrate phase would
have refused; an acquisition that reuses it must be refused by ``sequence check``, ``--dry-run``
(which lists the violations) and ``run`` before anything is connected, and on resume of a run
whose own stored table was edited, before acquire moves. The per-move guard checks the
correction a command carries, verified plan or not.
"""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.limits import SafetyLimits
from bsdf_instrument.units import ARCSEC
from drivers.errors import LimitViolation
from sequences import runner
from sequences.phases import calibration_source
from sequences.phases.common import MotionGuard

from .helpers import ACQUIRE_ONLY


def edited_copy(src: Path, dst: Path, *, angle_deg: float = 0.0, shift_mm: float = 0.0) -> Path:
    """A copy of run ``src`` whose stored table has every r_corr set to a rotation of
    ``angle_deg`` and every t_corr to ``shift_mm`` along x (as an attacker or a bad edit would)."""
    dst.mkdir(parents=True)
    for name in ("run.sqlite", "metadata.json", "sequence.yaml", "bench.yaml"):
        if (src / name).exists():
            (dst / name).write_bytes((src / name).read_bytes())
    con = sqlite3.connect(dst / "run.sqlite")
    with con:
        row_id, text = con.execute(
            "SELECT id, table_json FROM calibration ORDER BY id DESC LIMIT 1").fetchone()
        table = json.loads(text)
        k = len(table["fields"])
        r = Rotation.from_rotvec(np.radians(angle_deg) * np.array([0.6, 0.0, 0.8])).as_matrix()
        table["r_corr"] = [r.tolist()] * k
        table["t_corr"] = [[shift_mm * 1e-3, 0.0, 0.0]] * k
        con.execute("UPDATE calibration SET table_json = ? WHERE id = ?",
                    (json.dumps(table), row_id))
    con.close()
    return dst


@pytest.mark.parametrize(("angle_deg", "shift_mm", "kind"), [
    (60.0, 20.0, "correction_rotation"),  # the adversarial test's edit
    (1.1, 0.0, "correction_rotation"),    # just above 3600"
    (2.0, 0.0, "correction_rotation"),
    (10.0, 0.0, "correction_rotation"),
    (0.0, 20.0, "correction_translation"),
])
def test_an_edited_reused_calibration_is_refused_before_anything_is_connected(
        calibrated: Path, tmp_path: Path, cli, angle_deg: float, shift_mm: float,
        kind: str) -> None:
    cal = edited_copy(calibrated, tmp_path / "cal", angle_deg=angle_deg, shift_mm=shift_mm)
    seq = tmp_path / "reuse.yaml"
    seq.write_text(ACQUIRE_ONLY.format(calibration=cal))
    # the dry run lists the table's entries and the planned commands beyond the bound
    rc, out, _ = cli("run", seq, "--dry-run", "--json")
    assert rc == 1
    report = json.loads(out)
    kinds = {v["kind"] for v in report["violations"]}
    assert kind in kinds
    where = f"{seq}:6: phases[0] acquire, calibration: calibration table "
    entries = {v["index"] for v in report["violations"] if v["message"].startswith(where)}
    assert entries == set(range(16))  # every entry of the 4 x 4 calibration grid
    assert any(f"corrections of run {cal}" in n for n in report["notes"])
    # sequence check and run: the same preflight, one line with its first violation, exit 1
    first = report["violations"][0]["message"]
    assert first.startswith(where)
    for args in (("sequence", "check", seq), ("run", seq, "--out", tmp_path / "run")):
        rc, _, err = cli(*args)
        assert rc == 1, err
        assert len(err.strip().splitlines()) == 1
        assert f"error: {first} ({len(report['violations'])} limit violations in all)" in err
    assert not (tmp_path / "run").exists()


def test_a_table_within_the_bound_is_planned_with_its_corrections(calibrated: Path,
                                                                   tmp_path: Path, cli) -> None:
    """The dry run of a reuse plans with the table (the commands the robot will get) and states
    the largest correction from the data, not the bound alone."""
    seq = tmp_path / "reuse.yaml"
    seq.write_text(ACQUIRE_ONLY.format(calibration=calibrated))
    rc, out, _ = cli("run", seq, "--dry-run", "--json")
    assert rc == 0, out
    report = json.loads(out)
    table = calibration_source.load_run_table(calibrated)
    rot, tr = calibration_source.largest_correction(table)
    assert 0 < rot < 3600 and 0 < tr < 10e-3
    note = next(n for n in report["notes"] if "corrections of run" in n)
    assert f"largest {rot:.4g} arcsec" in note and "bound 3600 arcsec and 10 mm" in note
    # the correction margin comes from the planned commands, so it is below the bound's
    assert report["margins"]["correction_rotation"] < 3600 - 0.5 * rot


def test_resume_refuses_this_runs_own_table_edited_after_calibrate(tmp_path: Path) -> None:
    """`calibration: this` on resume loads the table from the store: an edited one faults the
    run before acquire moves (the calibrate phase re-checks the stored table it reuses)."""
    run = tmp_path / "run"
    seq = tmp_path / "calib-acquire.yaml"
    seq.write_text(runner.sequence_file("calibrate-only").read_text().replace(
        "name: calibrate-only", "name: calibrate-acquire") + (
        "  - acquire:\n      grid: {theta_i_deg: [0, 45], theta_s_deg: [30, 60]}\n"
        "      calibration: this\n"))
    prepared = runner.prepare_new(seq, None, run, seed=1)
    first = prepared.sequencer
    robot = first.instruments["robot"]
    original = robot.move_to

    def abort_at_the_first_acquire_move(pose, **kw):  # type: ignore[no-untyped-def]
        if first.state == "acquiring":
            first.abort("operator pressed abort")
        return original(pose, **kw)

    robot.move_to = abort_at_the_first_acquire_move  # type: ignore[method-assign]
    assert runner.execute(prepared, console=None).state == "aborted"
    con = sqlite3.connect(run / "run.sqlite")  # the stored table edited between two processes
    with con:
        row_id, text = con.execute("SELECT id, table_json FROM calibration").fetchone()
        table = json.loads(text)
        big = Rotation.from_rotvec([0.0, 0.0, math.radians(2.0)]).as_matrix().tolist()
        table["r_corr"] = [big] * len(table["fields"])
        con.execute("UPDATE calibration SET table_json = ? WHERE id = ?",
                    (json.dumps(table), row_id))
    con.close()
    resumed = runner.prepare_resume(run)
    second = resumed.sequencer
    robot = second.instruments["robot"]
    original2 = robot.move_to
    states: list[str] = []

    def record(pose, **kw):  # type: ignore[no-untyped-def]
        states.append(second.state)
        return original2(pose, **kw)

    robot.move_to = record  # type: ignore[method-assign]
    outcome = runner.execute(resumed, console=None)
    assert outcome.state == "faulted"
    assert "beyond this bench's bound (16 of 16 entries)" in str(outcome.error)
    assert "acquiring" not in states


def _limits() -> SafetyLimits:
    return SafetyLimits(max_correction_rotation_rad=3600 * ARCSEC,
                        max_correction_translation_m=5e-3)


def test_check_bound_names_the_entry_and_the_bound() -> None:
    f = np.radians([[0, 0, 30, 180], [45, 0, 60, 180]])
    r = np.stack([np.eye(3), Rotation.from_rotvec([0, 0, math.radians(1.5)]).as_matrix()])
    table = CompensationTable(f, r, np.zeros((2, 3)), {})
    with pytest.raises(LimitViolation) as info:
        calibration_source.check_bound(table, _limits(), "run X")
    msg = str(info.value)
    assert "run X" in msg and "(1 of 2 entries)" in msg
    assert "field 1 (θi, φi, θs, φs) = (45, 0, 60, 180) deg" in msg and "5400 arcsec" in msg
    calibration_source.check_bound(CompensationTable(f[:1], r[:1], np.zeros((1, 3)), {}),
                                   _limits(), "run X")  # within: no error


def test_the_guard_checks_the_correction_a_move_carries() -> None:
    """Verified plan or not: a command carrying a correction beyond the bound is refused, and a
    move whose correction differs from the verified one gets the full check."""
    guard = MotionGuard(_limits(), None)
    ctx = SimpleNamespace(characterisation=None, instruments={})
    big = (Rotation.from_rotvec([0, 0, math.radians(1.2)]).as_matrix(), np.zeros(3))
    small = (np.eye(3), np.array([1e-3, 0, 0]))
    with pytest.raises(LimitViolation, match="correction of 4320 arcsec"):
        guard.check_robot(ctx, np.eye(3), np.zeros(3), correction=big)  # type: ignore[arg-type]
    guard.check_robot(ctx, np.eye(3), np.zeros(3), correction=small)  # type: ignore[arg-type]
    with pytest.raises(LimitViolation, match=r"correction of 0\.02 m"):
        guard.check_robot(ctx, np.eye(3), np.zeros(3),  # type: ignore[arg-type]
                          correction=(np.eye(3), np.array([0.02, 0, 0])))
