"""Fault policies: each instrument of a run is wrapped in a :class:`PolicyProxy` that applies the
bench file's ``instruments.<role>.faults`` policy to what the driver raises, and logs every fault
and recovery as an event (run store and log.jsonl).

=====================  ===========================================================================
fault                  policy (defaults; see docs/reliability.md)
=====================  ===========================================================================
tracker beam break     discard the shot, re-acquire and re-measure, up to ``beam_break_retries``
                       times; then :class:`OperatorNeeded` (safing, pause, resumable)
robot protective stop  :class:`OperatorNeeded` (``protective_stop: pause``): safing, pause; the
                       run continues only after an explicit operator action (``resume``)
lost connection,       close, wait ``reconnect_backoff_s[k]`` on the run's clock, reconnect, replay
timeout, bad reply     the set-up calls (initialise, power_on, configure), call again; after
                       ``reconnect_attempts`` the error propagates: fault. A bad reply is a
                       driver's ProtocolError or a non-finite value in a returned measurement
                       (checked here for every driver): a garbled stream is resynchronised by
                       reconnecting
radiometer overflow    ``range_up``: the next range up, read again (auto range: read again once)
=====================  ===========================================================================

Motion, measurement and reading calls are idempotent (absolute targets, fresh readings), so a call
that failed is simply made again. ``stop``, ``safe`` and ``close`` are never retried nor injected:
safing must do what it is asked at once.

:class:`FaultInjector` (soak and tests) injects random faults *through the same paths a real fault
takes*: it arms the twin back ends' hooks (beam break, protective stop, overflow) or raises the
:class:`~drivers.errors.TransportError` / :class:`~drivers.errors.InstrumentTimeout` a real driver
raises for a dropped connection or a reply slower than ``call_timeout_s``.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.clock import Clock
from drivers.errors import (
    BeamBroken,
    BenchError,
    InstrumentTimeout,
    ProtectiveStop,
    ProtocolError,
    RadiometerOverflow,
    TransportError,
)
from drivers.interfaces import Pose, RadiometerReading, TrackerPoint

#: Keithley 6485 current ranges (A), the overflow policy's ladder when the driver gives none
RADIOMETER_RANGES_A = (2e-9, 2e-8, 2e-7, 2e-6, 2e-5, 2e-4, 2e-3, 2e-2)
#: calls never retried nor injected (safing and shutdown)
PASS_THROUGH = frozenset({"stop", "safe", "close"})
#: calls re-made after a reconnection, in this order, with their last arguments
SETUP_CALLS = ("initialise", "power_on", "configure")
INJECTABLE = ("beam_break", "protective_stop", "overflow", "drop", "slow")
#: the fault kind an injected fault is recorded as (the kind its recovery is recorded as)
RECORDED_AS = {"drop": "connection", "slow": "timeout"}

Recorder = Callable[..., None]


class OperatorNeeded(BenchError):
    """The run must pause for an operator action (clear the beam path, release a protective
    stop); the sequencer safes the bench, pauses, and continues only on ``resume``."""

    def __init__(self, message: str, *, kind: str, instrument: str, hint: str | None = None):
        self.kind = kind
        self.instrument = instrument
        super().__init__(f"{instrument}: {message}", hint=hint)


@dataclass(frozen=True)
class FaultPolicy:
    """One instrument's policy (file form ``instruments.<role>.faults``)."""

    beam_break_retries: int = 3
    reconnect_attempts: int = 3
    reconnect_backoff_s: tuple[float, ...] = (1.0, 2.0, 4.0)
    call_timeout_s: float = 10.0
    overflow: str = "range_up"
    protective_stop: str = "pause"

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any] | None) -> FaultPolicy:
        """From the validated file form (the bench schema checked types and ranges)."""
        d = dict(d or {})
        if "reconnect_backoff_s" in d:
            d["reconnect_backoff_s"] = tuple(float(x) for x in d["reconnect_backoff_s"])
        return cls(**d)

    def backoff(self, attempt: int) -> float:
        """Wait before reconnection ``attempt`` (0-based); the last value repeats."""
        b = self.reconnect_backoff_s
        return float(b[min(attempt, len(b) - 1)]) if b else 0.0


def policies(bench: Any) -> dict[str, FaultPolicy]:
    """Every role's policy from a :class:`~bsdf_instrument.config.BenchConfig`."""
    return {role: FaultPolicy.from_mapping(getattr(spec, "faults", None))
            for role, spec in bench.instruments.items()}


# --- injection -------------------------------------------------------------------------------
#: the calls that start a robot move (a started move's protective stop surfaces at wait_move)
ROBOT_MOVES = ("move_to", "start_move")


@dataclass
class FaultInjector:
    """Random faults at the given per-call rates (``KIND -> probability``), seeded.

    ``beam_break`` before a tracker measurement, ``protective_stop`` before a robot move
    (:data:`ROBOT_MOVES`),
    ``overflow`` before a radiometer reading (through the twin back ends' ``inject`` hooks);
    ``drop`` (TransportError, the connection closed) and ``slow`` (the clock waits the call
    timeout, then InstrumentTimeout) before any call. ``counts`` tallies what was injected.
    """

    rates: Mapping[str, float]
    seed: int = 0
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = set(self.rates) - set(INJECTABLE)
        if unknown:
            from drivers.errors import ConfigurationError

            raise ConfigurationError(f"unknown fault kind(s) {sorted(unknown)}",
                                     field="--fault-rate", value=sorted(unknown),
                                     hint=f"known: {', '.join(INJECTABLE)}")
        self._rng = random.Random(self.seed)

    def _hit(self, kind: str) -> bool:
        p = float(self.rates.get(kind, 0.0))
        return p > 0 and self._rng.random() < p

    def before(self, proxy: PolicyProxy, method: str) -> None:
        """Maybe inject a fault into the call about to be made."""
        inner, role = proxy.inner, proxy.role
        armed: str | None = None
        if role == "tracker" and method == "measure" and self._hit("beam_break"):
            hook = getattr(inner, "inject_beam_break", None)
            if hook is not None:
                hook(1)
                armed = "beam_break"
        elif (role == "robot" and method in ROBOT_MOVES
              and self._hit("protective_stop")):
            if hasattr(inner, "inject"):
                inner.inject("protective_stop")
                armed = "protective_stop"
        elif (role == "radiometer" and method == "read" and hasattr(inner, "inject")
              and self._hit("overflow")):
            inner.inject("overflow")
            armed = "overflow"
        if armed:
            self._count(proxy, armed, method)
            return
        if method == "connect":
            return
        if self._hit("drop"):
            self._count(proxy, "drop", method)
            with contextlib.suppress(Exception):  # a dropped link may not close cleanly
                inner.close()
            raise TransportError("connection dropped (injected)", instrument=role,
                                 address=getattr(inner, "address", None))
        if self._hit("slow"):
            self._count(proxy, "slow", method)
            proxy.clock.sleep(proxy.policy.call_timeout_s)
            raise InstrumentTimeout(f"no reply within {proxy.policy.call_timeout_s:g} s "
                                    "(injected slow reply)", instrument=role,
                                    address=getattr(inner, "address", None))

    def _count(self, proxy: PolicyProxy, kind: str, method: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        proxy.record("fault_injected", fault=RECORDED_AS.get(kind, kind), call=method)


# --- the proxy -------------------------------------------------------------------------------
class PolicyProxy:
    """An instrument with its fault policy applied; every other attribute is the driver's."""

    def __init__(self, role: str, inner: Any, policy: FaultPolicy, *, clock: Clock,
                 record: Recorder | None = None, injector: FaultInjector | None = None) -> None:
        self.role = role
        self.inner = inner
        self.policy = policy
        self.clock = clock
        self._record = record
        self.injector = injector
        self._setup: dict[str, tuple[tuple[Any, ...], dict[str, Any]]] = {}
        self._range: float | None = None

    def record(self, event: str, **data: Any) -> None:
        """An event (``fault``, ``fault_recovered``, ``fault_injected``) with the fault kind in
        ``fault``, into the run's recorder."""
        if self._record is not None:
            self._record(event, instrument=self.role, **data)

    def __repr__(self) -> str:
        return f"PolicyProxy({self.role}, {self.inner!r})"

    # the Instrument attributes the sequencer reads directly
    @property
    def connected(self) -> bool:
        return bool(self.inner.connected)

    @property
    def address(self) -> str:
        return str(self.inner.address)

    @property
    def name(self) -> str:
        return str(self.inner.name)

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.inner, name)
        if name.startswith("_") or name in PASS_THROUGH or not callable(attr):
            return attr

        def call(*args: Any, **kwargs: Any) -> Any:
            return self._call(name, attr, args, kwargs)

        return call

    def _call(self, method: str, fn: Callable[..., Any], args: tuple[Any, ...],
              kwargs: dict[str, Any]) -> Any:
        if method in SETUP_CALLS:
            self._setup[method] = (args, dict(kwargs))
        if method == "configure" and "range_a" in kwargs:
            self._range = kwargs["range_a"]
        reconnects = beam = ranged = 0
        pending: list[tuple[str, int]] = []
        while True:
            try:
                if self.injector is not None:
                    self.injector.before(self, method)
                out = fn(*args, **kwargs)
                check_reply(self.role, method, out)
            except (TransportError, ProtocolError) as exc:  # also InstrumentTimeout
                kind = ("timeout" if isinstance(exc, InstrumentTimeout) else "bad_reply"
                        if isinstance(exc, ProtocolError) else "connection")
                if reconnects >= self.policy.reconnect_attempts:
                    self.record("fault", fault=kind, call=method, action="give up: fault",
                                attempts=reconnects, error=str(exc))
                    raise
                self._reconnect(method, kind, reconnects, exc)
                reconnects += 1
                pending.append((kind, reconnects))
                continue
            except BeamBroken as exc:
                beam += 1
                if beam > self.policy.beam_break_retries:
                    self.record("fault", fault="beam_break", call=method,
                                action="pause for the operator", attempts=beam, error=str(exc))
                    raise OperatorNeeded(
                        f"the beam broke {beam} times in a row measuring {args[0] if args else ''}",
                        kind="beam_break", instrument=self.role,
                        hint="clear the line of sight to the reflector, then resume") from exc
                self.record("fault", fault="beam_break", call=method,
                            action="discard, re-acquire, re-measure", attempt=beam,
                            error=str(exc))
                pending.append(("beam_break", beam))
                continue
            except ProtectiveStop as exc:
                self.record("fault", fault="protective_stop", call=method,
                            action="safing, pause" if self.policy.protective_stop == "pause"
                            else "fault", error=str(exc))
                if self.policy.protective_stop != "pause":
                    raise
                raise OperatorNeeded(str(exc), kind="protective_stop", instrument=self.role,
                                     hint="make the cell safe, release the stop on the robot, "
                                          "then `bsdf-bench resume RUN_DIR`") from exc
            except RadiometerOverflow as exc:
                nxt = self._range_up(exc, ranged)
                ranged += 1
                pending.append(("overflow", ranged))
                self.record("fault", fault="overflow", call=method,
                            action=f"range {'auto' if nxt is None else f'{nxt:g} A'}, read again",
                            error=str(exc))
                continue
            for kind, attempts in pending:
                self.record("fault_recovered", fault=kind, call=method, attempts=attempts)
            return out

    def _reconnect(self, method: str, kind: str, attempt: int, exc: BaseException) -> None:
        wait = self.policy.backoff(attempt)
        self.record("fault", fault=kind, call=method, action=f"reconnect after {wait:g} s",
                    attempt=attempt + 1, error=str(exc))
        self.clock.sleep(wait)
        with contextlib.suppress(Exception):  # the link is already broken
            self.inner.close()
        try:
            self.inner.connect()
            for name in SETUP_CALLS:
                if name in self._setup:
                    a, kw = self._setup[name]
                    getattr(self.inner, name)(*a, **kw)
        except TransportError as again:
            self.record("fault", fault=kind, call="connect", action="reconnect failed",
                        error=str(again))

    def _range_up(self, exc: RadiometerOverflow, done: int) -> float | None:
        if self.policy.overflow != "range_up":
            raise exc
        if self._range is None:
            if done >= 1:  # auto range overflowed twice: the signal is beyond every range
                raise exc
            return None
        ranges = getattr(self.inner, "ranges_a", None) or RADIOMETER_RANGES_A
        above = [r for r in sorted(ranges) if r > float(self._range) * (1 + 1e-9)]
        if not above:
            raise exc
        nxt = above[0]
        args, kw = self._setup.get("configure", ((), {}))
        self.inner.configure(**{**kw, "range_a": nxt})
        self._range = nxt
        self._setup["configure"] = (args, {**kw, "range_a": nxt})
        return nxt


def check_reply(role: str, method: str, out: Any) -> None:
    """A returned measurement must be finite: NaN/inf coordinates, currents, poses or angles are
    a ProtocolError (a corrupted reply), never a number the run goes on with."""
    values: list[Any] = []
    if isinstance(out, TrackerPoint):
        values = [out.xyz]
    elif isinstance(out, RadiometerReading):
        values = [out.mean, out.std]
    elif isinstance(out, Pose):
        values = [out.rotation, out.translation]
    elif isinstance(out, float) and method in ("move_to", "position", "wait"):
        values = [out]
    for v in values:
        if not np.all(np.isfinite(np.asarray(v, float))):
            raise ProtocolError(f"{method} returned a non-finite value ({out!r})",
                                instrument=role, hint="a corrupted reply; check the link")


def wrap_instruments(instruments: Mapping[str, Any], bench: Any, *, clock: Clock,
                     record: Recorder | None = None, injector: FaultInjector | None = None
                     ) -> dict[str, Any]:
    """Every instrument in a :class:`PolicyProxy` with its bench policy."""
    pol = policies(bench)
    return {role: PolicyProxy(role, inst, pol.get(role, FaultPolicy()), clock=clock,
                              record=record, injector=injector)
            for role, inst in instruments.items()}
