"""A resume measures the run that was started, or refuses (issue 10, finding 4).

The run folder's copies of the bench and sequence files, the calibration another run lent and the
points already stored are checked against the run's record before anything is connected; an edit
is refused naming the run folder, the file and the field that changed. The run lock is held on
the run folder itself, so deleting ``.lock`` does not let a second process in.

Runs are real sequencer runs on the twin (ManualClock: no waiting); a "kill" is an exception
that is not an Exception, raised when the n-th point is about to be stored.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bsdf_instrument.store import LOCK_FILE, RunLock, RunStore
from drivers.errors import ConfigurationError
from sequences import runner

REPO = Path(__file__).resolve().parents[2]

SEQUENCE = """\
name: verify
sample: {id: VERIFY-001}
phases:
  - characterise: {}
  - acquire:
      grid: {theta_i_deg: [0, 40], phi_i_deg: [0], theta_s_deg: [25, 45, 60, 75],
             phi_s_deg: [180]}
      samples: 2
      order: file
      calibration: none
      reference: {samples: 2}
      dark: {samples: 2}
"""
N_FIELDS = 8
KILLED_AFTER = 3

CALIBRATE = """\
name: cal
sample: {id: CAL-001}
phases:
  - characterise: {}
  - calibrate:
      fields: [[0, 0, 30, 180], [40, 0, 45, 180]]
      max_iterations: 1
"""
REUSE = """\
name: reuse
sample: {id: REUSE-001}
phases:
  - acquire:
      grid: {theta_i_deg: [0, 40], phi_i_deg: [0], theta_s_deg: [25, 45, 60, 75],
             phi_s_deg: [180]}
      samples: 2
      order: file
      calibration: CAL
      reference: {samples: 2}
      dark: {samples: 2}
"""


class _Killed(BaseException):
    """Stands for SIGKILL: neither safing nor a status update happens."""


def _killed_run(tmp_path: Path, text: str = SEQUENCE, after: int = KILLED_AFTER) -> Path:
    seq = tmp_path / "seq.yaml"
    seq.write_text(text)
    run_dir = tmp_path / "run"
    prepared = runner.prepare_new(seq, out=run_dir, seed=3)
    add, count = prepared.store.add_point, [0]

    def add_then_die(rec: Any) -> bool:
        if count[0] == after:
            raise _Killed
        count[0] += 1
        return add(rec)

    prepared.store.add_point = add_then_die  # type: ignore[method-assign]
    with pytest.raises(_Killed):
        runner.execute(prepared, console=None)
    prepared.store.close()
    return run_dir


def _stored(run_dir: Path) -> list[tuple[int, float]]:
    con = sqlite3.connect(run_dir / "run.sqlite")
    try:
        rows = con.execute("SELECT field_index, theta_s FROM points ORDER BY rowid").fetchall()
    finally:
        con.close()
    return [(int(i), float(t)) for i, t in rows]


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def _refusal(run_dir: Path) -> ConfigurationError:
    with pytest.raises(ConfigurationError) as info:
        runner.prepare_resume(run_dir)
    return info.value


def _finish(run_dir: Path) -> None:
    prepared = runner.prepare_resume(run_dir)
    assert runner.execute(prepared, console=None).state == "finished"


# --- the sequence ---------------------------------------------------------------------------
def test_a_reordered_grid_is_refused_naming_the_field_and_nothing_is_stored(
        tmp_path: Path) -> None:
    run_dir = _killed_run(tmp_path)
    before = _stored(run_dir)
    _edit(run_dir / "sequence.yaml", "[25, 45, 60, 75]", "[45, 25, 75, 60]")
    err = _refusal(run_dir)
    text = str(err)
    assert "sequence.yaml" in text and str(run_dir) in text
    assert err.field == "phases[1].acquire.grid.theta_s_deg", text
    assert "recorded [25.0, 45.0, 60.0, 75.0], now [45.0, 25.0, 75.0, 60.0]" in text
    assert _stored(run_dir) == before
    with RunStore.open(run_dir) as store:
        assert store.status == "running"
    # restored as it was, the run resumes and measures every field once
    _edit(run_dir / "sequence.yaml", "[45, 25, 75, 60]", "[25, 45, 60, 75]")
    _finish(run_dir)
    assert sorted(i for i, _ in _stored(run_dir)) == list(range(N_FIELDS))


def test_a_shrunk_grid_is_refused_by_the_cli_in_one_line(tmp_path: Path, capsys: Any) -> None:
    from bsdf_instrument.cli.main import main

    run_dir = _killed_run(tmp_path)
    _edit(run_dir / "sequence.yaml", "theta_i_deg: [0, 40]", "theta_i_deg: [0]")
    capsys.readouterr()
    rc = main(["resume", str(run_dir), "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 2, out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "phases[1].acquire.grid.theta_i_deg" in lines[0] and "sequence.yaml" in lines[0]
    assert len(_stored(run_dir)) == KILLED_AFTER


def test_an_edit_that_changes_nothing_resumes(tmp_path: Path) -> None:
    """Comments and layout are not the run: the parsed content is compared, not the bytes."""
    run_dir = _killed_run(tmp_path)
    _edit(run_dir / "sequence.yaml", "samples: 2\n      order",
          "samples: 2   # two readings\n      order")
    _finish(run_dir)
    pts = _stored(run_dir)
    assert sorted(i for i, _ in pts) == list(range(N_FIELDS))


def test_a_run_without_the_recorded_copy_is_refused_on_the_hash(tmp_path: Path) -> None:
    """Runs made before the copy was recorded: the hash still refuses, and says why it cannot
    name the field."""
    run_dir = _killed_run(tmp_path)
    con = sqlite3.connect(run_dir / "run.sqlite")
    with con:
        con.execute("DELETE FROM meta WHERE key='sequence_content'")
    con.close()
    _edit(run_dir / "sequence.yaml", "[25, 45, 60, 75]", "[45, 25, 75, 60]")
    text = str(_refusal(run_dir))
    assert "sequence.yaml" in text and "config hash" in text and "predates" in text


# --- the bench ------------------------------------------------------------------------------
def test_an_edited_bench_copy_is_refused_naming_the_field(tmp_path: Path) -> None:
    run_dir = _killed_run(tmp_path)
    _edit(run_dir / "bench.yaml", "max_rotation_arcsec: 3600", "max_rotation_arcsec: 7200")
    err = _refusal(run_dir)
    assert "bench.yaml" in str(err) and str(run_dir) in str(err)
    assert err.field == "limits.correction.max_rotation_arcsec", str(err)
    assert "3600" in str(err) and "7200" in str(err)


def test_an_edited_file_the_bench_extends_is_refused_naming_it(tmp_path: Path) -> None:
    """The run folder copies the bench file given, not the files it extends."""
    from sim.resources import bench_path

    benches = tmp_path / "benches"
    benches.mkdir()
    base = benches / "base.yaml"
    base.write_text(Path(bench_path("csl-config1")).read_text(encoding="utf-8"))
    (benches / "child.yaml").write_text("extends: base.yaml\nname: child-bench\n")
    seq = tmp_path / "seq.yaml"
    seq.write_text(SEQUENCE)
    prepared = runner.prepare_new(seq, benches / "child.yaml", tmp_path / "run", seed=3)
    prepared.store.close()
    prepared.lock.release()
    _edit(base, "max_rotation_arcsec: 3600", "max_rotation_arcsec: 7200")
    err = _refusal(tmp_path / "run")
    assert err.field == "limits.correction.max_rotation_arcsec"
    assert err.file == str(base) and err.line is not None, str(err)
    assert f"the run {tmp_path / 'run'} (whose bench.yaml extends this file)" in str(err)


def test_a_run_without_the_recorded_bench_names_the_field_from_the_resolved_copy(
        tmp_path: Path) -> None:
    """Runs made before ``meta.bench_content``: bench.resolved.json holds the merged bench."""
    run_dir = _killed_run(tmp_path)
    con = sqlite3.connect(run_dir / "run.sqlite")
    with con:
        con.execute("DELETE FROM meta WHERE key='bench_content'")
    con.close()
    _edit(run_dir / "bench.yaml", "max_rotation_arcsec: 3600", "max_rotation_arcsec: 7200")
    assert _refusal(run_dir).field == "limits.correction.max_rotation_arcsec"


# --- the points -----------------------------------------------------------------------------
@pytest.mark.parametrize("change", ["UPDATE points SET theta_s = theta_s + 0.01 "
                                    "WHERE field_index = 1",
                                    "UPDATE points SET field_index = 99 WHERE field_index = 2"],
                         ids=["other-angles", "no-such-field"])
def test_a_stored_point_that_is_not_its_field_is_refused(tmp_path: Path, change: str) -> None:
    """Points are matched to fields by their angles: a stored point whose angles are not those of
    the field it is stored under would stand for a field never measured."""
    run_dir = _killed_run(tmp_path)
    con = sqlite3.connect(run_dir / "run.sqlite")
    with con:
        con.execute(change)
    con.close()
    err = _refusal(run_dir)
    assert "acquire" in str(err) and "point" in str(err) and str(run_dir) in str(err), str(err)


def test_a_resumed_run_stores_every_field_under_its_own_angles(tmp_path: Path) -> None:
    run_dir = _killed_run(tmp_path)
    _finish(run_dir)
    with RunStore.open(run_dir) as store:
        pts = store.points("acquire")
    from bsdf_instrument.config import load_sequence

    fields = load_sequence(run_dir / "sequence.yaml").phase("acquire").fields
    got = np.array([[p.theta_i, p.phi_i, p.theta_s, p.phi_s] for p in pts])
    np.testing.assert_array_equal(got, fields[[p.field_index for p in pts]])


# --- a calibration lent by another run ------------------------------------------------------
@pytest.fixture(scope="module")
def calibration_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("cal")
    seq = base / "cal.yaml"
    seq.write_text(CALIBRATE)
    prepared = runner.prepare_new(seq, out=base / "cal1", seed=1)
    assert runner.execute(prepared, console=None).state == "finished"
    return base / "cal1"


def _lent(tmp_path: Path, calibration_run: Path) -> Path:
    import shutil

    cal = tmp_path / "cal1"
    shutil.copytree(calibration_run, cal)
    return cal


def _nudge_table(cal: Path) -> None:
    """Move one correction by 1 µm: well inside any bound, but not the table the run used."""
    con = sqlite3.connect(cal / "run.sqlite")
    with con:
        rid, text = con.execute("SELECT id, table_json FROM calibration ORDER BY id DESC "
                                "LIMIT 1").fetchone()
        table = json.loads(text)
        t = table["t_corr"]
        arr = t["__ndarray__"] if isinstance(t, dict) else t
        arr[0][0] += 1e-6
        con.execute("UPDATE calibration SET table_json=? WHERE id=?", (json.dumps(table), rid))
    con.close()


def test_an_edited_lent_calibration_is_refused_on_resume(tmp_path: Path,
                                                          calibration_run: Path) -> None:
    cal = _lent(tmp_path, calibration_run)
    run_dir = _killed_run(tmp_path, REUSE.replace("CAL", str(cal)))
    _nudge_table(cal)
    err = _refusal(run_dir)
    text = str(err)
    assert str(cal) in text and str(run_dir) in text and "calibration" in text
    assert err.field == "phases[0].acquire.calibration", text
    assert len(_stored(run_dir)) == KILLED_AFTER


def test_a_lent_calibration_edited_after_the_run_started_is_refused_at_use(
        tmp_path: Path, calibration_run: Path) -> None:
    """The table is recorded when the run is created (the checks use it); the acquire phase
    uses that table or none."""
    cal = _lent(tmp_path, calibration_run)
    seq = tmp_path / "seq.yaml"
    seq.write_text(REUSE.replace("CAL", str(cal)))
    prepared = runner.prepare_new(seq, out=tmp_path / "run", seed=3)
    _nudge_table(cal)
    outcome = runner.execute(prepared, console=None)
    assert outcome.state == "faulted"
    assert outcome.error is not None and str(cal) in outcome.error, outcome.error
    assert _stored(tmp_path / "run") == []


def test_a_relative_calibration_from_a_relative_sequence_path_resumes(
        tmp_path: Path, calibration_run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`bsdf-bench run seq.yaml` with `calibration: cal1`: the copy, read on resume from the
    original folder, means the same run (the recorded content names the folder absolutely)."""
    _lent(tmp_path, calibration_run)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    _killed_run(Path("sub"), REUSE.replace("CAL", "../cal1"))
    _finish(tmp_path / "sub" / "run")
    assert sorted(i for i, _ in _stored(tmp_path / "sub" / "run")) == list(range(N_FIELDS))


# --- the run lock ---------------------------------------------------------------------------
HOLD = ("import sys; from bsdf_instrument.store import RunLock; "
        "lock = RunLock(sys.argv[1]); print('locked', flush=True); sys.stdin.read()")


@pytest.mark.skipif(sys.platform == "win32", reason="flock is POSIX")
def test_deleting_the_lock_file_does_not_let_a_second_process_in(tmp_path: Path, warm) -> None:
    run_dir = _killed_run(tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)], cwd=REPO,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == b"locked"
        (run_dir / LOCK_FILE).unlink()
        other = warm.cli("resume", run_dir, "--quiet")  # a third process
        assert other.returncode == 2, other.stderr
        assert (f"another bsdf-bench process (pid {holder.pid}) is driving this run"
                in other.stderr), other.stderr
        with pytest.raises(ConfigurationError, match=f"pid {holder.pid}"):
            RunLock(run_dir)
    finally:
        holder.communicate(b"", timeout=60)
    assert len(_stored(run_dir)) == KILLED_AFTER
    RunLock(run_dir).release()  # free once the holder ended
    assert os.path.isdir(run_dir)
