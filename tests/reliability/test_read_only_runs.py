"""Run folders on read-only media, and a run store copied without its write-ahead log.

* export and report of a read-only run work when their output goes elsewhere (``--output``) and
  say "read-only" and what to do when it would go into the run folder;
* resume of a read-only run says "read-only" and what to do (no traceback);
* a run killed with its latest data in ``run.sqlite-wal``, copied without that file, is refused
  with a message naming the missing WAL (not "no such table: meta", not a silent partial export).

Read-only media are real where the platform allows: a tmpfs remounted ``ro`` (as root), or
``chmod a-w`` (as another user, where it does stop writes). A portable test simulates the
read-only folder (``os.access`` says it cannot be written) for resume."""

from __future__ import annotations

import csv
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from bsdf_instrument.store import RunStore
from sequences.runner import execute, prepare_new, prepare_resume

from .helpers import db_points
from .mounts import remount, tmpfs

DEMO_FIELDS = 16


def _finished_run(run_dir: Path) -> Path:
    assert execute(prepare_new("demo", None, run_dir, seed=3), console=None).state == "finished"
    return run_dir


def _chmod_tree(root: Path, writable: bool) -> None:
    for path in [root, *root.rglob("*")]:
        mode = path.stat().st_mode
        bits = stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH
        os.chmod(path, (mode | stat.S_IWUSR) if writable else (mode & ~bits))


class _ReadOnly:
    """Read-only media for the runs made in ``root``: a tmpfs remounted ``ro`` as root, else
    ``chmod a-w`` (which stops writes for any other user)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.mounted = os.geteuid() == 0

    def freeze(self) -> None:
        if self.mounted:
            remount(self.root, "ro")
        else:
            _chmod_tree(self.root, writable=False)

    def thaw(self) -> None:
        if not self.mounted:
            _chmod_tree(self.root, writable=True)


@pytest.fixture
def media(tmp_path: Path) -> Iterator[_ReadOnly]:
    if os.geteuid() == 0:
        with tmpfs(tmp_path / "media", "64m") as root:
            ro = _ReadOnly(root)
            yield ro
    else:
        root = tmp_path / "media"
        root.mkdir()
        ro = _ReadOnly(root)
        try:
            yield ro
        finally:
            ro.thaw()


def _rows(path: Path) -> int:
    with path.open(newline="") as f:
        return sum(1 for _ in csv.reader(f)) - 1


@pytest.mark.slow
def test_export_report_resume_of_read_only_runs(media: _ReadOnly, tmp_path: Path, cli,
        killed_run) -> None:
    done = _finished_run(media.root / "done")
    killed = media.root / "killed"
    stored = killed_run(killed)
    media.freeze()
    out = tmp_path / "out"
    out.mkdir()

    rc, _out, err = cli("export", done, "--output", out / "done.csv")
    assert rc == 0, err
    assert _rows(out / "done.csv") == DEMO_FIELDS
    rc, _out, err = cli("export", killed, "--output", out / "killed.csv", "--phase", "acquire")
    assert rc == 0, err  # the WAL is read in place
    assert _rows(out / "killed.csv") == stored

    rc, _out, err = cli("export", done)  # into RUN/exports: cannot
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "read-only" in err and "--output" in err, err

    rc, _out, err = cli("report", done)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "read-only" in err and "--output" in err, err
    rc, _out, err = cli("report", done, "--output", out / "plots")
    assert rc == 0, err
    assert (out / "plots" / "bsdf.png").stat().st_size > 0

    rc, _out, err = cli("resume", killed)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "read-only" in err and "copy" in err, err
    media.thaw()


def test_resume_of_a_read_only_folder_says_so(killed_run, tmp_path: Path, cli,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Portable: the folder reported not writable (EROFS/EACCES) by ``os.access``."""
    run_dir = tmp_path / "killed"
    killed_run(run_dir)
    real_access = os.access

    def access(path: object, mode: int, *a: object, **k: object) -> bool:
        if mode & os.W_OK and Path(str(path)).resolve().is_relative_to(run_dir.resolve()):
            return False
        return real_access(path, mode, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(os, "access", access)
    rc, _out, err = cli("resume", run_dir)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "read-only" in err and "copy" in err, err
    monkeypatch.undo()
    assert db_points(run_dir)[0] < DEMO_FIELDS  # nothing was measured


def _copy_without_wal(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("*-wal", "*-shm", ".lock"))


def test_a_store_copied_without_its_wal_says_so(killed_run, tmp_path: Path, cli) -> None:
    killed = tmp_path / "killed"
    killed_run(killed)
    copy = tmp_path / "copy"
    _copy_without_wal(killed, copy)
    for command in (("export", copy, "--output", tmp_path / "x.csv"), ("report", copy),
                    ("resume", copy)):
        rc, _out, err = cli(*command)
        assert rc == 2 and len(err.strip().splitlines()) == 1, (command, err)
        assert "run.sqlite-wal" in err and "missing" in err, (command, err)
    assert not (tmp_path / "x.csv").exists()


def test_a_cleanly_closed_store_needs_no_wal(tmp_path: Path, cli) -> None:
    done = _finished_run(tmp_path / "done")
    assert not (done / "run.sqlite-wal").exists()
    copy = tmp_path / "copy"
    _copy_without_wal(done, copy)
    rc, _out, err = cli("export", copy, "--output", tmp_path / "x.csv")
    assert rc == 0, err
    assert _rows(tmp_path / "x.csv") == DEMO_FIELDS


def test_a_reader_closing_a_killed_run_leaves_it_complete(killed_run, tmp_path: Path, cli) -> None:
    """A reader that is the killed run's last connection (SQLite then merges and deletes its
    WAL) must not make the run look like a copy that lost its WAL."""
    killed = tmp_path / "killed"
    stored = killed_run(killed)
    RunStore.open(killed).close()  # a reader, as `soak` or `status` would open it
    assert not (killed / "run.sqlite-wal").exists()  # merged into run.sqlite
    rc, _out, err = cli("export", killed, "--output", tmp_path / "x.csv")
    assert rc == 0, err
    assert _rows(tmp_path / "x.csv") == stored
    assert execute(prepare_resume(killed), console=None).state == "finished"

