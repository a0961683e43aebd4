"""What a phase step gets: the run's bench, store, instruments and clock, plus the results so far.

A phase step is a function ``step(ctx: RunContext, phase: PhaseRef) -> None``. It calls
``ctx.checkpoint()`` between actions (that is where pause and abort take effect), stores what it
measures through ``ctx.store`` as it goes, and leaves its results on ``ctx`` for later phases
(``characterisation``, ``calibration``) and for the closing summary (``ctx.summary``).

The phases do not know what they run on (bench, emulators or twin). What only a simulated bench
knows reaches a run through two hooks the bench's objects attach when the context is made
(``twin.attach_run(ctx)``, called if the ``twin`` object has it):

* ``observers``: callables ``observer(event, data) -> mapping or None``; a phase reports what it
  just did with :meth:`RunContext.observe` (``"s3_measured"`` after a tracker measurement of S3,
  ``"point_measured"`` after a radiometer reading) and stores what comes back beside its own
  measurement (the twin's ground truth: the true S3 placement, the true BSDF). On a real bench
  there is no observer and nothing is added. Once a point or a step is committed the phases
  report ``"point_stored"`` / ``"step_stored"``, and the runner ``"run_started"`` (or
  ``"run_resumed"``) and ``"run_ended"`` (the store still open): what ``run --publish``
  follows to emit the run's documents (:mod:`bsdf_instrument.facility.publish`).
* ``time_model``: ``(samples, nplc) -> BenchTimeModel``, the bench's time model for readings of
  that kind (the twin's own on the twin); without it the phases use the default model with the
  bench's arm (:func:`sequences.phases.bench_facts.time_model`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from drivers.clock import Clock
from drivers.interfaces import Instrument
from sequences.progress import ProgressBar


class Aborted(Exception):
    """Raised at a checkpoint after an abort request; the sequencer turns it into safing."""


#: ``observer(event, data)`` → what the bench adds to the phase's record (or None)
Observer = Callable[[str, Mapping[str, Any]], Mapping[str, Any] | None]


@dataclass(frozen=True)
class PhaseRef:
    """One phase of the sequence: ``key`` is unique in the run (``acquire``, ``acquire-2``)."""

    key: str
    kind: str
    index: int
    params: Mapping[str, Any]
    fields: Any  # (N, 4) rad ndarray or None


@dataclass
class RunContext:
    """Shared, mutable state of one run (owned by the sequencer's thread)."""

    bench: Any
    sequence: Any
    store: Any
    instruments: Mapping[str, Instrument]
    clock: Clock
    twin: Any
    log: Any
    checkpoint: Callable[[], None]
    progress: Callable[[str, int, int], ProgressBar]
    characterisation: Any = None
    calibration: Any = None
    reference: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    observers: list[Observer] = field(default_factory=list)
    time_model: Callable[[int, float], Any] | None = None

    def __post_init__(self) -> None:
        attach = getattr(self.twin, "attach_run", None)
        if callable(attach):
            attach(self)

    def observe(self, event: str, **data: Any) -> dict[str, Any]:
        """Tell the attached observers what just happened; what they return, merged (empty
        without observers)."""
        out: dict[str, Any] = {}
        for observer in self.observers:
            got = observer(event, data)
            if got:
                out.update(got)
        return out

    def instrument(self, role: str) -> Any:
        try:
            return self.instruments[role]
        except KeyError:
            from drivers.errors import ConfigurationError

            raise ConfigurationError(
                f"this phase needs a {role} but the bench file lists none",
                field=f"instruments.{role}",
                hint="add it to the bench file's instruments section",
            ) from None


class PhaseStep(Protocol):
    def __call__(self, ctx: RunContext, phase: PhaseRef) -> None: ...
