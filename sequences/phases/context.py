"""What a phase step gets: the run's bench, store, instruments and clock, plus the results so far.

A phase step is a function ``step(ctx: RunContext, phase: PhaseRef) -> None``. It calls
``ctx.checkpoint()`` between actions (that is where pause and abort take effect), stores what it
measures through ``ctx.store`` as it goes, and leaves its results on ``ctx`` for later phases
(``characterisation``, ``calibration``) and for the closing summary (``ctx.summary``).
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
