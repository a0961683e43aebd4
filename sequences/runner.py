"""Start and resume runs: bench → instruments (and the twin for ``sim`` drivers) → run store →
sequencer, with the run's logging around it.

A new run (:func:`prepare_new`) copies the bench and sequence files into a fresh run folder and
writes its metadata, including the twin's ``seed``; :func:`prepare_resume` reopens a run folder,
reloads the files *from the folder* and rebuilds the twin from the stored seed, so a resumed run
measures the same simulated bench. :func:`execute` runs the sequencer inside the run's logging and
returns a :class:`RunOutcome` with the closing summary.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from drivers.clock import SYSTEM_CLOCK, Clock, ScaledClock
from drivers.errors import ConfigurationError
from sequences import lazy

# The sequencer (transitions), the fault policies and the instruments are imported where a run
# is built or executed, the logging (structlog) on first use, not here: `run --dry-run`,
# `sequence check` and the facility tools need only bench_file/sequence_file/uses_twin and
# start without them (tests/cli/test_startup_imports.py).
if TYPE_CHECKING:
    from drivers.interfaces import Instrument
    from sequences import logs
    from sequences.faults import FaultInjector
    from sequences.machine import Sequencer
else:
    logs = lazy.module("sequences.logs")

DEFAULT_BENCH = "csl-config1"
METADATA_FILE = "metadata.json"
RESUMABLE = ("created", "running", "paused", "aborted", "faulted")



# --- building the bench --------------------------------------------------------------------
def bench_file(name_or_path: str | Path | None) -> Path:
    """The bench file to use: a path, a shipped bench name, or the twin (configuration 1)."""
    from sim.resources import bench_path

    return Path(bench_path(name_or_path if name_or_path else DEFAULT_BENCH))


def sequence_file(name_or_path: str | Path) -> Path:
    """A sequence path, or the name of a shipped one (``demo``, ``full-bsdf``...)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    import importlib.resources as resources

    fname = p.name if p.name.endswith(".yaml") else f"{p.name}.yaml"
    ref = resources.files("sequences").joinpath(fname)
    if str(p) == p.name and ref.is_file():
        with resources.as_file(ref) as path:
            return Path(path)
    raise ConfigurationError("no such sequence file", file=str(p),
                             hint="give a path, or a shipped name: demo, full-bsdf, "
                                  "calibrate-only")


def uses_twin(bench: Any) -> bool:
    return any(spec.driver == "sim" for spec in bench.instruments.values())


def build_twin(bench: Any, seed: int, clock: Clock | None) -> Any:
    """The bench twin for ``sim`` drivers, from the bench's ``twin:`` section with ``seed``.

    Uses ``sim.twin.build_twin`` when the twin package provides it, else builds
    :class:`sim.twin.physics.Twin` from the bench geometry, optics and twin parameters.
    """
    import inspect

    try:
        from sim.twin import build_twin as twin_factory  # type: ignore[attr-defined]
    except ImportError:
        twin_factory = None
    takes_clock = twin_factory is not None and "clock" in inspect.signature(
        twin_factory).parameters
    if twin_factory is not None and (clock is None or takes_clock):
        kwargs: dict[str, Any] = {"seed": seed}
        if clock is not None:
            kwargs["clock"] = clock
        return twin_factory(bench, **kwargs)
    from drivers.clock import ManualClock
    from sim.twin.params import from_bench
    from sim.twin.physics import Twin

    bench.require("geometry", "optics")
    params = from_bench(bench).with_overrides({"seed": seed}, file=str(bench.path))
    twin = Twin(bench.geometry, bench.optics, params, clock=clock or ManualClock(),
                name=bench.name, arm=getattr(bench, "arm", None))
    twin.require_layout_of_bench(file=str(bench.path))
    return twin


def default_seed(bench: Any) -> int:
    """The bench file's ``twin.seed`` (a shipped profile runs the same on every machine), else
    a random one; either way it is stored in the run's metadata."""
    import secrets

    if "seed" in (bench.twin or {}):
        from sim.twin.params import from_bench

        return from_bench(bench).seed
    return secrets.randbelow(2**31)


def build_instruments(bench: Any, *, twin: Any, clock: Clock) -> dict[str, Instrument]:
    """One (unconnected) instrument per role of the bench file, through the driver registry."""
    from drivers.registry import DriverContext, create
    from sim.resources import resolve_visa_library

    context = DriverContext(visa_library=resolve_visa_library(bench.visa_library), twin=twin,
                            clock=clock)
    out: dict[str, Instrument] = {}
    for role, spec in bench.instruments.items():
        options = dict(spec.options)
        if "visa_library" in options:
            options["visa_library"] = resolve_visa_library(str(options["visa_library"]))
        try:
            out[role] = create(role, spec.driver, name=role, address=spec.address,
                               options=options, context=context)
        except ConfigurationError as exc:  # "driver"/"options": located in the bench file
            raise _locate(bench, exc, f"instruments.{role}.") from None
    return out


def _locate(bench: Any, exc: ConfigurationError, prefix: str) -> ConfigurationError:
    locate = getattr(bench, "locate", None)
    return locate(exc, prefix) if locate is not None else exc


def _scaled_clock(time_scale: float) -> ScaledClock:
    try:
        return ScaledClock(time_scale)
    except ValueError:
        raise ConfigurationError(f"the time scale must be positive and finite, got {time_scale}",
                                 field="--time-scale", value=time_scale) from None


def _clock_and_twin(bench: Any, seed: int, time_scale: float | None) -> tuple[Clock, Any]:
    if not uses_twin(bench):
        return SYSTEM_CLOCK, None
    scaled = _scaled_clock(time_scale) if time_scale else None
    twin = build_twin(bench, seed, scaled)
    clock = getattr(twin, "clock", None) or scaled
    if clock is None:
        from drivers.clock import ManualClock

        clock = ManualClock()
    return clock, twin


def check_twin(bench: Any) -> None:
    """Refuse a bench whose ``twin:`` section the twin would refuse (an unknown name, a value
    out of its range: docs/twin.md), located at its line (part of
    :func:`sequences.preflight.run_preflight`)."""
    if bench.twin is not None:
        from sim.twin.params import from_bench

        from_bench(bench)


# --- runs ----------------------------------------------------------------------------------
@dataclass
class PreparedRun:
    """Everything built and ready; ``sequencer.run()`` has not been called yet."""

    run_dir: Path
    store: Any
    sequencer: Sequencer
    bench: Any
    sequence: Any
    metadata: dict[str, Any]
    resumed: bool
    done_before: dict[str, int] = field(default_factory=dict)
    lock: Any = None  # the RunLock held until execute() ends


@dataclass(frozen=True)
class RunOutcome:
    run_dir: Path
    run_id: str
    state: str
    summary: dict[str, Any]
    error: str | None = None


def _metadata(bench: Any, sequence: Any, seed: int, time_scale: float | None,
              run_dir: Path) -> dict[str, Any]:
    """What the store's ASTM metadata lacks: a unique run id and how to rebuild the twin."""
    import secrets

    return {
        "run_id": f"{run_dir.name}-{secrets.token_hex(3)}",
        "twin": uses_twin(bench),
        "seed": seed,
        "time_scale": time_scale,
    }


def event_recorder(store: Any) -> Callable[..., None]:
    """Fault events into the run store and log.jsonl, with the phase and field of the moment."""
    import structlog

    log = logs.get_logger("sequences.faults")

    def record(event: str, instrument: str | None = None, **data: Any) -> None:
        bound = structlog.contextvars.get_contextvars()
        level = log.info if event == "fault_recovered" else log.warning
        level(event, **{"instrument": instrument, **data})
        try:
            store.record_event(event, phase=bound.get("phase"), field=bound.get("field"),
                               instrument=instrument, **data)
        except Exception as exc:  # the event is in the log; the run goes on
            log.error("event_not_stored", kind=event, error=str(exc))

    return record


def default_run_dir(sequence: Any) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{sequence.name}-{stamp}"


def prepare_new(
    sequence_path: str | Path,
    bench_path: str | Path | None = None,
    out: str | Path | None = None,
    seed: int | None = None,
    *,
    time_scale: float | None = None,
    progress_stream: IO[str] | None = None,
    injector: FaultInjector | None = None,
    hold_for_operator: bool = False,
) -> PreparedRun:
    """Load and validate both files, check the whole sequence against the safety limits,
    create the run folder and build the sequencer (instruments behind their fault policies).
    ``injector``: random faults (soak, tests); ``hold_for_operator``: an operator-needed pause
    waits in-process for :meth:`Sequencer.resume` instead of ending the run ``paused``."""
    from bsdf_instrument.config import load_bench, load_sequence
    from bsdf_instrument.store import RunLock, RunStore
    from sequences import run_record
    from sequences.faults import wrap_instruments
    from sequences.machine import Sequencer
    from sequences.preflight import refuse_violations, run_preflight

    seq_path = sequence_file(sequence_path)
    # a relative `calibration:` from the file's real folder, as a resume of the copy reads it
    sequence = load_sequence(seq_path, relative_to=seq_path.resolve().parent)
    bench = load_bench(bench_file(bench_path))
    # the one preflight (sequence check and --dry-run make the same): refused before anything
    # is built, connected or written
    report = run_preflight(bench, sequence)
    refuse_violations(report)
    run_dir = Path(out) if out is not None else default_run_dir(sequence)
    if (run_dir / "run.sqlite").exists():
        message, hint = _existing_run(run_dir)
        raise ConfigurationError(message, file=str(run_dir), field="--out", hint=hint)
    if seed is None:
        seed = default_seed(bench)
    elif seed < 0:
        raise ConfigurationError(f"the seed must be a non-negative integer, got {seed}",
                                 field="--seed", value=seed)
    clock, twin = _clock_and_twin(bench, seed, time_scale)
    instruments = build_instruments(bench, twin=twin, clock=clock)
    metadata = _metadata(bench, sequence, seed, time_scale, run_dir)
    store = RunStore.create(run_dir, bench, sequence, metadata)
    lock = RunLock(run_dir)
    run_record.record_calibration_sources(store, sequence)
    store_orders(store, report.orders)
    instruments = wrap_instruments(instruments, bench, clock=clock, record=event_recorder(store),
                                   injector=injector)
    seq = Sequencer(bench, sequence, store, instruments, clock, twin,
                    progress_stream=progress_stream, hold_for_operator=hold_for_operator)
    return PreparedRun(run_dir, store, seq, bench, sequence, metadata, resumed=False,
                       lock=lock)


def store_orders(store: Any, orders: Any) -> None:
    """The preflight's visiting order of each acquire phase, stored with the new run (the
    ``steps`` table, :data:`sequences.phases.acquire.ORDER_STEP`): the phase, and a resume,
    visit in it instead of ordering again (:func:`sequences.phases.acquire.planned_visit`)."""
    from sequences.phases.acquire import ORDER_STEP, order_data

    for planned in orders:
        store.add_step(planned.phase, *ORDER_STEP, order_data(planned.order, planned.key))


def read_metadata(run_dir: Path) -> dict[str, Any]:
    from bsdf_instrument.config.yamlio import read_text

    path = Path(run_dir) / METADATA_FILE
    if not path.exists():
        raise ConfigurationError("not a run folder (no metadata.json)", file=str(run_dir),
                                 hint="give the folder `bsdf-bench run` printed")
    try:
        data = json.loads(read_text(path))  # size-capped, a regular file only
        if not isinstance(data, dict):
            raise ValueError(f"a JSON object is expected, got {type(data).__name__}")
    except ValueError as exc:
        raise ConfigurationError(f"unreadable run metadata: {exc}", file=str(path)) from exc
    from bsdf_instrument.store import refuse_surrogates

    refuse_surrogates(data, path)  # no log, store or export could write it
    return data


def stored_seed(metadata: Mapping[str, Any], run_dir: Path) -> int:
    """The twin seed a run recorded in metadata.json (0 when none was): a non-negative integer,
    else the folder is refused naming the file and the value."""
    seed = metadata.get("seed")
    if seed is None:
        return 0
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
        raise ConfigurationError(f"the stored twin seed must be a non-negative integer, got "
                                 f"{seed!r}", file=str(Path(run_dir) / METADATA_FILE),
                                 field="seed", value=seed,
                                 hint="restore metadata.json as the run wrote it")
    return seed


def prepare_resume(
    run_dir: str | Path,
    *,
    time_scale: float | None = None,
    progress_stream: IO[str] | None = None,
    injector: FaultInjector | None = None,
    hold_for_operator: bool = False,
    wal_merged: bool = False,
) -> PreparedRun:
    """Reopen a run folder; the sequencer will skip what the store says is done. Resuming a
    run ``paused`` for an operator is the operator's explicit action: the robot's protective
    stop is reset on connection. ``wal_merged``: accept a killed run whose WAL an SQLite tool
    merged into run.sqlite, once checked (:meth:`RunStore.open`)."""
    from bsdf_instrument.store import RunLock, RunStore, make_reserve, require_writable
    from sequences.faults import wrap_instruments
    from sequences.machine import Sequencer

    run_dir = Path(run_dir)
    if not (run_dir / "run.sqlite").exists():
        raise ConfigurationError("not a run folder (no run.sqlite)", file=str(run_dir),
                                 hint="give the folder `bsdf-bench run` printed")
    metadata = read_metadata(run_dir)
    require_writable(run_dir, "resume")
    seed = stored_seed(metadata, run_dir)
    lock = RunLock(run_dir)  # refuses a run another process is still driving
    try:
        store = RunStore.open(run_dir, wal_merged=wal_merged)
    except BaseException:
        lock.release()
        raise
    try:
        bench, sequence = _verified_files(run_dir, metadata, store)
    except BaseException:
        store.close()
        lock.release()
        raise
    try:  # what would fail only once connected (memory, radiometer range, characterisation file)
        from sequences.preflight import check_inputs

        check_inputs(bench, sequence)
        make_reserve(run_dir)  # space to record the outcome on a full disk (freed once, on need)
    except BaseException:
        store.close()
        lock.release()
        raise
    store.mark_in_use()
    if time_scale is None:
        time_scale = metadata.get("time_scale")
    clock, twin = _clock_and_twin(bench, seed, time_scale)
    instruments = wrap_instruments(build_instruments(bench, twin=twin, clock=clock), bench,
                                   clock=clock, record=event_recorder(store), injector=injector)
    seq = Sequencer(bench, sequence, store, instruments, clock, twin,
                    progress_stream=progress_stream, hold_for_operator=hold_for_operator,
                    resume_after=paused_for(store))
    return PreparedRun(run_dir, store, seq, bench, sequence, metadata, resumed=True,
                       done_before=done_before(store, sequence), lock=lock)


def done_before(store: Any, sequence: Any) -> dict[str, int]:
    """What a resume finds stored, per phase key: acquire's points; calibrate's verified fields
    (all of them once its table is stored); characterise's stored SMR and detector
    measurements. Phases with nothing stored are left out."""
    from sequences.machine import phase_refs

    done: dict[str, int] = {}
    for ref in phase_refs(sequence):
        if ref.kind == "acquire":
            n = len(store.done_indices(ref.key, ref.fields))
        elif ref.kind == "calibrate":
            n = (len(ref.fields) if store.load_calibration() is not None and ref.fields is not None
                 else len(store.steps(ref.key, "verify")))
        else:
            n = len(store.steps(ref.key))
        if n:
            done[ref.key] = n
    return done


def _existing_run(run_dir: Path) -> tuple[str, str]:
    """(message, hint) for ``run --out`` on a folder that holds a run: what works depends on its
    status (a finished run cannot be resumed; its results can be read)."""
    from bsdf_instrument.store import RunStore

    try:
        with RunStore.open(run_dir, read_only=True) as store:
            status = store.status
    except Exception:  # unreadable: say what the folder is without its status
        status = None
    if status == "finished":
        return ("this folder already holds a finished run",
                f"choose another --out for a new run; this one's results: `bsdf-bench report "
                f"{run_dir}`, `bsdf-bench export {run_dir}`")
    return (f"this folder already holds a run{f' ({status})' if status else ''}",
            f"continue it with `bsdf-bench resume {run_dir}` or choose another --out")


def _sequence_of(metadata: Mapping[str, Any]) -> str:
    """The sequence file a run was started from (its metadata), else ``SEQUENCE``."""
    seq = metadata.get("sequence")
    name = seq.get("file") if isinstance(seq, Mapping) else None
    return str(name) if isinstance(name, str) and name else "SEQUENCE"


def _verified_files(run_dir: Path, metadata: Mapping[str, Any], store: Any) -> tuple[Any, Any]:
    """The run folder's bench and sequence, refused (ConfigurationError) when the run is
    finished or they, a lent calibration or the stored points differ from what the run
    started with (:func:`sequences.run_record.verify_resume`)."""
    from bsdf_instrument.config import load_bench, load_sequence
    from sequences import run_record

    if store.status == "finished":
        raise ConfigurationError("this run is already finished", file=str(run_dir),
                                 hint=f"its results: `bsdf-bench report {run_dir}`, `bsdf-bench "
                                      f"export {run_dir}`; to measure again, `bsdf-bench run "
                                      f"{_sequence_of(metadata)} --out NEW_FOLDER`")
    # the copies' relative paths (extends, characterisation_file, calibration) start where the
    # originals were; a file they name that changed since changes the content and is refused
    bench = load_bench(run_dir / "bench.yaml",
                       relative_to=_original_folder(metadata, "bench", run_dir))
    sequence = load_sequence(run_dir / "sequence.yaml",
                             relative_to=_original_folder(metadata, "sequence", run_dir))
    run_record.verify_metadata(store, run_dir, metadata)  # the twin's seed and time scale
    run_record.verify_resume(store, run_dir, bench, sequence)
    return bench, sequence


def _original_folder(metadata: Mapping[str, Any], kind: str, run_dir: Path) -> Path:
    """The folder of the file a run was started with (``metadata[kind]["file"]``); a relative
    one (runs made before it was stored absolute) is taken from the working folder."""
    entry = metadata.get(kind)
    name = entry.get("file") if isinstance(entry, Mapping) else None
    if not isinstance(name, str) or not name:
        return run_dir
    path = Path(name)
    return (path if path.is_absolute() else Path.cwd() / path).parent


def paused_for(store: Any) -> str | None:
    """The fault kind a ``paused`` run waits for an operator about ("" if unknown), else None."""
    if store.status != "paused":
        return None
    needed = store.events("operator_needed")
    return str(needed[-1].get("fault") or "") if needed else ""


def execute(prepared: PreparedRun, *, console: IO[str] | None = sys.stderr,
            verbose: bool = False) -> RunOutcome:
    """Run the sequencer inside the run's logging; return the outcome and the summary.
    ``verbose``: the console shows the info events too (connections, transitions, reference)."""
    import logging

    try:
        return _execute(prepared, console, logging.INFO if verbose else logging.WARNING)
    finally:
        if prepared.lock is not None:
            prepared.lock.release()


def _execute(prepared: PreparedRun, console: IO[str] | None, console_level: int) -> RunOutcome:
    store = prepared.store
    seq = prepared.sequencer
    with logs.run_logging(prepared.run_dir, store.run_id, console=console,
                          console_level=console_level):
        log = logs.get_logger("sequences.runner")
        log.info("run_resumed" if prepared.resumed else "run_started",
                 run_dir=prepared.run_dir, sequence=prepared.sequence.name,
                 bench=prepared.bench.name, seed=prepared.metadata.get("seed"),
                 done_before=prepared.done_before or None)
        if getattr(store, "wal_merged", False):
            log.warning("wal_merged_accepted", db=str(prepared.run_dir / "run.sqlite"),
                        reason="resume --wal-merged: run.sqlite-wal was merged by another tool; "
                               "the file is intact and holds the last point the log records")
        store.record_event("run_resumed" if prepared.resumed else "run_started",
                           seed=prepared.metadata.get("seed"))
        seq.context.observe("run_resumed" if prepared.resumed else "run_started")
        state = seq.run()
        seq.context.observe("run_ended", state=state)  # before the store closes: live sinks
        summary = dict(seq.context.summary)
        summary["state"] = state
        if seq.error is not None:
            summary["error"] = str(seq.error)
        log.info("summary", **_json_safe(summary))
        store.close()
    return RunOutcome(prepared.run_dir, store.run_id, state, summary,
                      None if seq.error is None else str(seq.error))


def _json_safe(d: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(dict(d), default=logs.json_default))


@contextlib.contextmanager
def interrupt_aborts(seq: Sequencer, stream: IO[str] | None = None,
                     exit_now: Callable[[int], None] | None = None) -> Iterator[None]:
    """Ctrl-C, SIGTERM (``kill``) and SIGHUP (terminal closed, ssh dropped) abort the run
    through safing; a second signal exits at once (status 128 + signal number)."""
    import os
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits = 0
    out = stream if stream is not None else sys.stderr
    names = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
    if hasattr(signal, "SIGHUP"):
        names[signal.SIGHUP] = "SIGHUP"

    def handler(signum: int, frame: object) -> None:
        nonlocal hits
        hits += 1
        name = names.get(signal.Signals(signum), str(signum))
        with contextlib.suppress(OSError, ValueError):  # the terminal may be gone (SIGHUP)
            if hits == 1:
                out.write(f"\ninterrupt ({name}): aborting the run through safing "
                          "(Ctrl-C again to exit at once)\n")
            else:
                out.write("\ninterrupt: exiting now; robot and stage may still be moving\n")
            out.flush()
        if hits == 1:
            seq.abort(name)
        else:
            (exit_now or os._exit)(128 + int(signum))

    previous = {sig: signal.signal(sig, handler) for sig in names}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
