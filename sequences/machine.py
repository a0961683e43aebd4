"""The sequencer: a ``transitions`` state machine that runs the phases of a sequence file.

States: ``idle → connecting → characterising / calibrating / acquiring (in the file's order) →
safing → finished``, with ``paused`` (back to the phase it left) and the exits ``aborted`` and
``faulted``. Every exit passes through ``safing`` (robot and stage stopped, every instrument's
``safe()``), and the only way out of ``safing`` is ``settle`` to the outcome decided before it.

Threading: a plain :class:`transitions.Machine` driven from ONE thread, the one calling
:meth:`Sequencer.run`. Other threads (a GUI, a signal handler, a test) never fire triggers; they
post requests with :meth:`pause`, :meth:`resume` and :meth:`abort` (``threading.Event``), and the
run thread acts on them at the next ``checkpoint()``. A ``LockedMachine`` would hold its lock for
the whole of a long callback (transitions #225), so an abort would wait for the phase it is meant
to stop; with one owner thread there is no lock to wait for and the state sequence stays
deterministic, which resume relies on. :meth:`abort` also stops robot and stage at once from a
helper thread, so a long move does not run to its end.

Faults: an exception out of a phase is caught by the run loop, which jumps to ``safing`` with
``machine.set_state`` (no callbacks, so a failing ``on_exit`` cannot recurse: transitions #616)
rather than firing a transition from ``on_exception``.

Operator-needed conditions (:class:`sequences.faults.OperatorNeeded`: a protective stop, a beam
that stays broken) take the phase state through ``hold → safing → settle → paused``; the run
then continues only after an explicit operator action: :meth:`Sequencer.resume` when the run was
built with ``hold_for_operator=True``, else the run returns ``paused`` (store status ``paused``)
and ``bsdf-bench resume RUN_DIR`` continues it (``resume_after`` = the kind of fault it paused
for: the robot's stop is reset on connection and the recovery recorded). Either way the
interrupted phase is started again and skips what the store holds.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from drivers.clock import Clock
from drivers.errors import BenchError
from drivers.interfaces import Instrument
from sequences import lazy
from sequences.faults import OperatorNeeded
from sequences.phases.context import Aborted, PhaseRef, PhaseStep, RunContext
from sequences.progress import ProgressBar

# transitions is imported by the Sequencer, the run's logging (structlog) on first use:
# phase_refs and the tables serve the preflight (`run --dry-run`) without them
if TYPE_CHECKING:
    from transitions import EventData

    from sequences import logs
else:
    logs = lazy.module("sequences.logs")

logging.getLogger("transitions").setLevel(logging.WARNING)

PHASE_STATES: dict[str, str] = {
    "characterise": "characterising",
    "calibrate": "calibrating",
    "acquire": "acquiring",
}
OUTCOMES = ("finished", "aborted", "faulted")
STATES = ["idle", "connecting", *PHASE_STATES.values(), "paused", "safing", *OUTCOMES]
_WORKING = ["connecting", *PHASE_STATES.values()]
_MOVERS = ("robot", "stage")
_SAFING_ORDER = ("robot", "stage", "tracker", "radiometer")


def transition_table() -> list[dict[str, Any]]:
    """The machine's transitions (also drawn by ``bsdf-bench sequence diagram``)."""
    table: list[dict[str, Any]] = [
        {"trigger": "connect", "source": "idle", "dest": "connecting"},
    ]
    for kind, state in PHASE_STATES.items():
        table.append({"trigger": kind, "source": _WORKING, "dest": state})
    table.append({"trigger": "pause", "source": list(PHASE_STATES.values()), "dest": "paused"})
    for state in PHASE_STATES.values():
        table.append({"trigger": "resume", "source": "paused", "dest": state,
                      "conditions": f"paused_in_{state}"})
    table.append({"trigger": "finish", "source": _WORKING, "dest": "safing"})
    table.append({"trigger": "abort", "source": ["idle", *_WORKING, "paused"], "dest": "safing"})
    # an operator-needed fault: through safing to paused (resume goes back to the phase)
    table.append({"trigger": "hold", "source": list(PHASE_STATES.values()), "dest": "safing"})
    table.append({"trigger": "settle", "source": "safing", "dest": "paused",
                  "conditions": "outcome_paused"})
    for outcome in OUTCOMES:
        table.append({"trigger": "settle", "source": "safing", "dest": outcome,
                      "conditions": f"outcome_{outcome}"})
    return table


class MachineModel:
    """The object ``transitions`` decorates: state, outcome and the state a pause left."""

    def __init__(self) -> None:
        self.state = "idle"
        self.outcome: str | None = None
        self.paused_from: str | None = None

    # conditions (named in transition_table)
    def paused_in_characterising(self, event: object = None) -> bool:
        return self.paused_from == "characterising"

    def paused_in_calibrating(self, event: object = None) -> bool:
        return self.paused_from == "calibrating"

    def paused_in_acquiring(self, event: object = None) -> bool:
        return self.paused_from == "acquiring"

    def outcome_finished(self, event: object = None) -> bool:
        return self.outcome == "finished"

    def outcome_aborted(self, event: object = None) -> bool:
        return self.outcome == "aborted"

    def outcome_faulted(self, event: object = None) -> bool:
        return self.outcome == "faulted"

    def outcome_paused(self, event: object = None) -> bool:
        return self.outcome == "paused"


class _LeftPaused(Exception):
    """The run stops in ``paused`` for an operator (no in-process hold): resume it later."""


def mermaid_diagram() -> str:
    """The machine as a mermaid ``stateDiagram-v2`` (no graphviz needed)."""
    from transitions.extensions import GraphMachine

    model = MachineModel()
    GraphMachine(model=model, states=STATES, transitions=transition_table(), initial="idle",
                 auto_transitions=False, graph_engine="mermaid", show_conditions=True,
                 title="bsdf-bench sequencer")
    text = model.get_graph().draw(None)  # type: ignore[attr-defined]
    # transitions 0.9.3 emits "Class x s_active"; mermaid's keyword is lower-case "class".
    lines = [line.replace("Class ", "class ", 1) if line.lstrip().startswith("Class ") else line
             for line in str(text).splitlines()]
    return "\n".join(lines) + "\n"


def phase_refs(sequence: Any) -> list[PhaseRef]:
    """The sequence's phases with run-unique keys: the second ``acquire`` is ``acquire-2``."""
    seen: dict[str, int] = {}
    refs = []
    for i, spec in enumerate(sequence.phases):
        seen[spec.kind] = seen.get(spec.kind, 0) + 1
        n = seen[spec.kind]
        key = getattr(spec, "label", None) or (spec.kind if n == 1 else f"{spec.kind}-{n}")
        refs.append(PhaseRef(key=key, kind=spec.kind, index=i, params=dict(spec.params or {}),
                             fields=spec.fields))
    return refs


def default_steps() -> dict[str, PhaseStep]:
    from sequences.phases import acquire, calibrate, characterise

    return {"characterise": characterise.run, "calibrate": calibrate.run, "acquire": acquire.run}


class Sequencer:
    """Runs a sequence on a bench, storing everything in ``store`` as it is measured.

    ``steps`` maps phase kinds to step functions (defaults: :mod:`sequences.phases`); tests pass
    fakes. ``progress_stream`` receives the per-phase progress bars (None: no bars).
    """

    def __init__(
        self,
        bench: Any,
        sequence: Any,
        store: Any,
        instruments: Mapping[str, Instrument],
        clock: Clock,
        twin: Any = None,
        *,
        steps: Mapping[str, PhaseStep] | None = None,
        progress_stream: Any = None,
        hold_for_operator: bool = False,
        resume_after: str | None = None,
    ) -> None:
        from transitions import Machine

        self.bench = bench
        self.sequence = sequence
        self.store = store
        self.instruments = dict(instruments)
        self.clock = clock
        self.twin = twin
        self.steps = dict(steps) if steps is not None else default_steps()
        self.progress_stream = progress_stream
        self.log = logs.get_logger("sequences.machine")
        self.model = MachineModel()
        self.machine = Machine(
            model=self.model, states=STATES, transitions=transition_table(), initial="idle",
            auto_transitions=False, send_event=True,
            after_state_change=self._after_state_change,
        )
        self._abort = threading.Event()
        self._pause = threading.Event()
        self._wake = threading.Event()
        self._operator = threading.Event()
        self.hold_for_operator = hold_for_operator
        self.resume_after = resume_after
        self.held: OperatorNeeded | None = None
        self.abort_reason: str | None = None
        self.error: BaseException | None = None
        self.context = RunContext(
            bench=bench, sequence=sequence, store=store, instruments=self.instruments,
            clock=clock, twin=twin, log=self.log, checkpoint=self.checkpoint,
            progress=self._progress,
        )
        for kind in {ref.kind for ref in phase_refs(sequence)}:
            if kind not in self.steps:
                from drivers.errors import ConfigurationError

                raise ConfigurationError(f"no step for phase kind {kind!r}", field="phases",
                                         value=kind, hint=f"known: {', '.join(self.steps)}")

    # --- requests from any thread ------------------------------------------------------------
    @property
    def state(self) -> str:
        return str(self.model.state)

    def pause(self) -> None:
        """Ask the run to pause at its next checkpoint (between moves/points)."""
        self._pause.set()

    def resume(self) -> None:
        """Let a paused run continue (also the operator's action after an operator-needed
        pause: the robot's protective stop is then reset)."""
        self._pause.clear()
        self._operator.set()
        self._wake.set()

    def abort(self, reason: str = "operator request") -> None:
        """Ask the run to stop: motion is stopped now, the run goes through safing to aborted."""
        if self._abort.is_set():
            return
        self.abort_reason = reason
        self._abort.set()
        self._wake.set()
        if self.state not in ("idle", "safing", *OUTCOMES):
            logs.start_thread(self._stop_motion, name="abort-stop")

    # --- used by phases ----------------------------------------------------------------------
    def checkpoint(self) -> None:
        """Act on pause/abort requests; phases call this between actions."""
        if self._abort.is_set():
            raise Aborted(self.abort_reason or "abort")
        if not self._pause.is_set() or self.state not in PHASE_STATES.values():
            return  # a pause asked outside a phase takes effect at the phase's first checkpoint
        left = self.state
        self.model.paused_from = left
        self.model.trigger("pause")
        self.store.set_status("paused")
        while self._pause.is_set() and not self._abort.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
        if self._abort.is_set():
            raise Aborted(self.abort_reason or "abort")
        self.model.trigger("resume")
        self.model.paused_from = None
        self.store.set_status("running")

    def _progress(self, label: str, total: int, done: int = 0) -> ProgressBar:
        return ProgressBar(label, total, stream=self.progress_stream, done=done,
                           report=lambda state: self.log.debug("progress", **state))

    # --- the run -----------------------------------------------------------------------------
    def run(self) -> str:
        """Run every phase in order; returns the final state (finished, aborted or faulted)."""
        if self.state != "idle":
            raise RuntimeError(f"a sequencer runs once; it is {self.state}")
        try:
            self.checkpoint()
            self.model.trigger("connect")
            self.store.set_status("running")
            self._connect_instruments()
            for ref in phase_refs(self.sequence):
                self.checkpoint()
                self.model.trigger(ref.kind)
                with logs.bound(phase=ref.key):
                    self.log.info("phase_started", kind=ref.kind, index=ref.index)
                    self.store.record_event("phase_started", phase=ref.key)
                    self._run_phase(ref)
                    self.checkpoint()
                    self.log.info("phase_done", kind=ref.kind)
                    self.store.record_event("phase_done", phase=ref.key)
            self.model.outcome = "finished"
            self.model.trigger("finish")
        except _LeftPaused:
            return self._end_paused()
        except (KeyboardInterrupt, Exception) as exc:  # Aborted, a fault, Ctrl-C: all safed
            self._decide_end(exc)
        return self._end()

    def _decide_end(self, exc: BaseException) -> None:
        """Abort or fault for ``exc`` and enter safing; never raises, so safing always follows
        (a store or a log that cannot be written must not skip it)."""
        try:
            if isinstance(exc, Aborted | KeyboardInterrupt):
                self._enter_abort(str(exc) or "keyboard interrupt")
            elif self._abort.is_set():
                # a move stopped by the abort raises; that is the abort, not a fault
                self.log.info("stopped_by_abort", error=str(exc))
                self._enter_abort(self.abort_reason or "abort")
            else:
                self._enter_fault(exc)
        except Exception as again:
            if self.model.outcome is None:
                self.error, self.model.outcome = exc, "faulted"
            self.log.error("end_handling_failed", error=str(again))
        if self.state != "safing":
            self.machine.set_state("safing", model=self.model)

    def _end(self) -> str:
        """Safe, settle, close, then record the outcome (the store frees its space reserve for
        it on a full disk) and the run's end with the roles that were safed."""
        safed = self._safe_instruments()
        try:
            self.model.trigger("settle")
        except Exception as exc:
            self.log.error("settle_failed", error=str(exc))
            self.machine.set_state(self.model.outcome or "faulted", model=self.model)
        self._close_instruments()
        try:
            self.store.set_status(self.state)
        except Exception as exc:
            self.log.error("status_not_stored", error=str(exc))
        error = None if self.error is None else str(self.error)
        self._record_event_quietly("run_ended", state=self.state, reason=self.abort_reason,
                                   error=error, safed=safed)
        self.log.info("run_ended", state=self.state, reason=self.abort_reason, error=error,
                      safed=safed)
        return self.state

    # --- operator-needed pauses --------------------------------------------------------------
    def _run_phase(self, ref: PhaseRef) -> None:
        """The phase step, started again after each operator-needed pause is resumed."""
        while True:
            try:
                self.steps[ref.kind](self.context, ref)
                return
            except OperatorNeeded as exc:
                if self._abort.is_set():
                    raise Aborted(self.abort_reason or "abort") from exc
                self._hold(exc)

    def _hold(self, exc: OperatorNeeded) -> None:
        """Safe the bench and pause; return once the operator resumed (in-process hold)."""
        self.held = exc
        self._operator.clear()
        self.model.paused_from = self.state
        self.model.outcome = "paused"
        self.log.warning("operator_needed", fault=exc.kind, instrument=exc.instrument,
                         error=str(exc))
        self._record_event_quietly("operator_needed", fault=exc.kind, instrument=exc.instrument,
                                   error=str(exc))
        self.model.trigger("hold")
        self._safe_instruments()
        self.model.trigger("settle")
        self.store.set_status("paused")
        guard = getattr(self.context, "guard", None)
        if guard is not None:  # the robot may have stopped part-way: ask again before moving
            guard.beta = guard.flange = None
        if not self.hold_for_operator:
            raise _LeftPaused(str(exc))
        while not self._operator.is_set() and not self._abort.is_set():
            self._wake.wait(0.05)
            self._wake.clear()
        if self._abort.is_set():
            raise Aborted(self.abort_reason or "abort")
        self._operator_cleared(exc.kind)
        self.model.outcome = None
        self.model.trigger("resume")
        self.model.paused_from = None
        self.held = None
        self.store.set_status("running")

    def _operator_cleared(self, kind: str | None) -> None:
        """After the operator's resume: reset the robot's stop and power it again."""
        robot = self.instruments.get("robot")
        if robot is not None and robot.connected:
            fault = robot.fault()  # type: ignore[attr-defined]
            if fault:
                robot.reset_fault()  # type: ignore[attr-defined]
                robot.power_on()  # type: ignore[attr-defined]
                self.log.info("robot_fault_reset", fault=str(fault), by="operator resume")
        self.log.info("operator_resumed", fault=kind)
        self._record_event_quietly("operator_resumed", fault=kind)
        if kind is not None:
            self._record_event_quietly("fault_recovered", fault=kind, action="operator resume")

    def _end_paused(self) -> str:
        """Close the instruments (already safed) and leave the run resumable in ``paused``."""
        self._close_instruments()
        self._record_event_quietly("run_ended", state=self.state, reason="operator needed",
                                   error=str(self.held))
        self.log.info("run_ended", state=self.state, reason="operator needed",
                      error=str(self.held))
        return self.state

    def _enter_abort(self, reason: str) -> None:
        self.abort_reason = self.abort_reason or reason
        self.model.outcome = "aborted"
        self.log.warning("aborting", reason=self.abort_reason, state=self.state)
        if self.state == "safing":
            return
        try:
            self.model.trigger("abort")
        except Exception as exc:
            self._jump_to_safing(exc)

    def _enter_fault(self, exc: BaseException) -> None:
        self.error = exc
        self.model.outcome = "faulted"
        level = "error"
        detail = {"error": str(exc), "error_type": type(exc).__name__, "state": self.state}
        if isinstance(exc, BenchError):
            self.log.error("fault", **detail)
        else:
            self.log.error("fault", exc_info=exc, **detail)
        self._jump_to_safing(exc, level=level)

    def _jump_to_safing(self, exc: BaseException, level: str = "error") -> None:
        source = self.state
        self.machine.set_state("safing", model=self.model)
        self.log.log(getattr(logging, level.upper()), "state", state="safing", source=source,
                     trigger="set_state", error=str(exc))
        self._record_event_quietly("state", state="safing", source=source, trigger="set_state")

    def _after_state_change(self, event: EventData) -> None:
        source = event.transition.source if event.transition else None
        self.log.info("state", state=self.state, source=source, trigger=event.event.name)
        self.store.record_event("state", state=self.state, source=source,
                                trigger=event.event.name)

    def _record_event_quietly(self, kind: str, **data: Any) -> None:
        try:
            self.store.record_event(kind, **data)
        except Exception as exc:
            self.log.error("event_not_stored", kind=kind, error=str(exc))

    # --- instruments -------------------------------------------------------------------------
    def _connect_instruments(self) -> None:
        for role, inst in self.instruments.items():
            self.checkpoint()
            with logs.bound(instrument=role):
                identity = inst.connect()
                self.log.info("connected", identity=str(identity), address=inst.address)
                self.store.record_event("connected", instrument=role, identity=str(identity))
        tracker = self.instruments.get("tracker")
        if tracker is not None:
            tracker.initialise()  # type: ignore[attr-defined]
        robot = self.instruments.get("robot")
        if robot is not None:
            robot.power_on()  # type: ignore[attr-defined]
            if self.resume_after is not None:  # this run was paused for an operator
                self._operator_cleared(self.resume_after or None)
        stage = self.instruments.get("stage")
        if stage is not None:
            stage.home()  # type: ignore[attr-defined]
        self.log.info("instruments_ready", roles=sorted(self.instruments))

    def _stop_motion(self) -> None:
        for role in _MOVERS:
            inst = self.instruments.get(role)
            if inst is None or not inst.connected:
                continue
            try:
                inst.stop()  # type: ignore[attr-defined]
                self.log.info("motion_stopped", instrument=role, by="abort")
            except Exception as exc:
                self.log.warning("stop_failed", instrument=role, error=str(exc))

    def _safe_instruments(self) -> list[str]:
        """Stop robot and stage and leave every instrument safe; never raises. Returns the
        roles safed without an error (those not connected count: they cannot move)."""
        self.log.info("safing_started", outcome=self.model.outcome)
        roles = [r for r in _SAFING_ORDER if r in self.instruments]
        roles += [r for r in self.instruments if r not in roles]
        safed: list[str] = []
        for role in roles:
            inst = self.instruments[role]
            with logs.bound(instrument=role):
                if not inst.connected:
                    self.log.info("safing_skipped", reason="not connected")
                    safed.append(role)
                    continue
                moving: bool | None = None
                try:
                    if role in _MOVERS:
                        inst.stop()  # type: ignore[attr-defined]
                    inst.safe()
                    if role in _MOVERS:
                        moving = bool(inst.is_moving())  # type: ignore[attr-defined]
                    self.log.info("safed", moving=moving)
                    safed.append(role)
                except Exception as exc:
                    self.log.error("safing_failed", error=str(exc), error_type=type(exc).__name__)
        self._record_event_quietly("safed", roles=roles, outcome=self.model.outcome)
        return safed

    def _close_instruments(self) -> None:
        for role, inst in self.instruments.items():
            if not inst.connected:
                continue
            try:
                inst.close()
            except Exception as exc:
                self.log.warning("close_failed", instrument=role, error=str(exc))
