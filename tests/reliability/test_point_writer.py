"""The point writer (issue 15): each point's fsynced commit runs in a thread while the next
move starts; a point is reported stored (``point_stored``, the summary, the progress bar) only
once its commit returned; a SIGKILL between queueing a point and its commit loses only points
not reported stored, and the resume measures them, nothing twice."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Any

import pytest

from bsdf_instrument.store import PointRecord, PointWriter, RunStore, StoreError
from sequences import runner
from sequences.runner import execute, prepare_resume
from sequences.soak import _logged_points

from .helpers import db_points

DEMO_FIELDS = 16
#: the acquire point whose commit the child is killed before (1-based)
KILLED_POINT = 6


def _point(i: int) -> PointRecord:
    return PointRecord("acquire", i, 0.1, 0.0, 0.2, 3.14, 0.3, 1e-9, 1e-12, 1e-6, 1e-13, 0.3,
                       0.01)


class _Gate:
    """A store whose add_point waits until opened (a slow fsync), then stores in memory."""

    def __init__(self, fail: BaseException | None = None) -> None:
        self.open, self.started, self.fail = threading.Event(), threading.Event(), fail
        self.stored: list[int] = []

    def add_point(self, point: PointRecord) -> bool:
        self.started.set()
        assert self.open.wait(10)
        if self.fail is not None:
            raise self.fail
        self.stored.append(point.field_index)
        return True


def test_a_point_comes_back_only_after_its_commit() -> None:
    gate = _Gate()
    writer = PointWriter(gate)  # type: ignore[arg-type]
    try:
        assert writer.submit(_point(0), "a") == []
        assert gate.started.wait(10)
        assert writer.completed() == []  # committing: not stored yet, so not reported
        gate.open.set()
        done = writer.flush()
        assert [(p.field_index, new, tag) for p, new, tag in done] == [(0, True, "a")]
        assert gate.stored == [0] and writer.completed() == []
    finally:
        gate.open.set()
        writer.close()


def test_a_failed_commit_is_raised_in_the_caller_and_nothing_behind_it_is_stored() -> None:
    gate = _Gate(StoreError("cannot write the run store: database or disk is full", full=True))
    writer = PointWriter(gate)  # type: ignore[arg-type]
    try:
        writer.submit(_point(0))
        gate.open.set()
        with pytest.raises(StoreError, match="full"):
            writer.submit(_point(1))  # waits for point 0, whose commit failed
        assert gate.stored == [] and writer.flush() == []
        with pytest.raises(RuntimeError, match="closed"):
            writer.submit(_point(2))
    finally:
        writer.close()


def test_the_next_move_starts_while_the_point_before_is_committed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The commit of point k is held until the robot's move to point k+1 has started: a phase
    that commits before moving on would wait forever (here: 10 s, then fail)."""
    prepared = runner.prepare_new("demo", None, tmp_path / "run", seed=2)
    store, robot = prepared.store, prepared.sequencer.instruments["robot"]
    add, move, submit = store.add_point, robot.move_to, PointWriter.submit
    moved, overlapped, logged_before_commit = threading.Event(), [], []
    committed: set[int] = set()

    first: list[PointRecord] = []

    def submit_first(self: PointWriter, rec: PointRecord, tag: Any = None) -> Any:
        if not first:
            first.append(rec)
            moved.clear()  # in the phase's thread, before the point is queued
        return submit(self, rec, tag)

    def slow_add(rec: PointRecord) -> bool:
        if first and rec is first[0]:
            overlapped.append(moved.wait(10))  # the next move starts meanwhile
        new = add(rec)
        committed.add(rec.field_index)
        return new

    monkeypatch.setattr(PointWriter, "submit", submit_first)

    def move_to(*a: Any, **k: Any) -> Any:
        moved.set()
        return move(*a, **k)

    store.add_point = slow_add  # type: ignore[method-assign]
    robot.move_to = move_to  # type: ignore[method-assign]
    ctx = prepared.sequencer.context
    log = ctx.log

    class Spy:
        def __getattr__(self, name: str) -> Any:
            return getattr(log, name)

        def debug(self, event: str, **kw: Any) -> Any:
            if event == "point_stored" and kw["field"] not in committed:
                logged_before_commit.append(kw["field"])
            return log.debug(event, **kw)

    ctx.log = Spy()
    assert execute(prepared, console=None).state == "finished"
    assert overlapped == [True]
    assert logged_before_commit == []
    assert db_points(prepared.run_dir) == (DEMO_FIELDS, DEMO_FIELDS)
    assert sum(_logged_points(prepared.run_dir).values()) == DEMO_FIELDS


#: in the child: SIGKILL the process in the writer's thread at the KILLED_POINT-th point, after
#: it was queued and the next robot move began, before its commit
_CHILD = """
import os, signal, sys, threading
from bsdf_instrument.store import PointWriter, RunStore
from sequences.runner import execute, prepare_new

nth = int(sys.argv[2])
prepared = prepare_new("demo", None, sys.argv[1], seed=7)
robot = prepared.sequencer.instruments["robot"]
add, move, submit = RunStore.add_point, robot.move_to, PointWriter.submit
moved, count, target = threading.Event(), [0], []

def submit_nth(self, rec, tag=None):
    count[0] += 1
    if count[0] == nth:
        target.append(rec)
        moved.clear()  # before it is queued
    return submit(self, rec, tag)

def add_point(self, rec):
    if target and rec is target[0]:
        moved.wait(10)  # queued, the next move started, not committed: killed
        os.kill(os.getpid(), signal.SIGKILL)
    return add(self, rec)

def move_to(*a, **k):
    moved.set()
    return move(*a, **k)

PointWriter.submit, RunStore.add_point, robot.move_to = submit_nth, add_point, move_to
execute(prepared, console=None)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_between_queueing_and_commit_loses_only_unreported_points(tmp_path: Path,
                                                                        warm: Any) -> None:
    run_dir = tmp_path / "run"
    done = warm.run(_CHILD, str(run_dir), str(KILLED_POINT))
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]
    logged = _logged_points(run_dir)
    with RunStore.open(run_dir) as store:
        assert store.integrity_check() == ["ok"]
        stored = {(p.phase, p.field_index) for p in store.points(phase=None)}
    assert set(logged) <= stored  # nothing reported stored is lost
    assert len(stored) == KILLED_POINT - 1  # the points before it were all committed
    assert set(logged) == stored  # ... and reported: the writer holds one point at a time
    assert execute(prepare_resume(run_dir), console=None).state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)  # the lost point re-measured once
    after = _logged_points(run_dir)
    assert set(after) == {("acquire", i) for i in range(DEMO_FIELDS)}
    assert all(n == 1 for n in after.values())  # nothing reported twice
