"""Soak: run a sequence (the demo) many times on the twin with random faults and count what
survived (``bsdf-bench soak``).

Each run gets a :class:`~sequences.faults.FaultInjector` (beam breaks, protective stops, dropped
connections, slow replies, overflows at per-call rates) and, with probability ``sigkill``, runs
in a child process (``python -m sequences.soak child ...``) that SIGKILLs itself at a random
store transaction — before its COMMIT (inside the transaction), during it (a thread kills the
process a few hundred µs into the COMMIT) or just after it. The soak then acts as the operator:
it resumes every run that is not finished (killed, paused for an operator, faulted) until it is,
or ``max_resumes`` is reached. A run left unfinished is counted; it must still be resumable.

Figures (all from the run folders, not from what the runs said):

* ``faults_injected`` / ``faults_recovered`` per kind: the store's ``fault_injected`` and
  ``fault_recovered`` events (an operator-needed pause is recovered when it is resumed; a
  SIGKILL when the resumed run finishes); ``faults_ended_safe``: not recovered in place but the
  run stopped through safing (or was killed) and was resumed; ``faults_unaccounted``: neither
  (must be empty);
* ``points_expected``: planned acquisition fields; ``points_stored``: rows in the stores;
* ``points_lost``: points a run reported stored (log.jsonl ``point_stored``) that are not in its
  store, plus, for finished runs, planned fields missing from it;
* ``duplicates``: rows sharing (phase, field_index) plus fields reported stored more than once;
* ``integrity_ok``: ``PRAGMA integrity_check`` is ``ok`` for every store.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sequences.faults import INJECTABLE, FaultInjector

#: per-call rates of the injected faults, and the share of runs SIGKILLed part-way
DEFAULT_RATES: dict[str, float] = {"beam_break": 0.03, "protective_stop": 0.01,
                                   "overflow": 0.03, "drop": 0.005, "slow": 0.005,
                                   "sigkill": 0.3}
KILL_MODES = ("in_transaction", "during_commit", "after_commit")
#: a demo run makes ~90 store transactions without faults (each SMR, detector angle,
#: calibration try and point is one; faults add events); the kill point is drawn in
#: [2, KILL_SPAN]
KILL_SPAN = 100
REPO = Path(__file__).resolve().parents[1]


@dataclass
class SoakResult:
    """The soak's figures (see the module docstring)."""

    runs: int = 0
    runs_completed: int = 0
    faults_injected: Counter[str] = field(default_factory=Counter)
    faults_recovered: Counter[str] = field(default_factory=Counter)
    faults_ended_safe: Counter[str] = field(default_factory=Counter)
    faults_unaccounted: Counter[str] = field(default_factory=Counter)
    points_expected: int = 0
    points_stored: int = 0
    points_lost: int = 0
    duplicates: int = 0
    integrity_ok: bool = True
    resumes: int = 0
    unfinished: list[str] = field(default_factory=list)
    not_resumable: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def ok(self) -> bool:
        """Nothing lost or duplicated, every store intact, every run finished or resumable."""
        return (self.points_lost == 0 and self.duplicates == 0 and self.integrity_ok
                and not self.not_resumable and not self.faults_unaccounted)

    def to_dict(self) -> dict[str, Any]:
        return {"runs": self.runs, "runs_completed": self.runs_completed,
                "faults_injected": dict(sorted(self.faults_injected.items())),
                "faults_recovered": dict(sorted(self.faults_recovered.items())),
                "faults_ended_safe": dict(sorted(self.faults_ended_safe.items())),
                "faults_unaccounted": dict(sorted(self.faults_unaccounted.items())),
                "points_expected": self.points_expected, "points_stored": self.points_stored,
                "points_lost": self.points_lost, "duplicates": self.duplicates,
                "integrity_ok": self.integrity_ok, "resumes": self.resumes,
                "unfinished": self.unfinished, "not_resumable": self.not_resumable,
                "ok": self.ok, "elapsed_s": round(self.elapsed_s, 2)}

    def text(self) -> str:
        d = self.to_dict()
        kinds = sorted(set(d["faults_injected"]) | set(d["faults_recovered"]))
        lines = [f"soak: {self.runs} runs, {self.runs_completed} completed, {self.resumes} "
                 f"resumes, {d['elapsed_s']} s — {'OK' if self.ok else 'FAILED'}",
                 f"  {'fault':<16} {'injected':>8} {'recovered':>9} {'safe stop':>9} "
                 f"{'unaccounted':>11}"]
        lines += [f"  {k:<16} {d['faults_injected'].get(k, 0):>8} "
                  f"{d['faults_recovered'].get(k, 0):>9} {d['faults_ended_safe'].get(k, 0):>9} "
                  f"{d['faults_unaccounted'].get(k, 0):>11}" for k in kinds]
        lines.append(f"  points: expected {self.points_expected}, stored {self.points_stored}, "
                     f"lost {self.points_lost}, duplicates {self.duplicates}; integrity "
                     f"{'ok' if self.integrity_ok else 'DAMAGED'}")
        if self.unfinished:
            lines.append(f"  unfinished (resumable): {', '.join(self.unfinished)}")
        if self.not_resumable:
            lines.append(f"  NOT resumable: {', '.join(self.not_resumable)}")
        return "\n".join(lines)


def parse_rates(items: Sequence[str]) -> dict[str, float]:
    """``KIND=P`` items over the defaults; an unknown kind or a P outside [0, 1] is an error."""
    from drivers.errors import ConfigurationError

    rates = dict(DEFAULT_RATES)
    for item in items:
        kind, sep, value = item.partition("=")
        if not sep or kind not in (*INJECTABLE, "sigkill"):
            raise ConfigurationError("expected KIND=P", field="--fault-rate", value=item,
                                     hint=f"KIND one of {', '.join((*INJECTABLE, 'sigkill'))}")
        try:
            p = float(value)
        except ValueError:
            p = float("nan")
        if not 0.0 <= p <= 1.0:
            raise ConfigurationError("a rate is a probability in [0, 1]", field="--fault-rate",
                                     value=item)
        rates[kind] = p
    return rates


# --- one run -----------------------------------------------------------------------------------
def _injector(rates: Mapping[str, float], seed: int) -> FaultInjector:
    return FaultInjector({k: v for k, v in rates.items() if k != "sigkill"}, seed=seed)


#: runs ``child_main(ARGS)`` in a separate process: (exit status, −9 when killed; its stderr)
Launch = Callable[[list[str]], tuple[int, str]]


def launch_python(args: list[str]) -> tuple[int, str]:
    """``python -m sequences.soak child ARGS`` in a new interpreter (the default launch)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
    proc = subprocess.run([sys.executable, "-m", "sequences.soak", "child", *args], cwd=REPO,
                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          timeout=300, check=False)
    return proc.returncode, proc.stderr.decode(errors="replace")


def run_child(run_dir: Path, sequence: str, bench: str | None, seed: int,
              rates: Mapping[str, float], kill_at: int, mode: str, *, resume: bool = False,
              kill_phase: str | None = None, launch: Launch = launch_python) -> int:
    """Start ``sequence`` (or resume ``run_dir``) in a child process that kills itself at store
    transaction ``kill_at`` (``mode``; with ``kill_phase``, counting only the transactions made
    during that phase); returns its exit status (−9 when it was killed). ``launch`` starts the
    process (tests fork theirs from a warm interpreter)."""
    args = [str(run_dir), sequence, "--seed", str(seed), "--rates", json.dumps(dict(rates)),
            "--kill-at", str(kill_at), "--mode", mode] + (["--resume"] if resume else [])
    if kill_phase:
        args += ["--kill-phase", kill_phase]
    if bench:
        args += ["--bench", bench]
    rc, stderr = launch(args)
    if rc not in (0, 1, 3, -signal.SIGKILL):
        raise RuntimeError(f"soak child failed ({rc}): {stderr[-2000:]}")
    return rc


def install_kill_hook(kill_at: int, mode: str, seed: int, phase: str | None = None) -> None:
    """Make this process SIGKILL itself at the ``kill_at``-th store transaction (test tool);
    with ``phase``, the ``kill_at``-th made while that phase runs (its key bound in the log
    context)."""
    import structlog

    from bsdf_instrument import store as store_mod

    count = {"n": 0}
    rng = random.Random(seed)
    original = store_mod._Transaction.__exit__

    def kill() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    def exit_hook(self: Any, exc_type: object, *rest: object) -> None:
        if phase is not None and structlog.contextvars.get_contextvars().get("phase") != phase:
            original(self, exc_type, *rest)
            return
        count["n"] += 1
        if count["n"] == kill_at and exc_type is None:
            if mode == "in_transaction":
                kill()
            elif mode == "during_commit":
                delay = rng.uniform(0.0, 0.0008)
                threading.Timer(delay, kill).start()
                original(self, exc_type, *rest)
                time.sleep(1.0)  # the timer fires during or just after the COMMIT
                return
            else:
                original(self, exc_type, *rest)
                kill()
        original(self, exc_type, *rest)

    store_mod._Transaction.__exit__ = exit_hook  # type: ignore[method-assign]


def child_main(argv: Sequence[str]) -> int:
    """``python -m sequences.soak child RUN_DIR SEQUENCE --seed --rates --kill-at --mode``."""
    import argparse

    from sequences.runner import execute, prepare_new, prepare_resume

    p = argparse.ArgumentParser(prog="sequences.soak child")
    p.add_argument("run_dir")
    p.add_argument("sequence")
    p.add_argument("--bench", default=None)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--rates", default="{}")
    p.add_argument("--kill-at", type=int, default=0)
    p.add_argument("--mode", choices=KILL_MODES, default="in_transaction")
    p.add_argument("--resume", action="store_true", help="resume RUN_DIR instead")
    p.add_argument("--kill-phase", default=None, help="count only this phase's transactions")
    a = p.parse_args(list(argv))
    if a.kill_at > 0:
        install_kill_hook(a.kill_at, a.mode, a.seed, a.kill_phase)
    injector = _injector(json.loads(a.rates), a.seed)
    prepared = (prepare_resume(a.run_dir, injector=injector) if a.resume else
                prepare_new(a.sequence, a.bench, a.run_dir, seed=a.seed, injector=injector))
    outcome = execute(prepared, console=None)
    return {"finished": 0, "paused": 3}.get(outcome.state, 1)


def _resume(run_dir: Path, rates: Mapping[str, float], seed: int) -> str:
    from sequences.runner import execute, prepare_resume

    prepared = prepare_resume(run_dir, injector=_injector(rates, seed))
    return execute(prepared, console=None).state


def _status(run_dir: Path) -> str | None:
    from bsdf_instrument.store import RunStore

    try:
        with RunStore.open(run_dir) as store:
            return store.status
    except Exception:
        return None


def run_once(k: int, workdir: Path, *, sequence: str, bench: str | None, seed: int,
             rates: Mapping[str, float], max_resumes: int, launch: Launch = launch_python
             ) -> tuple[str | None, int, bool]:
    """Run ``k`` with its faults, resumed until finished: (final status, resumes, killed)."""
    from sequences.runner import execute, prepare_new

    run_dir = workdir / f"run-{k:03d}"
    rng = random.Random(seed)
    killed = False
    if rng.random() < rates.get("sigkill", 0.0):
        rc = run_child(run_dir, sequence, bench, seed, rates, rng.randint(2, KILL_SPAN),
                       rng.choice(KILL_MODES), launch=launch)
        killed = rc == -signal.SIGKILL
    else:
        execute(prepare_new(sequence, bench, run_dir, seed=seed,
                            injector=_injector(rates, seed)), console=None)
    resumes = 0
    status = _status(run_dir)
    while status not in ("finished", None) and resumes < max_resumes:
        resumes += 1
        status = _resume(run_dir, rates, seed + 7919 * resumes)
    return status, resumes, killed


# --- figures -------------------------------------------------------------------------------------
def _logged_points(run_dir: Path) -> Counter[tuple[str, int]]:
    """(phase, field) of every ``point_stored`` line of log.jsonl (a torn last line skipped)."""
    out: Counter[tuple[str, int]] = Counter()
    path = run_dir / "log.jsonl"
    if not path.is_file():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            d = json.loads(line)
        except ValueError:
            continue
        if d.get("event") == "point_stored" and d.get("field") is not None:
            out[(str(d.get("phase")), int(d["field"]))] += 1
    return out


def _fault_outcomes(result: SoakResult, events: list[dict[str, Any]], *, finished: bool
                    ) -> None:
    """Injected faults in event order: recovered (a ``fault_recovered`` of that kind), ended in
    a safe stop (still open when the run was next resumed: it was killed, paused or faulted
    through safing, and resumed), or unaccounted (still open at the end of a finished run)."""
    open_: Counter[str] = Counter()
    stopped: Counter[str] = Counter()  # open when the run was resumed
    for e in events:
        kind = str(e.get("fault"))
        if e["kind"] == "fault_injected":
            result.faults_injected[kind] += 1
            open_[kind] += 1
        elif e["kind"] == "fault_recovered":
            result.faults_recovered[kind] += 1
            if open_[kind] > 0:
                open_[kind] -= 1
            elif stopped[kind] > 0:  # recovered by the resume (an operator-needed pause)
                stopped[kind] -= 1
        elif e["kind"] == "run_resumed":
            stopped.update(+open_)
            open_.clear()
    result.faults_ended_safe.update(+stopped)
    if finished:
        result.faults_unaccounted.update(+open_)
    else:
        result.faults_ended_safe.update(+open_)


def tally(result: SoakResult, run_dir: Path, status: str | None, killed: bool) -> None:
    """Add one run folder's figures to ``result``."""
    import sqlite3

    from bsdf_instrument.config import load_sequence
    from bsdf_instrument.store import RunStore
    from sequences.machine import phase_refs

    result.runs += 1
    if status is None:
        result.not_resumable.append(run_dir.name)
        return
    sequence = load_sequence(run_dir / "sequence.yaml")
    planned = {r.key: len(r.fields) for r in phase_refs(sequence)
               if r.kind == "acquire" and r.fields is not None}
    result.points_expected += sum(planned.values())
    with RunStore.open(run_dir) as store:
        if store.integrity_check() != ["ok"]:
            result.integrity_ok = False
        stored = {(p.phase, p.field_index) for p in store.points(phase=None)}
        rows = len(store.points(phase=None))
        _fault_outcomes(result, store.events(), finished=status == "finished")
    con = sqlite3.connect(f"file:{run_dir / 'run.sqlite'}?mode=ro", uri=True)
    try:
        distinct = con.execute("SELECT COUNT(*) FROM (SELECT DISTINCT phase, field_index "
                               "FROM points)").fetchone()[0]
    finally:
        con.close()
    logged = _logged_points(run_dir)
    result.points_stored += rows
    result.duplicates += (rows - int(distinct)) + sum(n - 1 for n in logged.values() if n > 1)
    result.points_lost += len(set(logged) - stored)
    if status == "finished":
        result.runs_completed += 1
        want = {(key, i) for key, n in planned.items() for i in range(n)}
        result.points_lost += len(want - stored)
    else:
        result.unfinished.append(f"{run_dir.name} ({status})")
    if killed:
        result.faults_injected["sigkill"] += 1
        if status == "finished":
            result.faults_recovered["sigkill"] += 1


def soak(runs: int = 20, *, rates: Mapping[str, float] | None = None, seed: int = 0,
         sequence: str = "demo", bench: str | None = None, workdir: str | Path | None = None,
         max_resumes: int = 10, launch: Launch = launch_python) -> SoakResult:
    """Run ``sequence`` ``runs`` times with random faults; the figures of all the runs
    (``launch``: how the SIGKILLed runs' child processes start)."""
    rates = dict(DEFAULT_RATES if rates is None else rates)
    start = time.monotonic()
    result = SoakResult()
    with tempfile.TemporaryDirectory(prefix="bsdf-soak-") as tmp:
        base = Path(workdir) if workdir is not None else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for k in range(runs):
            run_seed = seed * 100_003 + k
            status, resumes, killed = run_once(k, base, sequence=sequence, bench=bench,
                                               seed=run_seed, rates=rates,
                                               max_resumes=max_resumes, launch=launch)
            result.resumes += resumes
            tally(result, base / f"run-{k:03d}", status, killed)
    result.elapsed_s = time.monotonic() - start
    return result


if __name__ == "__main__":  # pragma: no cover - the child process of a soak
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        sys.exit(child_main(sys.argv[2:]))
    sys.exit("usage: python -m sequences.soak child ...  (the soak itself: bsdf-bench soak)")
