"""A run killed with SIGKILL during acquisition is finished by `bsdf-bench resume`."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, read_log

from bsdf_instrument.store import RunStore

SEQUENCE = """\
name: kill-me
sample: {id: KILL-001}
phases:
  - characterise: {}
  - calibrate:
      fields: [[0, 0, 30, 180], [60, 0, 60, 180]]
      max_iterations: 1
  - acquire:
      grid: {theta_i_deg: [0, 20, 40, 60], theta_s_deg: {start: 15, stop: 75, step: 10}}
      samples: 3
"""
N_FIELDS = 4 * 7


def _points(db: Path) -> int:
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            return int(con.execute("SELECT COUNT(*) FROM points").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return 0


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_mid_acquisition_then_resume_measures_every_field_once(tmp_path: Path,
                                                                       cli) -> None:
    seq = tmp_path / "kill.yaml"
    seq.write_text(SEQUENCE)
    run_dir = tmp_path / "run"
    # 0.01 real s per simulated s: a point takes some 30 ms, the kill lands mid-acquisition
    cmd = [sys.executable, "-m", "bsdf_instrument.cli.main", "run", str(seq), "--out",
           str(run_dir), "--seed", "11", "--time-scale", "0.01", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    db = run_dir / "run.sqlite"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if db.exists() and _points(db) >= 5:
                break
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    before = _points(db)
    assert 5 <= before < N_FIELDS
    with RunStore.open(run_dir) as store:
        assert store.status == "running"  # nobody could mark it: it was killed
        done_before = store.done_indices("acquire")

    rc, out, err = cli("resume", run_dir, "--quiet", "--time-scale", "1e-6")
    assert rc == 0, out + err
    assert "finished" in out.splitlines()[0]
    with RunStore.open(run_dir) as store:
        assert store.status == "finished"
        points = store.points("acquire")
        assert store.metadata["seed"] == 11
    assert sorted(p.field_index for p in points) == list(range(N_FIELDS))

    lines = read_log(run_dir)
    resumed_at = next(i for i, d in enumerate(lines) if d["event"] == "run_resumed")
    after = lines[resumed_at:]
    events = [d["event"] for d in after]
    assert "characterisation_reused" in events and "calibration_reused" in events
    plan = next(d for d in after if d["event"] == "acquisition_plan")
    assert plan["done"] == len(done_before) and plan["todo"] == N_FIELDS - len(done_before)
    measured_after = [d["field"] for d in after if d["event"] == "point_stored"]
    assert sorted(measured_after) == sorted(set(range(N_FIELDS)) - done_before)
    measured_before = [d["field"] for d in lines[:resumed_at] if d["event"] == "point_stored"]
    assert set(measured_before) <= done_before
    # the rebuilt twin is the same bench: the resumed points are as right as the first ones
    for p in points:
        assert abs(p.bsdf / p.true_bsdf - 1) < 0.01
