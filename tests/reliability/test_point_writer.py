"""The point writer (issue 15, build item 4): each acquire point's fsynced commit runs in a
thread while the phase computes what precedes its next motion command; every motion command
waits until no commit is pending, so no motion starts while a point is uncommitted and a kill
costs no more moves than with the commit on the phase's path (issue 14's bound). A point is
reported stored (``point_stored``, the summary, the bar, the live sinks) only after its commit
returned; a failed commit raises in the phase before anything moves again."""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from bsdf_instrument.store import PointWriter, RunStore, StoreError
from sequences.phases.common import MotionGuard
from sequences.runner import execute, prepare_new, prepare_resume
from sequences.soak import _logged_points

from .helpers import db_points, measurement_moves, robot_moves

DEMO_FIELDS = 16
SEED = 7
#: a slow fsync: the commit returns this long after its insert (s)
SLOW_COMMIT_S = 0.01


class Commits:
    """The acquire points submitted to the writer and not yet committed (their add_point has
    not returned), and the order of what happened to each point."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pending: set[int] = set()
        self.events: list[tuple[str, int]] = []

    def note(self, what: str, i: int) -> None:
        with self.lock:
            self.events.append((what, i))


def _instrument(prepared: Any, mp: pytest.MonkeyPatch) -> tuple[Commits, list[str], list[int]]:
    """Watch the run: the writer's submits and the store's commits (each slowed by
    SLOW_COMMIT_S), every motion command of the robot and the stage (the names of those sent
    while a commit was pending), and the guard's checks (the points whose commit was pending
    while one ran: the work the commit overlaps)."""
    commits, moved_pending, overlapped = Commits(), [], []
    submit = PointWriter.submit

    def spy_submit(self: PointWriter, rec: Any, tag: Any = None) -> None:
        with commits.lock:
            commits.pending.add(rec.field_index)
        commits.note("submitted", rec.field_index)
        submit(self, rec, tag)

    mp.setattr(PointWriter, "submit", spy_submit)
    store = prepared.store
    add = store.add_point

    def slow_add(rec: Any) -> bool:
        out = add(rec)
        time.sleep(SLOW_COMMIT_S)
        commits.note("committed", rec.field_index)
        with commits.lock:
            commits.pending.discard(rec.field_index)
        return bool(out)

    mp.setattr(store, "add_point", slow_add)
    for role, names in (("robot", ("move_to", "start_move", "move_joint")),
                        ("stage", ("move_to",))):
        inst = prepared.sequencer.instruments[role]
        for name in names:
            fn = getattr(inst, name, None)
            if fn is None:
                continue

            def spy(*a: Any, _fn: Any = fn, _what: str = f"{role}.{name}", **k: Any) -> Any:
                with commits.lock:
                    if commits.pending:
                        moved_pending.append(_what)
                return _fn(*a, **k)

            mp.setattr(inst, name, spy)
    for name in ("check_robot", "check_stage", "check_together"):
        check = getattr(MotionGuard, name)

        def spy_check(*a: Any, _check: Any = check, **k: Any) -> Any:
            with commits.lock:
                overlapped.extend(commits.pending)
            return _check(*a, **k)

        mp.setattr(MotionGuard, name, spy_check)
    return commits, moved_pending, overlapped


def test_no_motion_command_while_a_commit_is_pending(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    prepared = prepare_new("demo", None, tmp_path / "run", seed=SEED)
    commits, moved_pending, overlapped = _instrument(prepared, monkeypatch)
    assert execute(prepared, console=None).state == "finished"
    assert moved_pending == []  # each move waited for the point before's commit
    assert overlapped  # ... while the guard's checks ran beside that commit
    assert db_points(prepared.run_dir) == (DEMO_FIELDS, DEMO_FIELDS)
    assert sum(what == "committed" for what, _ in commits.events) == DEMO_FIELDS


def test_a_point_is_reported_stored_only_after_its_commit_returned(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    prepared = prepare_new("demo", None, tmp_path / "run", seed=SEED)
    commits, _, _ = _instrument(prepared, monkeypatch)
    ctx = prepared.sequencer.context
    log, progress = ctx.log, ctx.progress

    class Spy:
        def __getattr__(self, name: str) -> Any:
            return getattr(log, name)

        def debug(self, event: str, **kw: Any) -> Any:
            if event == "point_stored":
                commits.note("logged", _bound_field())
            return log.debug(event, **kw)

    def bar(label: str, total: int, done: int = 0) -> Any:
        made = progress(label, total, done)
        if label != "acquire":
            return made
        advance = made.advance

        def spy_advance(n: int = 1, **kw: Any) -> None:
            commits.note("bar", ctx.summary["points"].get("acquire", -1))
            advance(n, **kw)

        made.advance = spy_advance
        return made

    def observer(event: str, data: Any) -> None:
        if event == "point_stored":
            commits.note("observed", int(data["field_index"]))
            commits.note("count", ctx.summary["points"]["acquire"])

    ctx.log, ctx.progress = Spy(), bar
    ctx.observers.append(observer)
    assert execute(prepared, console=None).state == "finished"
    ev = commits.events
    for i in range(DEMO_FIELDS):
        where = {what: ev.index((what, i)) for what in ("submitted", "committed", "logged",
                                                        "observed")}
        # logged only once its commit returned; the live sinks told after the log line
        assert where["submitted"] < where["committed"] < where["logged"] < where["observed"]
    # between a point's log line and its observation: the count (already including it),
    # then the bar
    counts = [c for what, c in ev if what == "count"]
    assert counts == list(range(1, DEMO_FIELDS + 1))
    bars = [c for what, c in ev if what == "bar"]
    assert bars == list(range(1, DEMO_FIELDS + 1))
    for k, (what, _) in enumerate(ev):
        if what == "logged":
            assert [w for w, _ in ev[k + 1:k + 4]] == ["bar", "observed", "count"]


def _bound_field() -> int:
    import structlog

    return int(structlog.contextvars.get_contextvars()["field"])


def test_a_failed_commit_raises_in_the_phase_before_the_next_move(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Disk full in the writer's thread at the 6th point: the run faults with that StoreError,
    no motion command follows the point's queueing (safing stops, it sends no move), the five
    points before are stored and reported, the sixth neither; the resume measures the rest."""
    prepared = prepare_new("demo", None, tmp_path / "run", seed=SEED)
    store = prepared.store
    add, seen, failed = store.add_point, [0], []

    def full_at_6(rec: Any) -> bool:
        seen[0] += 1
        if seen[0] == 6:
            failed.append(rec.field_index)
            raise StoreError("cannot write the run store: database or disk is full", full=True)
        return bool(add(rec))

    monkeypatch.setattr(store, "add_point", full_at_6)
    submit, queued = PointWriter.submit, [0]

    def count_submit(self: PointWriter, rec: Any, tag: Any = None) -> None:
        queued[0] += 1
        submit(self, rec, tag)

    monkeypatch.setattr(PointWriter, "submit", count_submit)
    moves_after: list[str] = []
    for role, name in (("robot", "move_to"), ("robot", "start_move"), ("stage", "move_to")):
        inst = prepared.sequencer.instruments[role]
        fn = getattr(inst, name)

        def spy(*a: Any, _fn: Any = fn, _what: str = f"{role}.{name}", **k: Any) -> Any:
            if queued[0] >= 6:  # the failing point was queued
                moves_after.append(_what)
            return _fn(*a, **k)

        monkeypatch.setattr(inst, name, spy)
    outcome = execute(prepared, console=None)
    assert outcome.state == "faulted"
    assert isinstance(prepared.sequencer.error, StoreError)
    assert "disk is full" in str(outcome.error)
    assert moves_after == [], moves_after  # safing stops and homes, it commands no move
    run_dir = prepared.run_dir
    with RunStore.open(run_dir) as done:
        stored = {p.field_index for p in done.points()}
    assert len(stored) == 5 and failed[0] not in stored
    assert set(i for _, i in _logged_points(run_dir)) == stored
    monkeypatch.undo()
    assert execute(prepare_resume(run_dir), console=None).state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)


#: in the child: SIGKILL the process in the writer's thread at the nth acquire point's commit,
#: after giving the phase time to compute up to its next motion command (and, were it not
#: waiting, to send it); the killed point's field goes to RUN_DIR.killed
_CHILD = """
import os, pathlib, signal, sys, time
from sequences.runner import execute, prepare_new

run_dir, nth = sys.argv[1], int(sys.argv[2])
prepared = prepare_new("demo", None, run_dir, seed=int(sys.argv[3]))
store = prepared.store
add, count = store.add_point, [0]

def add_point(rec):
    count[0] += 1
    if count[0] == nth:
        pathlib.Path(run_dir + ".killed").write_text(str(rec.field_index))
        time.sleep(0.3)
        os.kill(os.getpid(), signal.SIGKILL)
    return add(rec)

store.add_point = add_point
execute(prepared, console=None)
"""

KILLED_POINT = 6


def _log(run_dir: Path) -> list[dict[str, Any]]:
    """log.jsonl's records in order (a torn last line skipped)."""
    out = []
    for line in (run_dir / "log.jsonl").read_text(encoding="utf-8").splitlines():
        with contextlib.suppress(ValueError):
            out.append(json.loads(line))
    return out


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_sigkill_between_queueing_and_commit_resumes_within_the_move_bound(
        tmp_path: Path, warm: Any) -> None:
    ref_dir = tmp_path / "reference"
    assert execute(prepare_new("demo", None, ref_dir, seed=SEED), console=None).state == \
        "finished"
    other = robot_moves(ref_dir) - measurement_moves(ref_dir)  # home, park: not measurements
    run_dir = tmp_path / "run"
    done = warm.run(_CHILD, str(run_dir), str(KILLED_POINT), str(SEED))
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]
    killed = int(Path(str(run_dir) + ".killed").read_text())
    with RunStore.open(run_dir) as store:
        assert store.integrity_check() == ["ok"]
        stored = {(p.phase, p.field_index) for p in store.points(phase=None)}
    assert ("acquire", killed) not in stored and len(stored) == KILLED_POINT - 1
    assert set(_logged_points(run_dir)) == stored  # every commit before it was reported
    motion = [d for d in _log(run_dir) if d.get("event") in ("robot_move", "stage_move")]
    assert motion[-1].get("phase") == "acquire"
    assert motion[-1].get("field") == killed  # the next field's move was not sent
    assert execute(prepare_resume(run_dir), console=None).state == "finished"
    assert db_points(run_dir) == (DEMO_FIELDS, DEMO_FIELDS)  # the lost point re-measured once
    after = _logged_points(run_dir)
    assert set(after) == {("acquire", i) for i in range(DEMO_FIELDS)}
    assert all(n == 1 for n in after.values())  # nothing reported twice
    assert robot_moves(run_dir) <= other + measurement_moves(run_dir) + 2  # issue 14's bound
