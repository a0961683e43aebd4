"""Actions the phases share: measure SMRs (averaged, retried on beam breaks), move the robot and
the stage with a checkpoint around each move, and the park pose used for the source reference."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.frames import Frame
from drivers.errors import BeamBroken, ConfigurationError, MeasurementError
from drivers.interfaces import Pose
from sequences import logs
from sequences.phases.context import RunContext

Arr = NDArray[np.float64]
BEAM_RETRIES = 3
#: where the sample goes for the source reference when the bench is not the twin: the home pose
#: shifted along S1's +z (the twin's default); a bench file cannot name it yet (see docs).
DEFAULT_PARK_SHIFT_M = (0.0, 0.0, 0.6)


@dataclass(frozen=True)
class SmrMeasurement:
    """Averaged tracker coordinates (N,3) of named SMRs and the per-coordinate 1σ of one shot."""

    names: tuple[str, ...]
    points: Arr
    sigma_m: float


def measure_smrs(ctx: RunContext, names: Sequence[str], near: Arr, samples: int) -> SmrMeasurement:
    """Measure each SMR ``samples`` times (pointing at ``near``) and average.

    A broken beam is retried up to :data:`BEAM_RETRIES` times per shot (a person walking through
    the beam is routine); after that the BeamBroken error stops the phase.
    """
    tracker = ctx.instrument("tracker")
    pts = np.empty((len(names), 3))
    stds: list[float] = []
    for k, name in enumerate(names):
        shots = []
        for _ in range(int(samples)):
            for attempt in range(BEAM_RETRIES + 1):
                ctx.checkpoint()
                try:
                    p = tracker.measure(name, near=near[k])
                    break
                except BeamBroken as exc:
                    if attempt == BEAM_RETRIES:
                        raise
                    ctx.log.warning("beam_broken_retry", instrument="tracker", smr=name,
                                    attempt=attempt + 1, error=str(exc))
            shots.append(np.asarray(p.xyz, float))
            stds.append(float(np.sqrt(np.mean(np.square(p.std)))))
        pts[k] = np.mean(shots, axis=0)
    if not np.all(np.isfinite(pts)):
        raise MeasurementError(f"non-finite SMR coordinates for {list(names)}",
                               instrument="tracker")
    one_shot = float(np.sqrt(np.mean(np.square(stds)))) if stds else 0.0
    sigma = max(one_shot / np.sqrt(samples), 1e-9)
    return SmrMeasurement(tuple(names), pts, sigma)


def move_robot(ctx: RunContext, rotation: Arr, translation: Arr) -> Pose:
    """Move the flange (S2 in S1); checkpoint before and after (abort stops a long move)."""
    robot = ctx.instrument("robot")
    ctx.checkpoint()
    with logs.bound(instrument="robot"):
        actual = robot.move_to(Pose(rotation, translation))
    ctx.checkpoint()
    return actual


def move_stage(ctx: RunContext, beta: float) -> float:
    stage = ctx.instrument("stage")
    ctx.checkpoint()
    with logs.bound(instrument="stage"):
        got = float(stage.move_to(float(beta), wait=True))
    ctx.checkpoint()
    return got


def park_pose(ctx: RunContext) -> Frame:
    """The flange pose that takes the sample out of the beam (source reference, dark)."""
    twin_park = getattr(ctx.twin, "park_pose", None)
    if isinstance(twin_park, Frame):
        return twin_park
    geometry = ctx.bench.geometry
    if geometry is None:
        raise ConfigurationError("the bench has no geometry section", field="geometry")
    home = geometry.home
    park = geometry.extras.get("park_shift_m", DEFAULT_PARK_SHIFT_M)
    return Frame(home.rotation, home.origin + np.asarray(park, float), "S2", "S1")


def require_geometry(ctx: RunContext):  # type: ignore[no-untyped-def]
    if ctx.bench.geometry is None:
        raise ConfigurationError("this phase needs the bench geometry", file=str(ctx.bench.path),
                                 field="geometry", hint="add a geometry section to the bench file")
    return ctx.bench.geometry
