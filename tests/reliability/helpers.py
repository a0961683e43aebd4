"""Stand-ins and helpers of the reliability tests."""

from __future__ import annotations

import sqlite3
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.clock import ManualClock
from drivers.errors import InstrumentTimeout, TransportError
from sequences.faults import ROBOT_MOVES, FaultPolicy, PolicyProxy

#: a sequence that acquires 4 fields with another run's calibration (``.format(calibration=)``)
ACQUIRE_ONLY = """\
name: reuse
sample: {{id: REUSE-001}}
phases:
  - acquire:
      grid: {{theta_i_deg: [0, 45], theta_s_deg: [30, 60]}}
      calibration: {calibration}
"""


class Recorder:
    """Collects the events a proxy records."""

    def __init__(self) -> None:
        self.events: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, event: str, **data: Any) -> None:
        self.events.append((event, data))

    def kinds(self, event: str) -> list[str]:
        return [d.get("fault") for e, d in self.events if e == event]


class Flaky:
    """An instrument whose ``method`` raises ``errors`` in turn, then returns ``value``."""

    def __init__(self, errors: list[BaseException], value: Any = "ok") -> None:
        self.errors = list(errors)
        self.value = value
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []
        self.connected = True
        self.address = "fake://flaky"
        self.name = "flaky"

    def _log(self, name: str, *a: Any, **kw: Any) -> None:
        self.calls.append((name, a, kw))

    def connect(self) -> None:
        self._log("connect")
        self.connected = True

    def close(self) -> None:
        self._log("close")
        self.connected = False

    def stop(self) -> None:
        self._log("stop")

    def safe(self) -> None:
        self._log("safe")

    def configure(self, **kw: Any) -> None:
        self._log("configure", **kw)

    def initialise(self) -> None:
        self._log("initialise")

    def work(self, *a: Any, **kw: Any) -> Any:
        self._log("work", *a, **kw)
        if self.errors:
            raise self.errors.pop(0)
        return self.value

    measure = read = move_to = work

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


def proxy(inner: Any, role: str = "radiometer", **policy: Any) -> tuple[PolicyProxy, Recorder,
                                                                          ManualClock]:
    rec, clock = Recorder(), ManualClock()
    return PolicyProxy(role, inner, FaultPolicy(**policy), clock=clock, record=rec), rec, clock


def drop() -> TransportError:
    return TransportError("connection reset", instrument="flaky")


def timeout() -> InstrumentTimeout:
    return InstrumentTimeout("no reply", instrument="flaky")


class ScriptedInjector:
    """Injects ``kind`` into the ``nth`` call of ``role.method`` (1-based), once. ``move_to`` on
    the robot counts every robot move, started ones (``start_move``: robot and stage moving
    together) included."""

    def __init__(self, role: str, method: str, kind: str, nth: int) -> None:
        self.role, self.method, self.kind, self.nth = role, method, kind, nth
        self.seen = 0
        self.fired = False

    def before(self, proxy: PolicyProxy, method: str) -> None:
        wanted = ROBOT_MOVES if (self.role, self.method) == ("robot", "move_to") else (
            self.method,)
        if proxy.role != self.role or method not in wanted or self.fired:
            return
        self.seen += 1
        if self.seen == self.nth:
            self.fired = True
            proxy.record("fault_injected", fault=self.kind, call=method)
            if self.kind == "protective_stop":
                proxy.inner.inject("protective_stop")
            elif self.kind == "beam_break":
                proxy.inner.inject_beam_break(100)


def db_points(run_dir: Path) -> tuple[int, int]:
    """(rows, distinct (phase, field_index)) of a run's points table, read-only."""
    con = sqlite3.connect(f"file:{run_dir / 'run.sqlite'}?mode=ro", uri=True)
    try:
        rows = con.execute("SELECT COUNT(*) FROM points").fetchone()[0]
        distinct = con.execute("SELECT COUNT(*) FROM (SELECT DISTINCT phase, field_index FROM "
                               "points)").fetchone()[0]
    finally:
        con.close()
    return int(rows), int(distinct)


Check = Callable[[Path], None]


# --- resume at field granularity: moves and measurements of a run folder ---------------------
def log_events(run_dir: Path, event: str) -> list[dict[str, Any]]:
    """The ``event`` records of a run's log.jsonl, in order (a torn last line skipped)."""
    import json

    out = []
    for line in (run_dir / "log.jsonl").read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("event") == event:
            out.append(d)
    return out


def robot_moves(run_dir: Path) -> int:
    """Robot moves commanded over every process of the run: its log's ``robot_move`` records
    (written before each command is sent)."""
    return len(log_events(run_dir, "robot_move"))


def db_steps(run_dir: Path) -> list[tuple[str, str, str]]:
    """(phase, kind, key) of every row of a run's steps table, read-only."""
    con = sqlite3.connect(f"file:{run_dir / 'run.sqlite'}?mode=ro", uri=True)
    try:
        return [(str(p), str(k), str(key)) for p, k, key in
                con.execute("SELECT phase, kind, key FROM steps ORDER BY id").fetchall()]
    finally:
        con.close()


def measurement_moves(run_dir: Path) -> int:
    """Robot moves the run's stored measurements stand for, one each: calibration tries and
    verifications, acquired points (what a run without interruption moves for them)."""
    tries = sum(kind in ("try", "verify") for _, kind, _ in db_steps(run_dir))
    return tries + db_points(run_dir)[0]


def check_complete(run_dir: Path, fields: dict[str, int]) -> None:
    """A finished run holds everything once: integrity ok, the characterisation and a
    calibration of every calibration field (``fields``: phase key → count), every point of each
    acquire phase, no step or point twice; every step and point the log reports stored is in
    the store and was reported once (so it was measured once)."""
    from collections import Counter

    from bsdf_instrument.store import RunStore

    rows, distinct = db_points(run_dir)
    steps = db_steps(run_dir)
    assert rows == distinct and len(steps) == len(set(steps))
    with RunStore.open(run_dir, read_only=True) as store:
        assert store.integrity_check() == ["ok"] and store.status == "finished"
        assert store.load_characterisation() is not None
        table, _ = store.load_calibration()  # type: ignore[misc]
        stored_points = {(p.phase, p.field_index) for p in store.points(phase=None)}
    calibrated = {k: n for k, n in fields.items() if k.startswith("calibrate")}
    assert len(table["fields"]) == sum(calibrated.values())
    assert {(p, key) for p, kind, key in steps if kind == "verify"} == {
        (k, str(i)) for k, n in calibrated.items() for i in range(n)}
    assert stored_points == {(k, i) for k, n in fields.items() if k.startswith("acquire")
                             for i in range(n)}
    logged = Counter((d["phase"], d["kind"], d["key"])
                     for d in log_events(run_dir, "step_stored"))
    assert set(logged) <= set(steps) and all(n == 1 for n in logged.values()), logged
    points = Counter((d["phase"], d["field"]) for d in log_events(run_dir, "point_stored"))
    assert set(points) <= stored_points and all(n == 1 for n in points.values())


class SimulatedKill(BaseException):
    """Not an Exception: the sequencer does not catch it, so nothing runs after it (no safing,
    no status, the store left open), as when the process is killed."""


def transaction_hook(mp: Any, *, count: Counter[str] | None = None, phase: str = "",
                     nth: int = 0, after_commit: bool = False) -> None:
    """Through the pytest MonkeyPatch ``mp``: count the store transactions of each phase (its
    key bound in the log context) into ``count``, or die (:class:`SimulatedKill`) at the
    ``nth`` of ``phase``, rolled back or just after its COMMIT."""
    import structlog

    from bsdf_instrument import store as store_mod

    original = store_mod._Transaction.__exit__
    seen = {"n": 0}

    def exit_hook(self: Any, exc_type: Any, exc: Any, tb: Any) -> None:
        now = structlog.contextvars.get_contextvars().get("phase")
        if exc_type is None and count is not None and now is not None:
            count[now] += 1
        if exc_type is None and now == phase and nth:
            seen["n"] += 1
            if seen["n"] == nth:
                if after_commit:
                    original(self, None, None, None)
                else:  # the transaction dies with the process: rolled back
                    original(self, SimulatedKill, SimulatedKill(), None)
                raise SimulatedKill(f"{phase} transaction {nth}")
        original(self, exc_type, exc, tb)

    mp.setattr(store_mod._Transaction, "__exit__", exit_hook)
