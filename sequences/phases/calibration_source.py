"""Where ``acquire`` gets its compensation table, and when an earlier one is refused.

``calibration: this`` uses this run's ``calibrate`` phase; ``none`` acquires with the theoretical
alignment only; a run folder reuses that run's table. A table records what it was made for: the
bench config hash and the characterisation. It is refused (CalibrationError) when

* the bench config hash differs (another bench file: other geometry, instruments or twin), or
* this run's characterisation disagrees with the table's beyond what measurement noise explains
  (:data:`FRAME_TOLERANCE_ARCSEC`, :data:`FRAME_TOLERANCE_M`): the robot base, the tool, the
  detector or the beam moved, so the corrections no longer describe this bench.

Whatever its source (this run's calibrate phase, this run's store on resume, another run, a store
edited by hand), every correction of a table is checked against the bench's correction bound
(``limits.correction``) before acquire plans with it (:func:`check_bound`, LimitViolation): a
correction the calibrate phase would have refused is a tracker or frame error, or an edited store,
and must never reach a move. The preflight makes the same check before anything is connected
(:func:`sequences.preflight.sequence_commands`: :func:`bound_violations`), and the per-move
guard checks the correction of every commanded move again
(:class:`sequences.phases.common.MotionGuard`).

A run without its own ``characterise`` phase adopts the table's characterisation (and stores it).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.limits import (
    SafetyLimits,
    Violation,
    check_correction,
    rotation_angle,
)
from bsdf_instrument.planning import Characterisation
from bsdf_instrument.units import ARCSEC
from drivers.errors import CalibrationError, LimitViolation
from sequences import run_record
from sequences.phases.context import RunContext

#: characterisation noise is a few arcsec / tens of µm (paper Table 1, §4.2); these are ~5x that
FRAME_TOLERANCE_ARCSEC = 30.0
FRAME_TOLERANCE_M = 2e-4


def table_metadata(ctx: RunContext, **extra: Any) -> dict[str, Any]:
    char = ctx.characterisation
    return {
        "bench_config_hash": ctx.bench.config_hash,
        "bench_name": ctx.bench.name,
        "run_id": ctx.store.run_id,
        "characterisation": None if char is None else char.to_dict(),
        **extra,
    }


def unpack_calibration(stored: Any) -> tuple[CompensationTable, list[dict[str, Any]]]:
    """The store's calibration (``(table_dict, iterations)`` or a dict holding both) → objects."""
    if isinstance(stored, tuple | list) and len(stored) == 2:
        table_d, iterations = stored
    elif isinstance(stored, dict) and "table" in stored:
        table_d, iterations = stored["table"], stored.get("iterations", [])
    else:
        table_d, iterations = stored, []
    return CompensationTable.from_dict(dict(table_d)), list(iterations or [])


def _stored_calibration(folder: Path) -> tuple[Any, str | None]:
    """The calibration stored in the run folder ``folder`` (the store's ``(table, iterations)``,
    None if it holds none) and its digest; CalibrationError when it is not a run folder."""
    from bsdf_instrument.store import RunStore

    try:
        found = (folder / "run.sqlite").is_file()
    except (OSError, ValueError) as exc:  # a name too long, no permission...
        raise CalibrationError(f"cannot read the run folder {folder}: "
                               f"{getattr(exc, 'strerror', None) or exc}",
                               hint="check the path") from None
    if not found:
        raise CalibrationError(f"{folder} is not a run folder (no run.sqlite)",
                               hint="give the folder of a run that had a calibrate phase")
    other = RunStore.open(folder, read_only=True)  # only read: may be on read-only media
    try:
        return other.load_calibration(), other.calibration_digest()
    finally:
        other.close()


def load_run_calibration(folder: Path) -> tuple[CompensationTable, str | None]:
    """The latest compensation table stored in the run folder ``folder`` and its digest
    (:meth:`RunStore.calibration_digest`); CalibrationError when it is not a run folder, holds
    none, or the stored table is malformed."""
    stored, digest = _stored_calibration(folder)
    if not stored:
        raise CalibrationError(f"the run {folder} holds no calibration",
                               hint="give a run that had a calibrate phase")
    try:
        table, _ = unpack_calibration(stored)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"the compensation table of run {folder} is malformed ({exc})",
                               hint="recalibrate, or name another run") from None
    table_characterisation(table, f"run {folder}")  # refused here, not after the motion
    return table, digest


def _vector(name: str, v: np.ndarray, shape: tuple[int, ...]) -> None:
    if v.shape != shape or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be {' x '.join(map(str, shape))} finite numbers")


def table_characterisation(table: CompensationTable, origin: str) -> Characterisation:
    """The characterisation ``table`` records (``metadata.characterisation``), parsed and
    checked (3 x 3 rotations, 3-vectors, finite); CalibrationError naming ``origin`` when it
    is missing or malformed."""
    theirs = table.metadata.get("characterisation")
    if theirs is None:
        raise CalibrationError(f"the compensation table of {origin} records no characterisation",
                               hint="recalibrate")
    try:
        if not isinstance(theirs, dict):
            raise TypeError(f"a mapping is expected, got {type(theirs).__name__}")
        char = Characterisation.from_dict(theirs)
        for name in ("s0_in_tracker", "s1_in_s0", "tool"):
            frame = getattr(char, name)
            _vector(f"{name}.rotation", np.asarray(frame.rotation), (3, 3))
            _vector(f"{name}.origin", np.asarray(frame.origin), (3,))
        for name in ("detector_centre_s0", "detector_axis_s0", "incident_s0"):
            _vector(name, np.asarray(getattr(char, name)), (3,))
    except KeyError as exc:
        raise CalibrationError(f"the compensation table of {origin} records a malformed "
                               f"characterisation (no {exc.args[0]!r})",
                               hint="recalibrate, or name another run") from None
    except (TypeError, ValueError, AttributeError, IndexError) as exc:
        raise CalibrationError(f"the compensation table of {origin} records a malformed "
                               f"characterisation ({exc})",
                               hint="recalibrate, or name another run") from None
    return char


def load_run_table(folder: Path) -> CompensationTable:
    """The latest compensation table stored in the run folder ``folder``
    (:func:`load_run_calibration`)."""
    return load_run_calibration(folder)[0]


def bound_violations(table: CompensationTable, limits: SafetyLimits | None,
                     phase: str | None = None) -> list[Violation]:
    """Every entry of ``table`` whose correction breaks ``limits.correction`` (only non-finite
    ones when the bench sets no bound), labelled "table entry k" with its calibrated field."""
    if limits is None:
        return []
    found = check_correction(limits, table.r_corr, table.t_corr, field=table.fields,
                             index=np.arange(len(table)))
    return [replace(v, message="calibration table " + v.message, phase=phase) for v in found]


def largest_correction(table: CompensationTable) -> tuple[float, float]:
    """(rotation arcsec, translation m): the largest correction of the table."""
    return (float(rotation_angle(table.r_corr).max()) / ARCSEC,
            float(np.linalg.norm(table.t_corr, axis=-1).max()))


def check_bound(table: CompensationTable, limits: SafetyLimits | None, origin: str) -> None:
    """Refuse (LimitViolation, nothing moved) a table holding any correction beyond the bound."""
    bad = bound_violations(table, limits)
    if bad:
        n = len({v.index for v in bad})
        raise LimitViolation(
            f"the compensation table of {origin} holds corrections beyond this bench's bound "
            f"({n} of {len(table)} entries): {bad[0].message}; nothing was moved",
            hint="a correction that large is a tracker or frame error or an edited run store: "
                 "recalibrate (a calibrate phase) or name another run")


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (arcsec) between rotations or between unit vectors."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape == (3, 3):
        c = (np.trace(a.T @ b) - 1) / 2
    else:
        c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.arccos(np.clip(c, -1, 1)) / ARCSEC)


def characterisation_differences(a: Characterisation, b: Characterisation) -> dict[str, float]:
    """What moved between two characterisations: arcsec for rotations/vectors, m for positions."""
    return {
        "s1_in_s0_arcsec": _angle(a.s1_in_s0.rotation, b.s1_in_s0.rotation),
        "s1_in_s0_m": float(np.linalg.norm(a.s1_in_s0.origin - b.s1_in_s0.origin)),
        "tool_arcsec": _angle(a.tool.rotation, b.tool.rotation),
        "tool_m": float(np.linalg.norm(a.tool.origin - b.tool.origin)),
        "detector_axis_arcsec": _angle(a.detector_axis_s0, b.detector_axis_s0),
        "detector_centre_m": float(np.linalg.norm(a.detector_centre_s0 - b.detector_centre_s0)),
        "incident_arcsec": _angle(a.incident_s0, b.incident_s0),
    }


def check_compatible(table: CompensationTable, ctx: RunContext, origin: str) -> None:
    meta = table.metadata
    if meta.get("bench_config_hash") != ctx.bench.config_hash:
        raise CalibrationError(
            f"the compensation table of {origin} was made on another bench configuration "
            f"(config hash {str(meta.get('bench_config_hash'))[:12]}…, this bench "
            f"{ctx.bench.config_hash[:12]}…)",
            hint="calibrate on this bench (a calibrate phase) or name a run made with this "
                 "bench file")
    theirs = table_characterisation(table, origin)
    if ctx.characterisation is None:
        return
    diff = characterisation_differences(theirs, ctx.characterisation)
    bad = {k: v for k, v in diff.items()
           if (k.endswith("_arcsec") and v > FRAME_TOLERANCE_ARCSEC)
           or (k.endswith("_m") and v > FRAME_TOLERANCE_M)}
    if bad:
        worst = ", ".join(f"{k}={v:.3g}" for k, v in bad.items())
        raise CalibrationError(
            f"the compensation table of {origin} is stale: the bench changed since it was made "
            f"({worst}; limits {FRAME_TOLERANCE_ARCSEC:g}\" and {1e3 * FRAME_TOLERANCE_M:g} mm)",
            hint="recalibrate (add a calibrate phase) or find the moved part")


def measurements(ctx: RunContext, spec: str) -> list[dict[str, Any]]:
    """Every try the calibration of ``calibration: spec`` made (its stored iteration rows:
    field, correction sent, S3 error measured), for ``compensation: model``. CalibrationError
    when there is none (``none``, or a store without iteration details)."""
    if spec == "none":
        raise CalibrationError("compensation: model needs a calibration, not `calibration: none`",
                               hint="add a calibrate phase or name an earlier run folder")
    stored = (ctx.store.load_calibration() if spec == "this"
              else _stored_calibration(Path(spec))[0])
    iterations = unpack_calibration(stored)[1] if stored else []
    rows = [dict(d) for it in iterations for d in it.get("details", [])]
    if not rows:
        raise CalibrationError(
            f"compensation: model needs the calibration's measurements, and "
            f"{'this run' if spec == 'this' else spec} stores none",
            hint="calibrate in this run, or use compensation: nearest")
    return rows


def resolve(ctx: RunContext, spec: str) -> tuple[CompensationTable | None, str]:
    """The table ``acquire`` should use for ``calibration: spec`` and a description of it;
    every correction in it is checked against the bench's bound (:func:`check_bound`)."""
    limits = getattr(ctx.bench, "safety_limits", None)
    if spec == "none":
        return None, "none (theoretical alignment only)"
    if spec == "this":
        if ctx.calibration is None:
            stored = ctx.store.load_calibration()
            if not stored:
                raise CalibrationError(
                    "acquire uses `calibration: this` but this run has no calibration",
                    hint="add a calibrate phase before acquire, name an earlier run folder, or "
                         "write `calibration: none`")
            ctx.calibration, _ = unpack_calibration(stored)
        check_bound(ctx.calibration, limits, "this run")
        return ctx.calibration, "this run"
    folder = Path(spec)
    table, digest = load_run_calibration(folder)
    run_record.check_calibration_source(ctx.store, spec, digest)  # the table the run started with
    check_compatible(table, ctx, f"run {folder}")
    check_bound(table, limits, f"run {folder}")
    if ctx.characterisation is None:
        ctx.characterisation = table_characterisation(table, f"run {folder}")
        ctx.store.save_characterisation(ctx.characterisation.to_dict())
        ctx.log.info("characterisation_adopted", source=str(folder))
    ctx.calibration = table
    return table, f"run {folder}"
