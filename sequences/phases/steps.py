"""The measurements characterise and calibrate store one by one as they make them (the store's
``steps`` table, :meth:`bsdf_instrument.store.RunStore.add_step`), so a resumed phase reloads
them and measures only the rest: resume at the granularity of one SMR, one detector angle, one
calibration try (docs/sequencer.md, Resume).

A step is ``(phase key, kind, key) → data``; the first stored stands (UNIQUE), and each one is
logged ``step_stored`` once it is committed (log.jsonl then never names a step the store lacks).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from drivers.errors import ConfigurationError
from sequences.phases.context import PhaseRef, RunContext

Steps = dict[tuple[str, str], Any]


def stored(ctx: RunContext, phase: PhaseRef) -> Steps:
    """The steps of ``phase`` this run holds, ``{(kind, key): data}`` in the order made."""
    return dict(ctx.store.steps(phase.key))


def store(ctx: RunContext, phase: PhaseRef, kind: str, key: str, data: Mapping[str, Any]
          ) -> None:
    """Store one step in its own transaction, then log it (debug ``step_stored``). A step
    already stored (another process on this run folder, which the run lock prevents, or a bug)
    keeps its first measurement and is logged ``step_already_stored``."""
    if ctx.store.add_step(phase.key, kind, key, dict(data)):
        ctx.log.debug("step_stored", kind=kind, key=key)
        ctx.observe("step_stored", phase=phase.key, kind=kind, key=key)  # live sinks (publish)
    else:
        ctx.log.warning("step_already_stored", kind=kind, key=key)


def refuse(ctx: RunContext, phase: PhaseRef, kind: str, key: str, why: str) -> ConfigurationError:
    """The error for a stored step that does not belong to this phase as the sequence defines
    it (an edited store): it would stand for a measurement never made."""
    return ConfigurationError(
        f"the {kind} step {key!r} stored for phase {phase.key} {why}",
        file=str(ctx.store.run_dir / "run.sqlite"), field=f"steps.{phase.key}.{kind}[{key}]",
        value=key, hint="the run's store and sequence disagree: restore them as they were, or "
                        "start a new run")


def refuse_unknown(ctx: RunContext, phase: PhaseRef, done: Steps,
                   expected: Iterable[tuple[str, str]]) -> None:
    """Refuse a stored step whose (kind, key) this phase never makes."""
    known = set(expected)
    for kind, key in done:
        if (kind, key) not in known:
            raise refuse(ctx, phase, kind, key, "is not a measurement this phase makes")
