"""Software overhead per acquired point: the real sequencer, run store and logging on the twin.

An acquisition of N points (random plannable fields, motion-aware order) runs through
``sequences.machine.Sequencer`` on the shipped ``csl-config1`` bench with the twin's back ends
at zero latency: the twin's clock is a ``ManualClock`` (a wait advances virtual time and returns
at once) and its settling and measurement times are overridden to 0, so what is left is the
computer's work. The run store is the real one (SQLite, WAL, ``synchronous=FULL``, one
transaction per point) in a temporary folder, and the run's JSON log is written as in a real run.

``per_point_us`` is the acquire loop's wall time (``time.perf_counter``, from the phase's own
``acquire_loop_wall_s``) divided by N, median of the repeats. The breakdown times, inside that
loop only, the store on the loop's path (store: with a point writer, ``store.PointWriter``'s
``submit`` and the wait for a pending commit before a motion command, ``committed``; without one,
every ``store.add_point``), every call of the phase's logger (logging) and
every instrument method call (instruments: the twin's back ends, i.e. its physics), every call of
the twin's ground truth ``true_bsdf`` the phase stores beside each point (twin_truth), and
safety: every check of a move (``MotionGuard.check_robot``/``check_stage``) plus the check of
the whole ordered plan the phase makes at the start of the loop (``MotionGuard.verify_plan``,
also given alone as ``safety_plan_check_us``); sequencer is the rest (the loop, checkpoints,
BSDF and uncertainty, the record, the progress bar). ``moves_checked`` and
``moves_verified_in_advance``: the guard's moves in the run and how many of them passed on the
equality test with the verified plan (the others — park, dark, reference — got the full check).
``commit_us``: with a point writer, its thread's ``add_point`` (the fsynced commit), beside the
loop's path (0 without one).
``framework_us`` = sequencer + store + logging: what a real bench would pay on top of its
instruments' own latency. ``rss_growth_mb`` is the resident memory growth
over the loop, ``py_blocks_growth`` the growth of Python's allocated blocks (objects kept).
Target: ≤ 500 µs per point, flat from N = 100 to 100 000.

    python tests/benchmarks/bench_overhead.py [--points N] [--repeats R] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_planning import exact_characterisation, random_fields

SEQUENCE = """\
name: overhead
sample: {id: OVERHEAD-001}
phases:
  - characterise: {}
  - acquire:
      fields: [[0, 0, 30, 180]]
      samples: 1
      nplc: 0.01
      calibration: none
      reference: {samples: 1}
      dark: {samples: 1}
"""
#: the twin at zero latency: no settling, no SMR measurement time, no reading overhead
ZERO_LATENCY = {"robot.settle_s": 0.0, "detector.settle_s": 0.0, "tracker.measure_time_s": 0.0,
                "radiometer.overhead_s": 0.0, "tracker.beam_break_prob": 0.0}
INSTRUMENT_METHODS = ("move_to", "start_move", "wait_move", "read", "measure", "position", "wait",
                      "is_moving")
LOG_METHODS = ("debug", "info", "warning", "error", "exception")


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class Timers:
    """Accumulated perf_counter seconds per category, counted only while ``armed``."""

    def __init__(self) -> None:
        self.armed = False
        self.s = {"store": 0.0, "logging": 0.0, "instruments": 0.0, "twin_truth": 0.0,
                  "safety": 0.0, "plan_check": 0.0, "commit": 0.0}
        self.calls = {k: 0 for k in self.s}
        self.rss = [0.0, 0.0]
        self.blocks = [0, 0]
        self._depth = {k: 0 for k in self.s}

    def wrap(self, category: str, fn: Callable[..., Any], *, always: bool = False
             ) -> Callable[..., Any]:
        """``fn`` timed under ``category`` while armed (``always``: also before the loop's
        progress bar arms the timers — the plan check runs just before it, inside the loop's
        wall time)."""
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not (self.armed or always) or self._depth[category]:  # outermost call only
                return fn(*args, **kwargs)
            self._depth[category] += 1
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.s[category] += time.perf_counter() - t0
                self.calls[category] += 1
                self._depth[category] -= 1
        return timed


class _TimedLogger:
    """The phase's logger with its calls timed."""

    def __init__(self, inner: Any, timers: Timers) -> None:
        self._inner = inner
        for name in LOG_METHODS:
            setattr(self, name, timers.wrap("logging", getattr(inner, name)))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


_GUARD_ORIGINALS: dict[str, Callable[..., Any]] = {}


def _time_motion_guard(timers: Timers) -> None:
    """Time the per-move safety checks (``MotionGuard``) with this run's timers, when this
    version has them (re-wrapped from the originals for every run)."""
    try:
        from sequences.phases.common import MotionGuard
    except ImportError:
        return
    for name in ("check_robot", "check_stage", "verify_plan"):
        fn = _GUARD_ORIGINALS.setdefault(name, getattr(MotionGuard, name, None))
        if fn is not None:
            category = "plan_check" if name == "verify_plan" else "safety"
            setattr(MotionGuard, name, timers.wrap(category, fn, always=category == "plan_check"))


_WRITER_ORIGINALS: dict[str, Callable[..., Any]] = {}


def _time_store(timers: Timers, store: Any) -> None:
    """Time the store on the loop's path: with a point writer (``store.PointWriter``) its
    calls in the phase's thread (queueing a point, waiting for its commit before a motion
    command) as ``store``, each commit in the writer's thread as ``commit``; without one,
    ``add_point`` as ``store``."""
    from bsdf_instrument import store as store_mod

    writer = getattr(store_mod, "PointWriter", None)
    if writer is None:
        store.add_point = timers.wrap("store", store.add_point)
        return
    for name in ("submit", "committed"):
        fn = _WRITER_ORIGINALS.setdefault(name, getattr(writer, name))
        setattr(writer, name, timers.wrap("store", fn))
    store.add_point = timers.wrap("commit", store.add_point)


#: fields are drawn with α (eq. 12) at most this: larger ones bring the detector arm next to
#: the sample, where the bench's keep-out limits refuse some moves (the run would fault)
ALPHA_MAX_DEG = 100.0


def _fields(bench: Any, n: int, seed: int) -> np.ndarray:
    from bsdf_instrument.alignment import field_alpha

    char = exact_characterisation(bench.geometry)
    out, got, k = [], 0, 0
    while got < n:
        f = random_fields(char, 2 * (n - got) + 16, seed=seed + 1000 * k)
        f = f[field_alpha(*f.T) <= np.radians(ALPHA_MAX_DEG)]
        out.append(f)
        got, k = got + len(f), k + 1
    return np.concatenate(out)[:n]


def run_once(n: int, seed: int = 1) -> dict[str, Any]:
    from bsdf_instrument.config import load_bench, load_sequence
    from bsdf_instrument.store import RunStore
    from sequences import logs
    from sequences.machine import Sequencer
    from sequences.runner import bench_file, build_instruments
    from sim.twin.params import TwinParams
    from sim.twin.physics import Twin

    bench = load_bench(bench_file(None))
    params = TwinParams.from_mapping(bench.twin).with_overrides(ZERO_LATENCY)
    twin = Twin(bench.geometry, bench.optics, params, name=bench.name, arm=bench.arm)
    instruments = build_instruments(bench, twin=twin, clock=twin.clock)
    timers = Timers()
    _time_motion_guard(timers)
    twin.true_bsdf = timers.wrap("twin_truth", twin.true_bsdf)  # type: ignore[method-assign]
    for inst in instruments.values():
        for name in INSTRUMENT_METHODS:
            if hasattr(inst, name):
                setattr(inst, name, timers.wrap("instruments", getattr(inst, name)))
    with tempfile.TemporaryDirectory(prefix="bench-overhead-") as tmp:
        seq_path = pathlib.Path(tmp) / "overhead.yaml"
        seq_path.write_text(SEQUENCE)
        sequence = load_sequence(seq_path)
        acq = sequence.phases[1]
        sequence = dataclasses.replace(sequence, phases=(
            sequence.phases[0], dataclasses.replace(acq, fields=_fields(bench, n, seed))))
        run_dir = pathlib.Path(tmp) / "run"
        store = RunStore.create(run_dir, bench, sequence, {"run_id": "overhead", "twin": True})
        _time_store(timers, store)
        progress = io.StringIO()
        seq = Sequencer(bench, sequence, store, instruments, twin.clock, twin,
                        progress_stream=progress)
        seq.context.log = _TimedLogger(seq.context.log, timers)
        make_bar = seq.context.progress

        def progress_bar(label: str, total: int, done: int = 0) -> Any:
            bar = make_bar(label, total, done)
            set_forecast, close = bar.set_forecast, bar.close

            def armed_forecast(*a: Any, **k: Any) -> None:  # the acquire loop starts after it
                set_forecast(*a, **k)
                timers.rss[0], timers.blocks[0] = _rss_mb(), sys.getallocatedblocks()
                timers.armed = True

            def disarmed_close() -> None:  # ... and ends with it
                timers.armed = False
                timers.rss[1], timers.blocks[1] = _rss_mb(), sys.getallocatedblocks()
                close()

            bar.set_forecast, bar.close = armed_forecast, disarmed_close
            return bar

        seq.context.progress = progress_bar
        t0 = time.perf_counter()
        with logs.run_logging(run_dir, store.run_id, console=None):
            state = seq.run()
        total_s = time.perf_counter() - t0
        if state != "finished":
            raise RuntimeError(f"the benchmark run ended {state}: {seq.error}")
        stored = len(store.done_indices("acquire"))
        with open(run_dir / "log.jsonl", encoding="utf-8") as f:
            log_lines = sum(1 for _ in f)
        store.close()
    loop_s = float(seq.context.summary["acquire_loop_wall_s"]["acquire"])
    guard = getattr(seq.context, "guard", None)
    parts = {k: 1e6 * v / n for k, v in timers.s.items()}
    commit = parts.pop("commit")  # in the writer's thread, beside the loop
    parts["sequencer"] = 1e6 * loop_s / n - sum(parts.values())
    plan_check = parts.pop("plan_check")
    parts["safety"] += plan_check
    return {
        "points": n, "stored": stored, "per_point_us": 1e6 * loop_s / n,
        "breakdown_us": {k: parts[k] for k in ("sequencer", "store", "logging", "instruments",
                                               "twin_truth", "safety")},
        "safety_plan_check_us": plan_check, "commit_us": commit,
        "moves_checked": getattr(guard, "checked", None),
        "moves_verified_in_advance": getattr(guard, "verified_moves", None),
        "framework_us": parts["sequencer"] + parts["store"] + parts["logging"],
        "calls_per_point": {k: v / n for k, v in timers.calls.items()},
        "loop_s": loop_s, "run_s": total_s, "log_lines": log_lines,
        "rss_growth_mb": timers.rss[1] - timers.rss[0],
        "py_blocks_growth": timers.blocks[1] - timers.blocks[0],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    runs = [run_once(args.points, seed=1 + r) for r in range(max(1, args.repeats))]
    med = statistics.median(r["per_point_us"] for r in runs)
    rep = min(runs, key=lambda r: abs(r["per_point_us"] - med))
    out = {"benchmark": "overhead", "points": args.points, "repeats": len(runs),
           "per_point_us": med, "per_point_us_all": [r["per_point_us"] for r in runs],
           "breakdown_us": rep["breakdown_us"], "framework_us": rep["framework_us"],
           "calls_per_point": rep["calls_per_point"],
           "safety_plan_check_us": rep["safety_plan_check_us"],
           "commit_us": rep["commit_us"],
           "moves_checked": rep["moves_checked"],
           "moves_verified_in_advance": rep["moves_verified_in_advance"],
           "rss_growth_mb": rep["rss_growth_mb"], "py_blocks_growth": rep["py_blocks_growth"],
           "stored": rep["stored"],
           "log_lines": rep["log_lines"], "run_s": rep["run_s"], "target_us": 500.0}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.points} points, median of {len(runs)}: {med:.0f} µs per point "
              f"(target ≤ 500 µs)")
        for k, v in out["breakdown_us"].items():
            print(f"  {k:12s} {v:7.1f} µs")
        print(f"  memory growth over the loop: {out['rss_growth_mb']:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
