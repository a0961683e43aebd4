"""bluesky plans for one BSDF field, made of plan stubs over the devices of
:mod:`bsdf_instrument.facility.devices`, so a facility composes its own scans from them.

* :func:`reference_stub`: park the sample (robot), dark with the detector turned away (stage to
  the acquire phase's ``DARK_BETA_DEG``), S_src looking into the beam (β = 0): streams ``dark``
  and ``reference``; returns the acquire phase's :class:`~sequences.phases.acquire.SourceReference`
  holding that reference (its drift bound grows with bench time, as in a run).
* :func:`bsdf_field_stub`: the field's command from the product's planning with the
  compensation table's fine-control correction (:func:`bsdf_instrument.planning.plan_fields`,
  the acquire phase's call), the robot there (the guard checks the pose and the correction),
  the stage to the field's β, the radiometer read (stream ``primary``: radiometer, stage and
  robot), then eq. 1 and its 1σ with the acquire phase's functions (its angle error, neighbour
  term and profile slope) into the ``bsdf`` stream; returns a :class:`FieldResult`.
* :func:`bsdf_field_plan`: one run of both (the radiometer staged: configured and
  zero-corrected as acquire does).

Fine control is the table's (``fine_control: table``); closed-loop settling is a run's feature
and not offered here. The stubs open no run: put them inside your own ``run_decorator``.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import bluesky.plan_stubs as bps
import bluesky.preprocessors as bpp
import numpy as np
from bluesky.utils import Msg

from bsdf_instrument.facility.devices import BenchDevices, FlangeTarget
from drivers.errors import CalibrationError, ConfigurationError

Plan = Generator[Msg, Any, Any]


@dataclass(frozen=True)
class FieldResult:
    """One field's BSDF (1/sr) and 1σ, the commanded β (rad) and the signals (A); ``true_bsdf``
    the twin's (None on a real bench)."""

    field_rad: tuple[float, float, float, float]
    beta: float
    bsdf: float
    bsdf_std: float
    s_scat: float
    s_scat_std: float
    s_src: float
    s_src_std: float
    orientation_error: float
    true_bsdf: float | None


def _value(reading: Mapping[str, Any], signal: Any) -> float:
    return float(reading[signal.name]["value"])


def _require(devices: BenchDevices, *roles: str) -> list[Any]:
    found = [getattr(devices, r) for r in roles]
    missing = [r for r, d in zip(roles, found, strict=True) if d is None]
    if missing:
        raise ConfigurationError(f"this plan needs the bench's {', '.join(missing)}",
                                 field="instruments", value=missing)
    return found


def reference_stub(devices: BenchDevices, *, dark_samples: int = 10,
                   reference_samples: int = 10) -> Plan:
    """Park, dark (detector away from the beam), S_src (detector in the beam), as the acquire
    phase's reference: returns its :class:`~sequences.phases.acquire.SourceReference`."""
    from sequences.phases.acquire import DARK_BETA_DEG, SourceReference, reference_of_readings
    from sequences.phases.common import park_pose
    from sequences.phases.context import PhaseRef

    robot, stage, radiometer = _require(devices, "robot", "stage", "radiometer")
    ctx = devices.session.ctx
    park = park_pose(ctx)
    yield from bps.mv(robot, FlangeTarget(park.rotation, park.origin))
    yield from bps.mv(stage, DARK_BETA_DEG)
    yield from bps.mv(robot, FlangeTarget(park.rotation, park.origin, home_turns=True))
    yield from bps.mv(radiometer.samples, int(dark_samples))
    dark_r = yield from bps.trigger_and_read([radiometer, stage], name="dark")
    yield from bps.mv(stage, 0.0)
    yield from bps.mv(radiometer.samples, int(reference_samples))
    src_r = yield from bps.trigger_and_read([radiometer, stage], name="reference")
    dark, dark_std = _value(dark_r, radiometer.current), _value(dark_r, radiometer.current_sem)
    src, src_std = _value(src_r, radiometer.current), _value(src_r, radiometer.current_sem)
    ref = reference_of_readings(dark, dark_std, src, src_std,
                                _value(src_r, radiometer.bench_time), float(ctx.clock.monotonic()))
    optics = ctx.bench.optics
    if optics is None:
        raise ConfigurationError("the BSDF plans need the bench optics (Ω_det, drift)",
                                 field="optics", file=str(getattr(ctx.bench, "path", "")))
    phase = PhaseRef("facility", "acquire", 0, {}, None)
    source = SourceReference(ctx, phase, math.inf, optics.source_drift_rel_per_h)
    source.ref = ref
    return source


def field_radians(field_deg: Sequence[float]) -> np.ndarray:
    """[θi, φi, θs, φs] deg → (1, 4) rad; a clear error for anything else."""
    f = np.asarray(field_deg, dtype=float)
    if f.shape != (4,) or not np.all(np.isfinite(f)):
        raise ConfigurationError("a BSDF field is [θi, φi, θs, φs] in degrees (4 finite "
                                 "numbers)", field="field_deg",
                                 value=np.asarray(field_deg).tolist())
    return np.radians(f)[None, :]


def bsdf_field_stub(devices: BenchDevices, field_deg: Sequence[float], source: Any, *,
                    samples: int = 10, method: str = "nearest", slopes: Any = None) -> Plan:
    """Move to one field with the fine-control correction, rotate, read, compute: see the
    module docstring. ``source``: :func:`reference_stub`'s reference; ``method``: the table
    lookup (the acquire phase's ``compensation``); ``slopes``: an
    :class:`~sequences.phases.acquire.ProfileSlope` shared by the fields of a series (the
    angle term of u(BSDF) then follows the measured profile as in a run; a fresh one per field
    by default, eq. 5)."""
    from bsdf_instrument.planning import plan_fields
    from sequences.phases.acquire import ProfileSlope, field_angle_errors, point_from_reading

    robot, stage, radiometer = _require(devices, "robot", "stage", "radiometer")
    ctx = devices.session.ctx
    fields = field_radians(field_deg)
    char, table = ctx.characterisation, ctx.calibration
    if char is None:
        raise CalibrationError("the BSDF plan needs the bench's characterisation",
                               hint="open the session from a run (BenchSession.from_run) or "
                                    "give characterisation=")
    try:
        plan = plan_fields(char, fields, table, method=method)
    except ValueError as exc:
        raise ConfigurationError(f"the field cannot be reached: {exc}", field="field_deg",
                                 value=list(field_deg)) from exc
    # the acquire phase's angle errors of this field (eq. 19, the neighbour or model term)
    errs = field_angle_errors(ctx, table, plan, fields, method)
    control, d_angle = float(errs.control[0]), float(errs.d_angle[0])
    th_i, ph_i, th_s, ph_s = (float(v) for v in fields[0])

    rotation, translation = plan.pose(0)
    beta = float(plan.beta[0])
    yield from bps.mv(robot, FlangeTarget(rotation, translation, plan.correction(0)))
    yield from bps.mv(stage, math.degrees(beta))
    yield from bps.mv(radiometer.samples, int(samples))
    got = yield from bps.trigger_and_read([radiometer, stage, robot], name="primary")
    mean, sem = _value(got, radiometer.current), _value(got, radiometer.current_sem)

    slopes = ProfileSlope() if slopes is None else slopes
    pt = point_from_reading(mean, sem, source, (th_i, ph_i, th_s, ph_s), slopes,
                            ctx.bench.optics, d_angle)
    ref = source.ref
    value, std = pt.budget.bsdf, pt.budget.u_c
    s_scat, s_scat_std, s_src = pt.s_scat, pt.s_scat_std, pt.s_src
    _, s_src_std = source.s_src()
    s0_sigma = float(char.s0_orientation_sigma_rad)
    true = ctx.observe("point_measured", field_index=0).get("true_bsdf")
    result = FieldResult((th_i, ph_i, th_s, ph_s), beta, float(value), float(std),
                         float(s_scat), float(s_scat_std), float(s_src), float(s_src_std),
                         math.hypot(control, s0_sigma), None if true is None else float(true))
    devices.bsdf.update({
        "bsdf": result.bsdf, "bsdf_std": result.bsdf_std, "theta_i": math.degrees(th_i),
        "phi_i": math.degrees(ph_i), "theta_s": math.degrees(th_s),
        "phi_s": math.degrees(ph_s), "beta": math.degrees(beta), "s_scat": s_scat,
        "s_scat_std": s_scat_std, "s_src": s_src, "s_src_std": s_src_std,
        "s_dark": ref["s_dark"], "orientation_error": result.orientation_error,
        "true_bsdf": result.true_bsdf})
    yield from bps.create("bsdf")
    yield from bps.read(devices.bsdf)
    yield from bps.save()
    return result


def bsdf_field_plan(devices: BenchDevices, field_deg: Sequence[float], *, samples: int = 10,
                    dark_samples: int = 10, reference_samples: int = 10,
                    method: str = "nearest", md: Mapping[str, Any] | None = None) -> Plan:
    """One run: the radiometer staged (range, NPLC, zero correction), the source reference
    (:func:`reference_stub`), then the field (:func:`bsdf_field_stub`); returns its
    :class:`FieldResult`."""
    (radiometer,) = _require(devices, "radiometer")
    field = [float(v) for v in field_deg]
    metadata = {"plan_name": "bsdf_field_plan", "field_deg": field, "samples": int(samples),
                "compensation": method, "bench": str(getattr(devices.session.bench, "name", "")),
                **dict(md or {})}

    results: list[FieldResult] = []

    @bpp.stage_decorator([radiometer])
    @bpp.run_decorator(md=metadata)
    def inner() -> Plan:  # run_decorator returns the run's uid: the result goes by the list
        source = yield from reference_stub(devices, dark_samples=dark_samples,
                                           reference_samples=reference_samples)
        results.append((yield from bsdf_field_stub(devices, field, source, samples=samples,
                                                   method=method)))

    yield from inner()
    return results[0]
