"""The sequencer's CLI: diagram, schema, check, report, export, and Ctrl-C."""

from __future__ import annotations

import io
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import DEMO, REPO, read_log

from bsdf_instrument.store import RunStore
from sequences.runner import interrupt_aborts


def test_sequence_diagram_is_mermaid(cli) -> None:
    rc, out, _ = cli("sequence", "diagram")
    assert rc == 0 and "stateDiagram-v2" in out and "safing --> aborted" in out


def test_sequence_schema_prints_the_file_fields(cli) -> None:
    from bsdf_instrument.config import schema_text

    rc, out, _ = cli("sequence", "schema")
    assert rc == 0 and out == schema_text()


def test_sequence_check_lists_the_phases(cli) -> None:
    rc, out, _ = cli("sequence", "check", "demo")
    assert rc == 0
    assert "acquire, 16 fields" in out and "calibrate, 6 fields" in out


def test_report_and_export_of_a_run(tmp_path: Path, cli) -> None:
    run_dir = tmp_path / "run"
    assert cli("run", DEMO, "--out", run_dir, "--quiet")[0] == 0
    rc, out, err = cli("report", run_dir)
    assert rc == 0, err
    pngs = [Path(line) for line in out.split() if line.endswith(".png")]
    assert pngs and all(p.is_file() and p.stat().st_size > 0 for p in pngs)
    rc, out, _ = cli("export", run_dir, "--format", "csv")
    csv_path = Path(out.strip())
    assert rc == 0 and len(csv_path.read_text().splitlines()) == 17
    rc, out, _ = cli("export", run_dir, "--format", "zemax", "--output", tmp_path / "x.bsdf")
    assert rc == 0 and (tmp_path / "x.bsdf").read_text().startswith("#")
    rc, _, err = cli("export", run_dir, "--phase", "acquire-9")
    assert rc == 2 and "acquire-9" in err


def test_resume_of_a_finished_run_is_refused(tmp_path: Path, cli) -> None:
    run_dir = tmp_path / "run"
    assert cli("run", DEMO, "--out", run_dir, "--quiet")[0] == 0
    rc, _, err = cli("resume", run_dir)
    assert rc == 2 and "already finished" in err
    rc, _, err = cli("run", DEMO, "--out", run_dir)
    # a finished run: not "resume it" (refused above) but what works (issue 14)
    assert rc == 2 and "already holds a finished run" in err and "bsdf-bench resume" not in err


class _FakeSeq:
    def __init__(self) -> None:
        self.aborts: list[str] = []

    def abort(self, reason: str = "") -> None:
        self.aborts.append(reason)


def test_first_ctrl_c_aborts_second_exits_at_once(capsys: pytest.CaptureFixture[str]) -> None:
    seq = _FakeSeq()
    exits: list[int] = []
    with interrupt_aborts(seq, exit_now=exits.append):  # type: ignore[arg-type]
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert seq.aborts == ["Ctrl-C"] and exits == []
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert exits == [130]
    assert "aborting the run through safing" in capsys.readouterr().err


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigterm_and_sighup_abort_through_safing_too() -> None:
    seq = _FakeSeq()
    exits: list[int] = []
    out = io.StringIO()
    with interrupt_aborts(seq, stream=out, exit_now=exits.append):  # type: ignore[arg-type]
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGHUP)
        time.sleep(0.01)
    assert seq.aborts == ["SIGTERM"] and exits == [128 + signal.SIGHUP]
    assert "interrupt (SIGTERM): aborting the run through safing" in out.getvalue()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # restored after the block


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_interrupt_during_acquisition_ends_aborted_through_safing(tmp_path: Path,
                                                                  sig: signal.Signals) -> None:
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "bsdf_instrument.cli.main", "run", str(DEMO), "--out",
           str(run_dir), "--time-scale", "0.01", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    db = run_dir / "run.sqlite"
    deadline = time.monotonic() + 60
    n = 0
    while time.monotonic() < deadline and proc.poll() is None and n < 2:
        if db.exists():
            try:
                con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
                n = con.execute("SELECT COUNT(*) FROM points").fetchone()[0]
                con.close()
            except sqlite3.Error:
                pass
        time.sleep(0.01)
    assert proc.poll() is None
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err.decode()
    assert b"aborted" in out and b"bsdf-bench resume" in out
    with RunStore.open(run_dir) as store:
        assert store.status == "aborted"
        assert 2 <= len(store.points("acquire")) < 16
    events = [d["event"] for d in read_log(run_dir)]
    assert "safing_started" in events and events.count("safed") == 4


def test_a_run_held_by_another_process_is_refused_by_resume(tmp_path: Path) -> None:
    """Two processes on one run would move the same instruments: while this process holds the
    run (prepared, as during a run), ``bsdf-bench resume`` of it exits 2 naming our pid."""
    from sequences.runner import prepare_new

    prepared = prepare_new(DEMO, None, tmp_path / "run", progress_stream=io.StringIO())
    try:
        other = subprocess.run([sys.executable, "-m", "bsdf_instrument.cli.main", "resume",
                                str(tmp_path / "run")], cwd=REPO, capture_output=True,
                               timeout=60)
    finally:
        prepared.store.close()
        prepared.lock.release()
    assert other.returncode == 2, other.stderr.decode()
    assert f"another bsdf-bench process (pid {os.getpid()}) is driving this run".encode() \
        in other.stderr
