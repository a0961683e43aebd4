"""A full disk (the store's COMMIT and the log's write fail with ENOSPC) mid-run: the instruments
are still safed, the run ends ``faulted`` with its outcome in the store, log.jsonl ends on a
whole line, and the run resumes to the end once there is space again.

Portable tests inject the failures (a store connection whose COMMIT reports SQLITE_FULL, a log
file whose writes raise ENOSPC after writing part of the line); the last test fills a real 500 KiB
tmpfs, where the platform lets us mount one."""

from __future__ import annotations

import errno
import json
import os
import sqlite3
from pathlib import Path
from typing import Any

import pytest

from bsdf_instrument.store import RunStore
from sequences import logs
from sequences.runner import execute, prepare_new, prepare_resume

from .helpers import db_points
from .mounts import remount, tmpfs
from .warm import Warm

DEMO_FIELDS = 16


class Disk:
    """Full once ``fill()`` is called. Freeing the run's space reserve (if it had one when the
    disk filled) makes room again, as deleting a file does on a real disk."""

    def __init__(self) -> None:
        self.filled = False
        self.reserve: Path | None = None

    def fill(self, run_dir: Path) -> None:
        self.filled = True
        reserve = run_dir / ".reserve"
        self.reserve = reserve if reserve.exists() else None

    def full(self) -> bool:
        return self.filled and (self.reserve is None or self.reserve.exists())


def _enospc() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class FullFile:
    """A log file on ``disk``: when full, a write stores part of its data, then raises ENOSPC."""

    def __init__(self, inner: Any, disk: Disk) -> None:
        self._inner, self._disk = inner, disk

    def write(self, data: Any) -> int:
        if self._disk.full():
            self._inner.write(data[: len(data) // 2])
            raise _enospc()
        return int(self._inner.write(data))

    def flush(self) -> None:
        if self._disk.full():
            raise _enospc()
        self._inner.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def __enter__(self) -> FullFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self._inner.close()


class FullConnection:
    """The store's connection on ``disk``: COMMIT fails with SQLITE_FULL (rolled back, as SQLite
    does) while it is full; the ``fill_at``-th point insert fills it."""

    def __init__(self, inner: sqlite3.Connection, disk: Disk, run_dir: Path,
                 fill_at: int | None) -> None:
        self._inner, self._disk, self._run_dir = inner, disk, run_dir
        self._fill_at, self._points = fill_at, 0

    def execute(self, sql: str, *args: Any) -> Any:
        if sql.startswith("INSERT OR IGNORE INTO points"):
            self._points += 1
            if self._points == self._fill_at:
                self._disk.fill(self._run_dir)
        if sql == "COMMIT" and self._disk.full():
            self._inner.execute("ROLLBACK")
            exc = sqlite3.OperationalError("database or disk is full")
            exc.sqlite_errorcode, exc.sqlite_errorname = 13, "SQLITE_FULL"
            raise exc
        return self._inner.execute(sql, *args)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def _spy_safing(prepared: Any, disk: Disk) -> dict[str, list[str]]:
    """Record the stop/safe calls each instrument gets after the disk filled."""
    calls: dict[str, list[str]] = {role: [] for role in prepared.sequencer.instruments}
    for role, inst in prepared.sequencer.instruments.items():
        for method in ("stop", "safe"):
            if method == "stop" and role not in ("robot", "stage"):
                continue
            original = getattr(inst, method)

            def spy(*a: Any, _orig: Any = original, _role: str = role, _m: str = method) -> Any:
                if disk.filled:
                    calls[_role].append(_m)
                return _orig(*a)

            setattr(inst, method, spy)
    return calls


def _log_lines_whole(run_dir: Path) -> list[dict[str, Any]]:
    text = (run_dir / "log.jsonl").read_text(encoding="utf-8")
    assert text.endswith("\n"), f"log.jsonl ends on a cut line: {text[-120:]!r}"
    return [json.loads(line) for line in text.splitlines()]


def _prepare(run_dir: Path, disk: Disk, monkeypatch: pytest.MonkeyPatch,
             fill_at: int | None) -> Any:
    real_open = logs.open_run_file
    monkeypatch.setattr(logs, "open_run_file",
                        lambda *a, **k: FullFile(real_open(*a, **k), disk))
    prepared = prepare_new("demo", None, run_dir, seed=5)
    prepared.store._conn = FullConnection(prepared.store._conn, disk, run_dir, fill_at)
    return prepared


def test_full_disk_mid_run_safes_records_the_outcome_and_resumes(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    disk = Disk()
    prepared = _prepare(run_dir, disk, monkeypatch, fill_at=6)
    calls = _spy_safing(prepared, disk)
    outcome = execute(prepared, console=None)  # --quiet: no console output of its own
    err = capsys.readouterr().err
    assert outcome.state == "faulted"
    assert "full" in str(outcome.error)
    assert disk.reserve is not None  # the run held space back when the disk filled
    for role, made in calls.items():  # every instrument safed after the disk filled
        assert "safe" in made, (role, made)
        if role in ("robot", "stage"):
            assert "stop" in made, (role, made)
    assert "Traceback" not in err
    assert "log.jsonl" in err and "No space left on device" in err, err
    _log_lines_whole(run_dir)
    with RunStore.open(run_dir) as store:  # the outcome reached the store (through the reserve)
        assert store.status == "faulted"
        ended = store.events("run_ended")[-1]
    assert ended["state"] == "faulted" and sorted(ended["safed"]) == sorted(calls)
    stored = db_points(run_dir)[0]
    assert stored == 5

    monkeypatch.undo()  # space again: resume measures the rest, nothing twice
    assert execute(prepare_resume(run_dir), console=None).state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)
    _log_lines_whole(run_dir)
    assert not (run_dir / ".reserve").exists()  # a finished run gives the space back


def test_store_full_for_good_still_safes_and_stays_resumable(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """No room at all, not even for the outcome: still safed, no exception, resumable."""
    run_dir = tmp_path / "run"
    disk = Disk()
    prepared = _prepare(run_dir, disk, monkeypatch, fill_at=3)
    (run_dir / ".reserve").unlink(missing_ok=True)  # nothing left to free
    calls = _spy_safing(prepared, disk)
    outcome = execute(prepared, console=None)
    assert outcome.state == "faulted"
    assert all("safe" in made for made in calls.values()), calls
    assert "Traceback" not in capsys.readouterr().err
    monkeypatch.undo()
    assert execute(prepare_resume(run_dir), console=None).state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)


def test_log_file_full_alone_the_run_goes_on_logging_to_stderr(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """The log's disk full but the store fine (another volume, a quota): the run finishes; the
    log's warnings and errors continue on stderr; log.jsonl keeps whole lines."""
    run_dir = tmp_path / "run"
    disk = Disk()
    prepared = _prepare(run_dir, disk, monkeypatch, fill_at=None)
    disk.filled = True  # from the first record on (no reserve: the store's writes are not ours)
    prepared.store._conn = prepared.store._conn._inner
    outcome = execute(prepared, console=None)
    err = capsys.readouterr().err
    assert outcome.state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)
    assert err.count("log.jsonl") == 1 and "stderr" in err, err  # one notice
    assert (run_dir / "log.jsonl").read_text() == ""  # nothing half-written


@pytest.mark.slow
def test_full_bsdf_on_a_500k_tmpfs(tmp_path: Path, warm: Warm) -> None:
    """The issue's reproduction: ``run full-bsdf --out M/run`` on a 500 KiB tmpfs, then resume
    after the tmpfs is grown (space freed)."""
    with tmpfs(tmp_path / "m", "500k") as mount:
        run_dir = mount / "run"
        done = warm.cli("run", "full-bsdf", "--out", run_dir, "--quiet")  # its own process
        assert done.returncode == 1, done.stderr[-3000:]
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        errors = [line for line in done.stdout.splitlines() if "error:" in line]
        assert len(errors) == 1 and "full" in errors[0], done.stdout  # one line says why
        assert "faulted" in done.stdout.splitlines()[0]
        _log_lines_whole(run_dir)
        with RunStore.open(run_dir) as store:
            assert store.status == "faulted"
            ended = store.events("run_ended")[-1]
        assert ended["state"] == "faulted"
        assert sorted(ended["safed"]) == ["radiometer", "robot", "stage", "tracker"]
        remount(mount, "size=50m")
        again = warm.cli("resume", run_dir, "--quiet")
        assert again.returncode == 0, again.stderr[-3000:]
        assert "280/280 points" in again.stdout
        assert db_points(run_dir) == (280, 280)
        _log_lines_whole(run_dir)


@pytest.mark.parametrize("size", ["60k", "120k", "300k"])
def test_a_disk_full_while_the_run_folder_is_created_leaves_nothing(tmp_path: Path,
                                                                    size: str, warm: Warm
                                                                    ) -> None:
    """Too little room for the run folder itself (the database's schema, the mark that it is in
    use, its files): one line, exit 2, no traceback, nothing left on the disk (review of issue
    10, gap 4: a raw ``database or disk is full`` traceback, and at 120k a renamed run folder
    without .lock or log.jsonl)."""
    with tmpfs(tmp_path / "m", size) as mount:
        done = warm.cli("run", "full-bsdf", "--out", mount / "run", "--quiet")
        assert "Traceback" not in done.stderr, done.stderr[-3000:]
        assert done.returncode == 2, done.stderr[-3000:]
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot create the run folder" in lines[0], done.stderr
        assert str(mount / "run") in lines[0]
        assert sorted(p.name for p in mount.iterdir()) == []
