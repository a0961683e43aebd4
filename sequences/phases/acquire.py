"""Phase ``acquire``: reference, dark, then per field move → rotate → read → BSDF (eq. 1) → store.

1. the compensation table (:mod:`sequences.phases.calibration_source`) and the plan of every
   field at once (β, flange command with the correction of the nearest calibrated field);
2. radiometer configured (range, NPLC), sample parked out of the beam: the dark reading with the
   detector turned away from the beam (β = :data:`DARK_BETA_DEG`), then S_src looking into the
   beam (β = 0);
3. for each field not yet stored: robot move and stage to β (together where the guard verified
   both moving at once clear, :func:`sequences.phases.common.move_together`, else robot then
   stage), ``samples`` readings, S_scat = mean −
   dark, BSDF = S_scat / (S_src·Ω_det·cos θi) with its 1σ: signal noise (standard errors of the
   means) and the angle error of the error model (eq. 19: RSS of the control error and the
   characterisation error, through eq. 5 — the Lambertian profile is the model's assumption
   when the sample's own profile is unknown), stored in one transaction per point. The control
   error of a field is the calibrated residual RSS the nearest-neighbour term of
   :func:`neighbour_error_rad`: a field far from every calibrated one gets a larger error.

Safety: when the loop starts, every move of the visiting order is checked at once with the
run's characterisation (:meth:`sequences.phases.common.MotionGuard.verify_plan`, logged as
``acquisition_moves_verified``); each move then passes the guard on an exact equality test with
its verified command and state, and gets the full check otherwise.

A resumed run skips the indices already stored (``store.done_indices``, which refuses a point
whose angles are not its field's) and measures a fresh reference and dark first: after an
interruption the source may have drifted.

Visiting order (``order: motion``, the default): the fields still to measure are ordered by
:func:`bsdf_instrument.ordering.order_fields` on their commanded flange poses with the bench time
model (``ctx.time_model``, which the bench's objects attach — the twin's own on the twin — else
the one its back ends state, :mod:`sequences.phases.bench_facts`, else the default), with the
phase's ``samples`` and ``nplc``. ``order: file`` keeps the file order.
The order is made once: the preflight's, stored with the run, is visited when it was made for
these fields with this time model (:func:`planned_visit`); a resumed run visits the rest of it.
Either way a point is stored under its *file* index (``field_index``), so resume, exports and
reports do not depend on the order. The progress
bar's ETA is the time model's prediction of the ordered remaining points, corrected by the
measured/predicted time so far (bench time; virtual on the twin).
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from bsdf_instrument.compensation import (
    distance_rate,
    pose_reach,
    variance_coefficients,
)
from bsdf_instrument.error_model import (
    angle_error,
    characterisation_error,
    lambertian_relative_error,
)
from bsdf_instrument.ordering import order_fields
from bsdf_instrument.planning import FieldPlan, achieved_angles, plan_fields
from bsdf_instrument.timing import (
    BenchTimeModel,
    move_time,
    robot_path_times,
    stage_move_time,
)
from bsdf_instrument.uncertainty import ANGLE_LAMBERTIAN, ANGLE_MEASURED, point_budget
from bsdf_instrument.units import ARCSEC
from drivers.errors import CalibrationError, ConfigurationError
from sequences import lazy
from sequences.phases import bench_facts, calibration_source, closed_loop
from sequences.phases.common import (
    motion_guard,
    move_robot,
    move_stage,
    move_together,
    park_pose,
    robot_joints,
)
from sequences.phases.context import PhaseRef, RunContext

if TYPE_CHECKING:
    from sequences import logs
else:  # the run's logging (structlog) on first use: the preflight plans without it
    logs = lazy.module("sequences.logs")

DARK_BETA_DEG = 90.0
#: sec. 4.2 inputs when the bench does not state its own: ε_theo 3", l = 2 m, A* = 20 µm, L = 2 m
THEODOLITE_ARCSEC = 3.0
THEODOLITE_DISTANCE_M = 2.0
TOF_SIGMA_M = 20e-6
MIRROR_DISTANCE_M = 2.0
DEFAULT_TRACKER_SIGMA_M = 10e-6
#: control error when acquiring without compensation: the paper's theoretical alignment
UNCOMPENSATED_CONTROL_ARCSEC = 390.0


def read_radiometer(ctx: RunContext, samples: int) -> tuple[float, float, int, float]:
    """(mean, standard error of the mean, n, time) of ``samples`` radiometer readings: the
    phase's one reading (the facility's radiometer device reads through it too)."""
    radiometer = ctx.instrument("radiometer")
    ctx.checkpoint()
    with logs.bound(instrument="radiometer"):
        r = radiometer.read(int(samples))
    n = max(int(r.n), 1)
    return float(r.mean), float(r.std) / math.sqrt(n), n, float(r.time)


def reference_and_dark(ctx: RunContext, phase: PhaseRef) -> dict[str, float]:
    """Park the sample; dark with the detector away from the beam, S_src looking into it.
    Parked, with the detector turned away, the arm takes its joints back to the home turns
    (a joint move at the park pose when the calibration's moves wound a joint up), so the
    acquisition starts unwound and the unwinding happens out of the beam and the detector."""
    park = park_pose(ctx)
    move_robot(ctx, park.rotation, park.origin)
    move_stage(ctx, math.radians(DARK_BETA_DEG))
    move_robot(ctx, park.rotation, park.origin, home_turns=True)  # a null move unless wound
    samples = phase.params.get("dark", {}).get("samples", 10)
    dark, dark_std, _, _ = read_radiometer(ctx, int(samples))
    move_stage(ctx, 0.0)
    samples = phase.params.get("reference", {}).get("samples", 10)
    src, src_std, _, t = read_radiometer(ctx, int(samples))
    ref = reference_of_readings(dark, dark_std, src, src_std, t, float(ctx.clock.monotonic()))
    ctx.log.info("reference", s_src_a=ref["s_src"], s_src_std_a=ref["s_src_std"], s_dark_a=dark)
    ctx.store.record_event("reference", phase=phase.key, **ref)
    return ref


def reference_of_readings(dark: float, dark_std: float, src: float, src_std: float,
                          time: float, at: float) -> dict[str, float]:
    """The source reference of a dark and a beam reading (A, their standard errors, the
    reading's bench time and the clock's ``at``): S_src = src − dark with their RSS, refused
    unless positive. The acquire phase and the facility's reference plan both make it here."""
    s_src = src - dark
    if not s_src > 0:
        raise CalibrationError(
            f"the source reference is not positive (S_src − dark = {s_src:.4g} A)",
            hint="check the source, the shutter and that the detector looks into the beam")
    return {"s_src": s_src, "s_src_std": math.hypot(src_std, dark_std), "s_dark": dark,
            "s_dark_std": dark_std, "time": time, "at": at}


#: bench minutes between source references in an acquisition (``reference.every_min``)
DEFAULT_REFERENCE_EVERY_MIN = 30.0


class SourceReference:
    """The source reference the points are divided by, renewed every ``every_s`` of bench
    time (park, dark, S_src: :func:`reference_and_dark`), and the drift since it.

    Until two references have measured the drift, S_src is the last reference and u(S_src)
    carries a drift of unknown sign up to the bench's stated rate (``optics.source_drift_rel_
    per_h``): rate·Δt/√3, rectangular. Once they have, S_src is *corrected* along the measured
    (signed) slope, S_ref·(1 + slope·Δt), when that slope exceeds twice its own uncertainty
    (else the bound stays, at the larger of the two rates), and u(S_src) carries the slope's
    own uncertainty (the two references' noise over their interval) times Δt and, as a
    rectangular term, how much the slope changed between the last two intervals (the drift's
    departure from a straight line); with one measured slope that change is unknown and the
    stated rate stands for it. A measured rate above the stated one is logged as a warning:
    the source is less stable than the bench file says, and the larger rate takes the stated
    one's place."""

    def __init__(self, ctx: RunContext, phase: PhaseRef, every_s: float,
                 stated_rel_per_h: float) -> None:
        self.ctx, self.phase, self.every_s = ctx, phase, float(every_s)
        self.stated = float(stated_rel_per_h) / 3600.0
        self.rate = self.stated  # bound on the uncorrected drift rate (rel/s)
        self.slope: float | None = None  # measured signed relative slope (1/s)
        self.slope_u = 0.0  # its 1σ (1/s)
        self.slope_change: float | None = None  # |Δ slope| between the last two intervals
        self.ref: dict[str, float] = {}
        self.renewals = 0

    def measure(self) -> dict[str, float]:
        """A fresh reference and dark; the measured slope from the one before."""
        prev = self.ref
        self.ref = reference_and_dark(self.ctx, self.phase)
        if prev:
            dt = self.ref["at"] - prev["at"]
            if dt > 0:
                slope = (self.ref["s_src"] / prev["s_src"] - 1.0) / dt
                if self.slope is not None:
                    self.slope_change = abs(slope - self.slope)
                self.slope = slope
                self.slope_u = math.hypot(self.ref["s_src_std"], prev["s_src_std"]) / (
                    self.ref["s_src"] * dt)
                self.rate = max(self.stated, abs(slope))
            self.renewals += 1
            self.ctx.log.info("source_drift", change_rel=self.ref["s_src"] / prev["s_src"] - 1,
                              over_min=dt / 60.0, rate_rel_per_h=(self.slope or 0.0) * 3600.0,
                              rate_u_rel_per_h=self.slope_u * 3600.0,
                              rate_change_rel_per_h=None if self.slope_change is None
                              else self.slope_change * 3600.0)
            if self.slope is not None and abs(self.slope) - 2.0 * self.slope_u > self.stated:
                self.ctx.log.warning(
                    "source_drift_above_stated", rate_rel_per_h=self.slope * 3600.0,
                    stated_rel_per_h=self.stated * 3600.0,
                    hint="the source drifts faster than optics.source_drift_rel_per_h says; "
                         "the measured rate is corrected for and carried in u(S_src)")
        return self.ref

    def due(self) -> bool:
        return bool(self.ref) and self.ctx.clock.monotonic() - self.ref["at"] >= self.every_s

    def s_src(self) -> tuple[float, float]:
        """(S_src, its 1σ) now, in A: the reference along the measured slope and the
        uncertainty of that (see the class docstring)."""
        value, _, u_drift = self.s_src_terms()
        return value, math.hypot(self.ref["s_src_std"], u_drift)

    def s_src_terms(self) -> tuple[float, float, float]:
        """(S_src now, the reference reading's own 1σ without the dark's, the drift's 1σ
        since the reference), in A: the budget's two source components (the dark is one of
        its own, :mod:`bsdf_instrument.uncertainty`)."""
        dt = max(self.ctx.clock.monotonic() - self.ref["at"], 0.0)
        s = self.ref["s_src"]
        u_dark = self.ref.get("s_dark_std", 0.0)
        u_read = math.sqrt(max(self.ref["s_src_std"] ** 2 - u_dark ** 2, 0.0))
        if self.slope is None or abs(self.slope) <= 2.0 * self.slope_u:
            # no slope measured, or one within the references' noise: the bound alone
            return s, u_read, s * self.rate * dt / math.sqrt(3)
        bend = self.rate if self.slope_change is None else self.slope_change
        return (s * (1.0 + self.slope * dt), u_read,
                math.hypot(s * self.slope_u * dt, s * bend * dt / math.sqrt(3)))


def angle_error_rad(ctx: RunContext, table: Any) -> tuple[float, float, float]:
    """(control, charac, eq. 19 total) in rad for the field angles of this acquisition.

    control: the RMS orientation error after compensation measured by the calibration (this
    run's, or the one recorded in an earlier run's table); charac: sec. 4.2 with its typical
    inputs (the bench file does not state the theodolite's yet).
    """
    rms = ctx.summary.get("orientation_after_arcsec")
    if table is None:
        control = UNCOMPENSATED_CONTROL_ARCSEC * ARCSEC
    elif rms is not None and math.isfinite(rms):
        control = float(rms) * ARCSEC
    else:
        control = float(table.metadata.get("after_arcsec", 20.0)) * ARCSEC
    charac = characterisation_error(THEODOLITE_ARCSEC * ARCSEC, DEFAULT_TRACKER_SIGMA_M,
                                    THEODOLITE_DISTANCE_M, TOF_SIGMA_M, MIRROR_DISTANCE_M).total
    return control, charac, float(angle_error(control, charac))


def neighbour_error_rad(table: Any, fields: np.ndarray, method: str = "nearest",
                        floor_rad: float = 0.0, *, rotations: np.ndarray | None = None,
                        table_rotations: np.ndarray | None = None
                        ) -> tuple[np.ndarray, float]:
    """Extra orientation error (1σ per S0 component) of a field that was not calibrated, from
    leaving each calibrated field out in turn and looking it up from the others with the
    phase's ``method`` (:meth:`CompensationTable.leave_one_out_neighbours`; ``floor_rad`` a
    calibrated correction's own error per component, which a left-out comparison carries
    twice).

    With the commanded S3 rotations of the fields (``rotations (N, 3, 3)``) and of the
    calibrated ones (``table_rotations (K, 3, 3)``) the variance has two terms, their
    coefficients fitted to the cross-validation
    (:func:`~bsdf_instrument.compensation.variance_coefficients`): the lookup's reach in the
    arm's pose (:func:`~bsdf_instrument.compensation.pose_reach`) and the squared key distance
    to the nearest calibrated field. Without them (a table whose fields this characterisation
    cannot plan) the key distance alone (:func:`distance_rate`). Returns (per-field error
    rad, the growth rate: rad per rad of pose reach, or per unit key distance); zeros without
    two fields.

    Memory: the cross-validation holds a few neighbours per calibrated field and the nearest
    distances come from a k-d tree, so nothing is (fields × calibrated) or calibrated²."""
    f = np.asarray(fields, float)
    if table is None or len(table) < 2:
        return np.zeros(len(f)), 0.0
    angles, dists, loo_idx, loo_w = table.leave_one_out_neighbours(method)
    if rotations is not None and table_rotations is not None:
        loo_terms = np.column_stack([pose_reach(table_rotations, table_rotations, loo_idx, loo_w),
                                     dists**2])
        coef = variance_coefficients(angles, loo_terms, floor_rad)
        idx, w, dist = table.neighbours(f, method)
        key_d = dist[:, 0]  # the nearest calibrated field's, whatever the method blends
        var = np.column_stack([pose_reach(rotations, table_rotations, idx, w), key_d**2]) @ coef
        return np.sqrt(np.maximum(var, 0.0)), float(math.sqrt(coef[0]))
    rate = distance_rate(angles, dists, floor_rad)
    return (rate * table.key_distance(f), rate) if rate > 0.0 else (np.zeros(len(f)), 0.0)


def table_rotations(char: Any, table: Any) -> np.ndarray | None:
    """The commanded S3 rotations of a table's calibrated fields on this characterisation
    (their reach in the arm's pose, :func:`neighbour_error_rad`); None where a field cannot be
    planned on it (an older table's α outside this bench's range: the key distance serves)."""
    if table is None or len(table) < 2:
        return None
    try:
        return np.asarray(plan_fields(char, table.fields).s3_rotation_s0, float)
    except ValueError:
        return None


@dataclass(frozen=True)
class AngleErrors:
    """The angle errors of an acquisition's fields (rad): ``control0`` the calibrated control
    error per S0 component, ``charac`` the characterisation's, ``rate`` the neighbour term's
    growth rate (0 for a model table), ``control (N,)`` per field with its neighbour or
    prediction term, ``d_angle (N,)`` eq. 19."""

    control0: float
    charac: float
    rate: float
    control: np.ndarray
    d_angle: np.ndarray


def field_angle_errors(ctx: RunContext, table: Any, plan: FieldPlan, fields: np.ndarray,
                       method: str) -> AngleErrors:
    """The angle errors of ``fields`` planned as ``plan`` with ``table`` looked up by ``method``:
    a table lookup's calibrated control error with its neighbour term
    (:func:`neighbour_error_rad`, the reach in the commanded poses), or an identified arm's
    residual with its prediction σ at each field. The one computation: the acquire phase and
    the facility's BSDF plan call it."""
    f = np.asarray(fields, float)
    control0, charac, _ = angle_error_rad(ctx, table)
    modelled = table is not None and table.metadata.get("method") == "model"
    rate = 0.0
    if modelled:
        # the identified arm's own residual (per component: the non-repeatable error the fit
        # could not explain, the tracker's noise taken off) in quadrature with what the fit
        # does not know at each field's pose (its parameters' covariance); the model's table
        # holds every acquisition field, so a field's own entry gives its prediction σ
        control0 = model_control_rad(table)
        sigma = np.asarray(table.metadata.get("prediction_sigma_rad", np.zeros(len(table))),
                           float)
        idx, _, _ = table.neighbours(f, "nearest")
        extra = sigma[idx[:, 0]] if sigma.size == len(table) else np.zeros(len(f))
    else:
        extra, rate = neighbour_error_rad(
            table, f, method, control0, rotations=plan.s3_rotation_s0,
            table_rotations=table_rotations(ctx.characterisation, table))
    control = np.hypot(control0, extra)
    return AngleErrors(float(control0), float(charac), float(rate), control,
                       np.asarray(angle_error(control, charac), float))


def time_model_for(ctx: RunContext, samples: int, nplc: float) -> BenchTimeModel:
    """The bench time model with this phase's readings: the one attached to the run (the
    twin's own on the twin), else the bench's (:func:`bench_time_model`)."""
    if ctx.time_model is not None:
        model: BenchTimeModel = ctx.time_model(int(samples), float(nplc))
        return model
    return bench_time_model(ctx.bench, samples, nplc)


def bench_time_model(bench: Any, samples: int, nplc: float) -> BenchTimeModel:
    """The time model acquire orders and forecasts with, from the bench file alone: its back
    ends' (:mod:`sequences.phases.bench_facts`) or the default, with this phase's readings and
    the bench's arm."""
    return bench_facts.time_model(bench, samples, nplc)


def phase_point_times(plan: FieldPlan, order: np.ndarray, model: BenchTimeModel,
                      start: tuple[np.ndarray, np.ndarray, float] | None = None, *,
                      overlap: np.ndarray | None = None) -> np.ndarray:
    """Predicted seconds of each point visited in ``order`` as this phase moves: the robot and
    the stage moves (:func:`~bsdf_instrument.timing.move_time`: together, max(robot, stage),
    where ``overlap[k]`` and ``model.overlap_moves``; robot then stage elsewhere — ``overlap``
    None: every move as the model says), then the reading. The first point moves from
    ``start`` (flange rotation, translation, β), or is taken as reached."""
    idx = np.asarray(order, dtype=np.int64)
    if idx.size == 0:
        return np.zeros(0)
    R, t, b = plan.flange_rotation_s1[idx], plan.flange_translation_s1[idx], plan.beta[idx]
    if start is not None:
        R = np.concatenate([start[0][None], R])
        t = np.concatenate([start[1][None], t])
        b = np.concatenate([[start[2]], b])
    robot = np.asarray(robot_path_times(R, t, model), float)  # joints follow the path
    stage = np.asarray(stage_move_time(b[:-1], b[1:], model), float)
    ov = None
    if overlap is not None:
        ov = np.asarray(overlap, dtype=bool)
        ov = ov if start is not None else ov[1:]
    moves = move_time(robot, stage, model, ov)
    if start is None:
        moves = np.concatenate([[0.0], moves])
    return moves + model.read_s


#: how many times a visiting order is remade with the moves the safety check refused avoided
REORDER_ATTEMPTS = 4
#: the safety check of a candidate visiting order (file indices): the positions in it whose
#: move the check refuses (the first move, from the park, is position 0)
RefusedMoves = Callable[[np.ndarray], np.ndarray]


def visiting_order(plan: FieldPlan, todo: list[int], model: BenchTimeModel, method: str, *,
                   start: tuple[np.ndarray, np.ndarray, float] | None = None,
                   refused: RefusedMoves | None = None) -> np.ndarray:
    """File indices of the fields still to measure, in the order to visit them: ordered from
    ``start`` (the park pose and β the phase moves from; None: the first field taken as
    reached), then, while ``refused`` (the safety check, which stays the authority) refuses
    moves of the order and names new ones, ordered again with those moves avoided, at most
    :data:`REORDER_ATTEMPTS` times. The preflight and the acquire phase both order here."""
    todo_idx = np.asarray(todo, dtype=np.int64)
    if todo_idx.size < 2:
        return todo_idx
    sub = plan.take(todo_idx)
    order = order_fields(sub, model, method=method, start=start)
    if refused is None or method == "file":
        return todo_idx[order]
    avoid = np.zeros((0, 2), dtype=np.int64)
    for _ in range(REORDER_ATTEMPTS):
        bad = np.unique(np.asarray(refused(todo_idx[order]), dtype=np.int64))
        if not bad.size:
            break
        pairs = np.stack([np.where(bad > 0, order[np.maximum(bad - 1, 0)], -1), order[bad]],
                         axis=1)
        known = {tuple(p) for p in avoid.tolist()}
        new = np.array([p for p in pairs.tolist() if tuple(p) not in known], dtype=np.int64)
        if not new.size:
            break
        avoid = np.concatenate([avoid, new.reshape(-1, 2)])
        order = order_fields(sub, model, method=method, start=start, avoid=avoid)
    return todo_idx[order]


#: readings per point when the phase does not say (``samples``)
DEFAULT_SAMPLES = 5
#: the store step (kind, key) of an acquire phase's visiting order
ORDER_STEP = ("order", "visiting")


def ordering_model(model: BenchTimeModel, params: dict[str, Any], *, keep_out: bool,
                   concurrent: bool) -> BenchTimeModel:
    """The time model the phase orders and forecasts with: ``model`` with each S3 measured
    after the robot move in closed loop, and robot then stage (no overlap) in closed loop
    (S3 is measured between them), without a keep-out check of both moving together, or
    with a robot whose back end cannot start a move without waiting for it. The preflight
    makes its order with the same, so the acquire phase can reuse it."""
    closed = str(params.get("fine_control", "table")) == "closed_loop"
    if closed:
        model = dataclasses.replace(model, track_after_robot_move=True)  # ≥ 1 S3 per field
    if closed or not keep_out or not concurrent:
        model = dataclasses.replace(model, overlap_moves=False)
    return model


def order_key(model: BenchTimeModel, method: str, fields: np.ndarray) -> str:
    """What a visiting order was made for: the time model, the method and the fields (a
    digest); an order stored under another key is not reused."""
    h = hashlib.sha256(f"{method}\n{model!r}\n".encode())
    h.update(np.ascontiguousarray(fields, dtype=np.float64).tobytes())
    return h.hexdigest()[:32]


def order_data(order: np.ndarray, key: str) -> dict[str, Any]:
    """The store step of a visiting order (file indices as int32 bytes, base64: ~5 MB for a
    million fields)."""
    raw = np.ascontiguousarray(order, dtype="<i4").tobytes()
    return {"key": key, "n": len(order), "order": base64.b64encode(raw).decode("ascii")}


def stored_order(store: Any, phase_key: str, key: str, n_fields: int) -> np.ndarray | None:
    """The visiting order stored for ``phase_key`` under ``key`` (file indices), or None when
    none is stored, it was made for other fields or another time model, or it is not a set of
    distinct field indices."""
    data = store.steps(phase_key, ORDER_STEP[0]).get(ORDER_STEP)
    if not isinstance(data, dict) or data.get("key") != key:
        return None
    try:
        order = np.frombuffer(base64.b64decode(str(data["order"]), validate=True), "<i4")
    except (KeyError, ValueError):
        return None
    order = order.astype(np.int64)
    if (len(order) != int(data.get("n", -1)) or (order.size and (order.min() < 0
            or order.max() >= n_fields)) or np.unique(order).size != order.size):
        return None
    return order


def planned_visit(ctx: RunContext, phase: PhaseRef, plan: FieldPlan, todo: list[int],
                  model: BenchTimeModel, method: str, *,
                  start: tuple[np.ndarray, np.ndarray, float] | None = None,
                  refused: RefusedMoves | None = None) -> tuple[np.ndarray, bool]:
    """(file indices of the fields still to measure in visiting order, reused): the order the
    run stored for this phase (the preflight's, or the one a first attempt made) when it was
    made for these fields with this time model and covers every field to measure, restricted
    to those; else ordered now (:func:`visiting_order` from ``start``, learning what
    ``refused`` refuses) and stored for a resume."""
    fields = np.asarray(plan.fields, float)
    key = order_key(model, method, fields)
    stored = stored_order(ctx.store, phase.key, key, len(fields))
    todo_idx = np.asarray(todo, dtype=np.int64)
    if stored is not None:
        keep = np.isin(stored, todo_idx)
        if int(keep.sum()) == todo_idx.size:
            return stored[keep], True
    visit = visiting_order(plan, todo, model, method, start=start, refused=refused)
    if stored is None and visit.size:
        ctx.store.add_step(phase.key, *ORDER_STEP, order_data(visit, key))
    return visit, False


def guard_refusals(ctx: RunContext, guard: Any, plan: FieldPlan) -> RefusedMoves:
    """The motion guard's check of a candidate order (file indices of ``plan``), from where the
    guard is now (:meth:`MotionGuard.verify_plan`, the measured geometry): the positions whose
    move it refuses (:data:`~sequences.phases.common.MOVE_KINDS`). It leaves the last order
    verified, so the phase need not verify the order it then visits again."""
    def refused(order: np.ndarray) -> np.ndarray:
        guard.verify_plan(ctx, plan.flange_rotation_s1[order], plan.flange_translation_s1[order],
                          plan.beta[order], plan.corrections(order))
        vp = guard.plan
        if vp is None or vp.refused_moves is None:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(vp.refused_moves)

    return refused


def _range(params: dict[str, Any]) -> float | None:
    r = params.get("range_a", "auto")
    return None if r in (None, "auto") else float(r)


#: weights of the identification's residuals (1σ per component): a tracker S3 fit's few arcsec
#: and tens of µm with a UR's non-repeatable error in quadrature, rounded up
MODEL_SIGMA_ROT_ARCSEC = 10.0
MODEL_SIGMA_POS_M = 30e-6


def model_compensation(ctx: RunContext, phase: PhaseRef, char: Any, fields: np.ndarray,
                       spec: str) -> Any:
    """``compensation: model``: identify the arm from every try of the calibration and compute
    each acquisition field's correction from it (:mod:`bsdf_instrument.model_compensation`);
    the table is checked against the correction bound like any other."""
    from bsdf_instrument.model_compensation import calibration_data, fit_arm, model_table

    arm = getattr(ctx.bench, "arm", None)
    if arm is None:
        raise ConfigurationError("compensation: model needs the bench's arm: section",
                                 file=str(ctx.bench.path), field=f"phases.{phase.key}."
                                 "compensation", value="model",
                                 hint="add arm: (model, base_in_s1, payload, home joints) or "
                                      "use compensation: nearest")
    rows = calibration_source.measurements(ctx, spec)
    fit = fit_arm(arm, calibration_data(char, rows), sigma_rot_rad=MODEL_SIGMA_ROT_ARCSEC
                  * ARCSEC, sigma_pos_m=MODEL_SIGMA_POS_M)
    table = model_table(fit, char, fields)
    calibration_source.check_bound(table, getattr(ctx.bench, "safety_limits", None),
                                   "the identified arm")
    ctx.log.info("arm_identified", tries=len(rows), poses=fit.n_poses, rank=fit.rank,
                 residual_arcsec=fit.residual_rot_rms_rad / ARCSEC,
                 residual_um=fit.residual_pos_rms_m * 1e6, condition=fit.condition)
    ctx.summary["arm_fit_residual_arcsec"] = fit.residual_rot_rms_rad / ARCSEC
    return dataclasses.replace(table, metadata={
        **table.metadata, "measurement_sigma_rad": measurement_sigma_rad(rows)})


def measurement_sigma_rad(rows: list[dict[str, Any]]) -> float:
    """RMS over the calibration's tries of each S3 fit's own orientation 1σ per component
    (``s3_sigma_rad``): the tracker's share of the identification's residual. 0 when a row
    lacks it (a calibration stored before it was recorded): the residual then stands whole."""
    sig = [r.get("s3_sigma_rad") for r in rows]
    if not sig or any(v is None for v in sig):
        return 0.0
    return float(np.sqrt(np.mean(np.square(np.asarray(sig, float)))))


def model_control_rad(table: Any) -> float:
    """The identified arm's control error per S0 component at a field it predicts, from the
    fit's residual: first as the residual *off* the fitted poses — the in-sample RMS scaled by
    6n / (6n − rank), the degrees of freedom the fit left (n poses of 6 components each, the
    data Jacobian's rank; the fit's own χ² takes the same) — then less the tracker noise it
    carries (each fitted pose is a *measured* S3, the acquisition's pose is not), in
    quadrature: √(residual²·6n/(6n − rank) − σ_meas²), 0 if within the noise. Without the
    noise term a layout whose S3 fit is noisier (config 2's 0.3 m SMR spacing: 6.3" per
    component against 3.1") stated 10.4" where 8.4" was true; without the degrees of freedom,
    6 calibration fields (~20 tries, 28 parameters) stated 8.3" where 11" was true."""
    fit = table.metadata["fit"]
    residual = float(fit["residual_rot_rms_arcsec"]) * ARCSEC
    n_obs, rank = 6 * int(fit.get("n_poses", 0)), int(fit.get("rank", 0))
    inflate = n_obs / (n_obs - rank) if n_obs > rank > 0 else 1.0
    noise = float(table.metadata.get("measurement_sigma_rad", 0.0))
    return math.sqrt(max(residual * residual * inflate - noise * noise, 0.0))


def run(ctx: RunContext, phase: PhaseRef) -> None:
    if phase.fields is None:
        raise ConfigurationError("acquire needs fields or a grid", field=f"phases.{phase.key}")
    fields = np.asarray(phase.fields, float)
    params = dict(phase.params)
    table, source = calibration_source.resolve(ctx, str(params.get("calibration", "this")))
    ctx.summary["calibration_from"] = source
    char = ctx.characterisation
    if char is None:
        raise CalibrationError("acquire needs a characterisation",
                               hint="put a characterise phase first, or name an earlier run's "
                                    "calibration (it carries its characterisation)")
    method = str(params.get("compensation", "nearest"))
    if method == "model" and table is not None:
        table = model_compensation(ctx, phase, char, fields,
                                   str(params.get("calibration", "this")))
        method = "nearest"  # the model's table holds every acquisition field itself
    try:
        plan = plan_fields(char, fields, table, method=method)
    except ValueError as exc:
        raise ConfigurationError(f"a field cannot be reached: {exc}",
                                 field=f"phases.{phase.key}.grid") from exc
    optics = ctx.bench.optics
    if optics is None:
        raise ConfigurationError("acquire needs the bench optics (Ω_det)", field="optics",
                                 file=str(ctx.bench.path))
    errs = field_angle_errors(ctx, table, plan, fields, method)
    control0, charac, rate = errs.control0, errs.charac, errs.rate
    control, d_angle = errs.control, errs.d_angle
    done = set(ctx.store.done_indices(phase.key, fields))  # each point matched to its field
    todo = [i for i in range(len(fields)) if i not in done]
    ctx.summary.setdefault("points_planned", {})[phase.key] = len(fields)
    ctx.summary.setdefault("points", {})[phase.key] = len(done)
    ctx.log.info("acquisition_plan", fields=len(fields), done=len(done), todo=len(todo),
                 calibration=source, control_calibrated_arcsec=control0 / ARCSEC,
                 neighbour_rate_arcsec_per_unit=rate / ARCSEC,
                 control_max_arcsec=float(control.max()) / ARCSEC,
                 charac_arcsec=charac / ARCSEC,
                 angle_error_max_arcsec=float(d_angle.max()) / ARCSEC)
    radiometer = ctx.instrument("radiometer")
    radiometer.configure(range_a=_range(params), nplc=float(params.get("nplc", 1.0)))
    radiometer.zero_correct()
    samples = int(params.get("samples", DEFAULT_SAMPLES))
    if samples < 2 and todo:  # one reading has no standard error of its own
        ctx.log.warning("single_reading_uncertainty", samples=samples,
                        hint="u(BSDF) of each point leaves the signal noise out with one "
                             "reading; take samples >= 2 (10 is usual)")
    method = str(params.get("order", "motion"))
    model = time_model_for(ctx, samples, float(params.get("nplc", 1.0)))
    loop = None
    if str(params.get("fine_control", "table")) == "closed_loop":
        loop = closed_loop.LoopSettings.of(params)
        ctx.summary.setdefault("closed_loop", {"fields": 0, "within": 0, "moves": 0,
                                               "tries": 0})
    guard = motion_guard(ctx)
    model = ordering_model(model, params, keep_out=guard is not None
                           and guard.limits.keep_out is not None,
                           concurrent=bool(getattr(ctx.instrument("robot"), "concurrent_moves",
                                                   False)))
    park = park_pose(ctx)
    every_min = float(params.get("reference", {}).get("every_min", DEFAULT_REFERENCE_EVERY_MIN))
    source = SourceReference(ctx, phase, every_min * 60.0, optics.source_drift_rel_per_h)
    if todo:
        source.measure()
    # ordered (when no stored order serves) from where the reference leaves the sample: the
    # park, β = 0, the guard's check there teaching the ordering the moves it refuses
    start = (park.rotation, park.origin, 0.0)
    visit, reused = planned_visit(ctx, phase, plan, todo, model, method, start=start,
                                  refused=None if guard is None else
                                  guard_refusals(ctx, guard, plan))
    twin = ctx.twin
    # per-field values as Python floats once: indexing numpy arrays per point costs more
    angles, betas = fields.tolist(), plan.beta.tolist()
    controls, d_angles = control.tolist(), d_angle.tolist()
    bar = ctx.progress(phase.key, len(fields), len(done))
    loop_start = time.perf_counter()
    overlap = np.zeros(visit.size, dtype=bool)  # moves robot and stage make together
    if guard is not None and visit.size:  # every move of the order at once, measured geometry
        vp = guard.plan
        if vp is None or not _verified(vp, plan, visit):
            guard.verify_plan(ctx, plan.flange_rotation_s1[visit],
                              plan.flange_translation_s1[visit], plan.beta[visit],
                              plan.corrections(visit))
            vp = guard.plan
        verified = 0 if vp is None else int(vp.ok.sum())
        if vp is not None and vp.overlap is not None and model.overlap_moves:
            overlap = np.array(vp.overlap, dtype=bool)
        ctx.log.info("acquisition_moves_verified", moves=int(visit.size), clear=verified,
                     overlapped=int(overlap.sum()))
    # the forecast: what the loop executes (robot and stage together where verified clear);
    # the first move goes from where the reference left the sample (the park, β = 0)
    forecast = phase_point_times(plan, visit, model, (park.rotation, park.origin, 0.0),
                                 overlap=overlap)
    file_s = phase_point_times(plan, np.asarray(todo, dtype=np.int64), model,
                               (park.rotation, park.origin, 0.0))
    ctx.log.info("acquisition_order", method=method, fields=int(visit.size), reused=reused,
                 predicted_s=float(forecast.sum()), file_order_predicted_s=float(file_s.sum()))
    bar.set_forecast(forecast, ctx.clock.monotonic,
                     "twin time" if twin is not None else "bench time")
    try:
        _acquire_points(ctx, phase, plan, visit, source, samples, angles, betas,
                        controls, d_angles, bar, loop=loop, sigma_t=control0,
                        charac=charac)
    finally:
        if guard is not None:
            guard.plan = None
    bar.close()
    if source.renewals:
        ctx.summary.setdefault("references_renewed", {})[phase.key] = source.renewals
    ctx.summary.setdefault("acquire_loop_wall_s", {})[phase.key] = time.perf_counter() - loop_start
    ctx.summary["bsdf_vs_true"] = compare_with_truth(ctx.store.points(phase=phase.key))
    ctx.log.info("acquired", points=ctx.summary["points"][phase.key], planned=len(fields))


def _verified(vp: Any, plan: FieldPlan, visit: np.ndarray) -> bool:
    """Whether the guard's verified plan is of these moves (the ordering's last check)."""
    return (len(vp.ok) == visit.size
            and vp.rotation.tobytes() == plan.flange_rotation_s1[visit].tobytes()
            and vp.translation.tobytes() == plan.flange_translation_s1[visit].tobytes()
            and vp.beta.tobytes() == plan.beta[visit].tobytes())


def _acquire_points(ctx: RunContext, phase: PhaseRef, plan: FieldPlan, visit: np.ndarray,
                    source: SourceReference, samples: int, angles: list[Any],
                    betas: list[float], controls: list[float], d_angles: list[float],
                    bar: Any, *,
                    loop: closed_loop.LoopSettings | None = None, sigma_t: float = 0.0,
                    charac: float = 0.0) -> None:
    """Per field in visiting order: move (command k of the guard's verified plan), with
    ``loop`` measure S3 and correct until within its tolerance (the point's control error is
    then the loop's posterior estimate, per component scatter ``sigma_t``), read, BSDF and its
    1σ, store, log. The source reference is renewed between points when it is due. The stored
    orientation error is about the true S0 axes: the control error and S0's own fit σ (the
    BSDF's angle term has the latter in the characterisation error already). The angle term
    of u(BSDF) follows the measured profile (:class:`ProfileSlope`)."""
    from bsdf_instrument.store import PointRecord

    slopes = ProfileSlope()
    optics = ctx.bench.optics

    char = ctx.characterisation
    s0_sigma = 0.0 if char is None else float(char.s0_orientation_sigma_rad)

    for k, i in enumerate(visit.tolist()):
        th_i, ph_i, th_s, ph_s = angles[i]
        with logs.bound(field=i):
            if source.due():
                source.measure()
            ref = source.ref
            # robot and stage together where verified clear, else robot, then stage
            beta = None if loop is not None else move_together(
                ctx, *plan.pose(i), betas[i], planned=k, correction=plan.correction(i))
            if beta is None:
                move_robot(ctx, *plan.pose(i), planned=k, correction=plan.correction(i))
            control_i = controls[i]
            achieved = None
            if loop is not None:  # measure S3, correct until within tolerance
                res = closed_loop.settle(ctx, plan, i, loop, sigma_t=sigma_t)
                control_i = res.estimate_rad
                if char is not None and res.measured_rotation_s0 is not None:
                    achieved = tuple(float(a) for a in achieved_angles(
                        char, res.measured_rotation_s0, betas[i]))
                d_angles[i] = float(angle_error(control_i, charac))
                cl = ctx.summary["closed_loop"]
                cl["fields"] += 1
                cl["within"] += int(res.within)
                cl["moves"] += res.moves
                cl["tries"] += res.tries
                if not res.within:
                    ctx.log.warning("closed_loop_tolerance_not_reached",
                                    error_arcsec=float(np.linalg.norm(res.measured_s0)) / ARCSEC,
                                    moves=res.moves)
            joints = robot_joints(ctx)
            if beta is None:
                beta = move_stage(ctx, betas[i], planned=k)
            mean, sem, n, t = read_radiometer(ctx, samples)
            pt = point_from_reading(mean, sem, source, angles[i], slopes, optics, d_angles[i])
            budget, s_scat, s_scat_std, s_src = pt.budget, pt.s_scat, pt.s_scat_std, pt.s_src
            value, std = budget.bsdf, budget.u_c
            true = ctx.observe("point_measured", field_index=i).get("true_bsdf")
            rec = PointRecord(
                phase=phase.key, field_index=i, theta_i=th_i, phi_i=ph_i, theta_s=th_s,
                phi_s=ph_s, beta=float(beta), s_scat=float(s_scat),
                s_scat_std=float(s_scat_std), s_src=float(s_src),
                s_dark=float(ref["s_dark"]), bsdf=float(value), bsdf_std=float(std),
                orientation_error=math.hypot(control_i, s0_sigma), true_bsdf=true,
                time=float(t), joints=joints, achieved=achieved,  # type: ignore[arg-type]
                budget=budget,
            )
            if not ctx.store.add_point(rec):
                # (phase, field) was stored already: by another process on this run folder, which
                # the run lock prevents, or by a bug. The first measurement stands.
                ctx.log.warning("point_already_stored", index=i)
                bar.advance()
                continue
            ctx.log.debug("point_stored", bsdf=float(value), bsdf_std=float(std),
                          true_bsdf=true, beta_deg=math.degrees(beta), readings=n)
            ctx.observe("point_stored", phase=phase.key, field_index=i)  # live sinks (publish)
        ctx.summary["points"][phase.key] += 1
        bar.advance()


@dataclass(frozen=True)
class PointValue:
    """A point's BSDF budget and the signals it came from (A): S_scat = S_meas − S_dark with
    its 1σ, and S_src at the point's time."""

    budget: Any
    s_scat: float
    s_scat_std: float
    s_src: float


def point_from_reading(mean: float, sem: float, source: SourceReference, field: Sequence[float],
                       slopes: ProfileSlope, optics: Any, u_angle: float) -> PointValue:
    """Eq. 1 and its budget (:func:`bsdf_instrument.uncertainty.point_budget`) for a reading
    ``mean`` ± ``sem`` (A) at ``field`` (θi, φi, θs, φs rad) against the current source
    reference, the profile slope found so far and the field's angle error ``u_angle`` (rad).
    The one computation of a point: the acquire phase and the facility's BSDF plan call it."""
    ref = source.ref
    s_scat = mean - ref["s_dark"]
    s_scat_std = math.hypot(sem, ref["s_dark_std"])
    s_src, u_src, u_drift = source.s_src_terms()
    sens, angle_model = slopes.sensitivity(list(field), s_scat / s_src)
    budget = point_budget(
        s_meas=mean, u_meas=sem, s_dark=ref["s_dark"], u_dark=ref["s_dark_std"],
        s_src=s_src, s_src_reference=ref["s_src"], u_src_reference=u_src,
        u_src_drift=u_drift, omega_det=float(optics.omega_det_sr),
        u_omega_rel=float(getattr(optics, "omega_det_u_rel", 0.0)), theta_i=float(field[0]),
        u_linearity_rel=float(getattr(optics, "detector_linearity_u_rel", 0.0)),
        u_angle=u_angle, angle_sensitivity_rel=sens, angle_model=angle_model)
    return PointValue(budget, float(s_scat), float(s_scat_std), float(s_src))


#: the widest θs step (rad) over which a measured neighbour still gives the local slope
SLOPE_SPAN_RAD = math.radians(10.0)


class ProfileSlope:
    """The angle term's sensitivity from the *measured* profile, found along the run: the
    relative BSDF change per rad of θs between a point and the last point measured on its
    series (same θi, φi, φs; the motion order sweeps a series by β, so that neighbour was
    usually just measured), within :data:`SLOPE_SPAN_RAD`. With that slope s the relative
    sensitivity to the point's angle error dθ is √(tan²θi + 2·s²): the cos θi of eq. 1, the θs
    slope, and as much again for θi (a lobe that moves with the incidence; a Lambertian sample
    has s = 0 and keeps the cos θi term alone). A point with no measured neighbour yet (the
    first of its series, or one farther than the span) takes the paper's eq. 5 (RSS), the
    Lambertian assumption, √(tan²θi + tan²θs)."""

    def __init__(self) -> None:
        self.last: dict[tuple[float, float, float], tuple[float, float]] = {}

    def sensitivity(self, field: list[float], signal: float) -> tuple[float, str]:
        """(|∂ln BSDF/∂θ| in rad⁻¹, how it was found) for the point of ``field`` whose BSDF is
        proportional to ``signal`` along its series (S_scat/S_src: θi, Ω_det are constant)."""
        th_i, ph_i, th_s, ph_s = field
        key = (th_i, ph_i, ph_s)
        prev = self.last.get(key)
        if signal > 0:
            self.last[key] = (th_s, math.log(signal))
        if prev is None or signal <= 0 or not 1e-9 < abs(th_s - prev[0]) <= SLOPE_SPAN_RAD:
            return float(lambertian_relative_error(th_i, th_s, 1.0, 1.0)), ANGLE_LAMBERTIAN
        slope = (math.log(signal) - prev[1]) / (th_s - prev[0])
        return math.hypot(math.tan(th_i), math.sqrt(2.0) * slope), ANGLE_MEASURED


def compare_with_truth(points: list[Any]) -> dict[str, Any] | None:
    """Measured against true BSDF (where an observer gave the truth: the twin): median and
    worst relative deviation, and the share of points within 2σ of their own stated uncertainty."""
    pts = [p for p in points if p.true_bsdf is not None and p.true_bsdf > 0]
    if not pts:
        return None
    rel = np.array([p.bsdf / p.true_bsdf - 1 for p in pts])
    z = np.array([abs(p.bsdf - p.true_bsdf) / p.bsdf_std if p.bsdf_std > 0 else np.inf
                  for p in pts])
    le45 = np.array([max(p.theta_i, p.theta_s) <= math.radians(45) + 1e-9 for p in pts])
    return {
        "n": len(pts),
        "median_rel": float(np.median(rel)),
        "max_abs_rel": float(np.max(np.abs(rel))),
        "max_abs_rel_le45": float(np.max(np.abs(rel[le45]))) if le45.any() else None,
        "within_2sigma": float(np.mean(z <= 2)),
    }
