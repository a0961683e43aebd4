"""A killed run whose write-ahead log an ordinary SQLite tool merged into run.sqlite (issue 10
review, gap 3): it is not a copy that lost its WAL, but run.sqlite alone cannot tell, so

* ``resume`` refuses it with one line that names the way out, ``resume --wal-merged RUN``;
* ``resume --wal-merged`` accepts it after ``PRAGMA integrity_check`` and after checking that
  the store holds the last point log.jsonl records as stored (logged, and recorded as the event
  ``wal_merged_accepted``), and finishes the run with every field once;
* a copy of run.sqlite without its WAL is still refused, with ``--wal-merged`` too (the store
  lacks points the copied log.jsonl records; without a log there is nothing to check against).
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
from pathlib import Path

import pytest

DEMO_FIELDS = 16


def _points(run_dir: Path) -> tuple[int, int]:
    """(rows, distinct fields) read as a tool reads them: a read-write connection, closed, so
    no empty -wal is left behind (a ``mode=ro`` reader would leave one, which looks like a
    WAL that is there)."""
    with contextlib.closing(sqlite3.connect(run_dir / "run.sqlite")) as conn:
        rows = conn.execute("SELECT COUNT(*), COUNT(DISTINCT field_index) FROM points "
                            "WHERE phase='acquire'").fetchone()
    return int(rows[0]), int(rows[1])


def _merge_with_a_tool(run_dir: Path) -> None:
    """What `sqlite3 RUN/run.sqlite 'select count(*) from points'` does: the last connection
    closes, SQLite checkpoints the WAL into run.sqlite and deletes it."""
    with contextlib.closing(sqlite3.connect(run_dir / "run.sqlite")) as conn:
        conn.execute("SELECT COUNT(*) FROM points").fetchone()
    assert not (run_dir / "run.sqlite-wal").exists()


def _one_line(rc: int, err: str) -> str:
    assert "Traceback" not in err, err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_a_wal_merged_by_a_tool_is_resumed_by_the_documented_route(tmp_path: Path, cli,
        killed_run) -> None:
    run = tmp_path / "killed"
    stored = killed_run(run)
    _merge_with_a_tool(run)
    assert _points(run)[0] == stored  # nothing lost: all of it is in run.sqlite now
    line = _one_line(*cli("resume", run, "--quiet")[::2])
    assert "run.sqlite-wal is missing" in line and f"bsdf-bench resume --wal-merged {run}" in line
    rc, _out, err = cli("resume", "--wal-merged", run, "--quiet")
    assert rc == 0, err
    assert _points(run) == (DEMO_FIELDS, DEMO_FIELDS)
    with contextlib.closing(sqlite3.connect(run / "run.sqlite")) as conn:
        kinds = [r[0] for r in conn.execute("SELECT kind FROM events ORDER BY id")]
        status = conn.execute("SELECT status FROM runs").fetchone()[0]
    assert status == "finished" and kinds.count("wal_merged_accepted") == 1
    logged = [json.loads(x)["event"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert "wal_merged_accepted" in logged


@pytest.mark.parametrize("with_log", [True, False])
def test_a_copy_without_its_wal_is_refused_even_with_wal_merged(killed_run, tmp_path: Path, cli,
                                                                with_log: bool) -> None:
    run = tmp_path / "killed"
    killed_run(run)
    copy = tmp_path / "copy"
    ignore = ["*-wal", "*-shm", ".lock"] + ([] if with_log else ["log.jsonl"])
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns(*ignore))
    before = _points(copy)
    for args in (("resume", copy), ("resume", "--wal-merged", copy)):
        line = _one_line(*cli(*args, "--quiet")[::2])
        assert "run.sqlite-wal" in line, line
    line = _one_line(*cli("resume", "--wal-merged", copy, "--quiet")[::2])
    if with_log:
        assert "log.jsonl records" in line and "field" in line, line
    else:
        assert "no log.jsonl" in line, line
    assert _points(copy) == before


def test_a_copy_without_its_wal_stays_refused_after_a_read_only_reader_made_an_empty_one(
        killed_run, tmp_path: Path, cli) -> None:
    """A ``mode=ro`` SQLite reader on a copy of run.sqlite creates an empty ``-wal``; that is
    not the run's WAL (a live one always holds at least its 32-byte header: ``mark_in_use``
    checkpoints with RESTART, never truncating it), so the copy is still refused."""
    run = tmp_path / "killed"
    killed_run(run)
    assert (run / "run.sqlite-wal").stat().st_size >= 32
    copy = tmp_path / "copy"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("*-wal", "*-shm", ".lock"))
    uri = (copy / "run.sqlite").resolve().as_uri() + "?mode=ro"
    with contextlib.closing(sqlite3.connect(uri, uri=True)) as conn, contextlib.suppress(
            sqlite3.Error):
        conn.execute("SELECT COUNT(*) FROM points").fetchone()
    (copy / "run.sqlite-wal").touch()  # what such a reader leaves where it can write
    line = _one_line(*cli("resume", copy, "--quiet")[::2])
    assert "run.sqlite-wal" in line, line
