"""The one preflight of a sequence on a bench, before anything is connected: ``bsdf-bench
sequence check``, ``bsdf-bench run SEQUENCE --dry-run`` and ``bsdf-bench run`` (through
:func:`sequences.runner.prepare_new`) all call :func:`run_preflight`, so they make the same
checks and report the same findings in the same words.

Two kinds of finding (docs/sequencer.md, "Preflight"): input that cannot run on this bench
(an instrument role missing, a driver name that is not registered, a twin parameter that does
not exist, a characterisation file missing or bad, a radiometer range the radiometer lacks, a
reused calibration that is missing or from another bench, a plan too large for the memory) is a
:class:`~drivers.errors.ConfigurationError`, raised at once (exit 2, one line naming the file,
line, field and value); planned moves that break a limit of the bench (``limits:``, and the
reachable α range :func:`bsdf_instrument.dryrun.alpha_bounds`) are the
:class:`~bsdf_instrument.dryrun.DryRunReport`'s violations (exit 1: ``--dry-run`` lists every
one, ``sequence check`` and ``run`` refuse with the first and the count). Each violation names
the step (``phases[2] acquire, field 14``, ``phases[2] acquire, park pose ...``,
``phases[0] characterise, stage angle 3 ...``) at its line in the sequence file.

The motion follows the phases (``sequences/phases``): characterise holds the robot at home while
the stage visits the characterisation angles and returns to 0; calibrate moves only the robot
(the stage stays where characterise left it); acquire parks the sample, turns the stage to the
dark angle and to 0, then per field moves the robot and turns the stage (both orders are checked,
so a motion-ordering change in acquire stays covered). The checks are those of
:func:`bsdf_instrument.limits.check_commands` on a nominal characterisation; at run time
:class:`sequences.phases.common.MotionGuard` repeats them on each move with the measured one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.alignment import AlphaTable
from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.config.yamlio import dotted, load_text
from bsdf_instrument.dryrun import (
    DryRunReport,
    StepNames,
    check_and_report,
    concat_commands,
    held_commands,
    nominal_characterisation,
    planned_fields,
    step_names,
)
from bsdf_instrument.frames import Frame
from bsdf_instrument.limits import Commands, SafetyLimits, Violation, check_commands
from bsdf_instrument.planning import Characterisation, FieldPlan
from bsdf_instrument.timing import BenchTimeModel
from bsdf_instrument.units import ARCSEC
from drivers.errors import ConfigurationError
from sequences.phases import bench_facts
from sequences.phases.vectors import Vectors, bench_characterisation

DARK_BETA_RAD = math.radians(90.0)  # sequences.phases.acquire.DARK_BETA_DEG
DEFAULT_PARK_SHIFT_M = (0.0, 0.0, 0.6)


def park_pose(bench: Any) -> Frame:
    """Where acquire parks the sample: the back ends' park translation (the twin's), else the
    default shift (:mod:`sequences.phases.bench_facts`)."""
    home = bench.geometry.home
    shift = bench_facts.park_translation_m(bench) or DEFAULT_PARK_SHIFT_M
    return Frame(home.rotation, home.origin + np.asarray(shift, float), "S2", "S1")


def _time_model(bench: Any, params: dict[str, Any]) -> BenchTimeModel:
    """The time model acquire orders with (:func:`sequences.phases.acquire.ordering_model` of
    :func:`~sequences.phases.acquire.bench_time_model`): the back ends' (the twin's own on a
    twin bench), else the default, with the bench's arm, the phase's readings and fine
    control, and the overlap the bench's keep-out and robot driver allow."""
    from sequences.phases.acquire import DEFAULT_SAMPLES, bench_time_model, ordering_model
    from sequences.phases.common import guarded_limits

    samples = int(params.get("samples", DEFAULT_SAMPLES))
    nplc = float(params.get("nplc", 1.0))
    limits = guarded_limits(bench)
    return ordering_model(bench_time_model(bench, samples, nplc), params,
                          keep_out=limits is not None and limits.keep_out is not None,
                          concurrent=_concurrent_robot(bench))


def _concurrent_robot(bench: Any) -> bool:
    """Whether the bench's robot driver starts a move without waiting for it (its class's
    ``concurrent_moves``; False without a robot or for a driver the registry lacks)."""
    from drivers.registry import resolve

    spec = bench.instruments.get("robot")
    if spec is None:
        return False
    try:
        return bool(getattr(resolve(spec.driver, "robot"), "concurrent_moves", False))
    except ConfigurationError:
        return False


@dataclass(frozen=True, eq=False)
class PlannedOrder:
    """An acquire phase's visiting order as the preflight made it: file indices, and the key
    of what it was made for (:func:`sequences.phases.acquire.order_key`), stored with a new run
    so the phase visits in this order instead of ordering again."""

    phase: str
    order: NDArray[np.int64]
    key: str


def _refused_moves(bench: Any, char: Characterisation, park: Commands, plan: FieldPlan,
                   beta_start: float, *, refusals: bool = True) -> Any:
    """The preflight's check of a candidate visiting order (plan indices) as the phase moves
    it — the park commands from ``beta_start``, then the fields, the joints followed from the
    home joints (the park takes the home turns, so the acquisition's joints do not depend on
    the phases before): a :class:`~sequences.phases.acquire.CheckedOrder` of the positions
    whose move it refuses (:data:`~sequences.phases.common.MOVE_KINDS`; none looked for
    without ``refusals``) and, with a keep-out, the moves robot and stage may make together
    (:func:`~bsdf_instrument.limits.overlap_clearance` from the park pose at β = 0, where the
    reference leaves the sample, as the phase's guard checks them; a refused move not)."""
    from bsdf_instrument.limits import overlap_clearance
    from sequences.phases.acquire import CheckedOrder
    from sequences.phases.common import MOVE_KINDS

    limits: SafetyLimits = getattr(bench, "safety_limits", None) or SafetyLimits()
    arm = getattr(bench, "arm", None)
    held = replace(park, index=np.full(len(park.index), -1, dtype=np.int64), steps=None)
    pose = park_pose(bench)

    def refused(order: np.ndarray) -> CheckedOrder:
        bad = np.zeros(0, dtype=np.int64)
        if refusals:
            cmds = Commands.from_plan(plan.take(order),
                                      phase=held.phase[0] if held.phase else None)
            res = check_commands(limits, char, concat_commands([held, cmds]),
                                 beta_start=beta_start, arm=arm)
            bad = np.unique(np.array([v.index for v in res.violations if v.kind in MOVE_KINDS
                                      and v.index is not None and v.index >= 0],
                                     dtype=np.int64))
        overlap = None
        if limits.keep_out is not None and len(order):
            R = np.concatenate([pose.rotation[None], plan.flange_rotation_s1[order]])
            t = np.concatenate([pose.origin[None], plan.flange_translation_s1[order]])
            b = np.concatenate([[0.0], plan.beta[order]])
            c = overlap_clearance(limits, char, R[:-1], t[:-1], R[1:], t[1:], b[:-1], b[1:])
            overlap = np.isfinite(c) & (c >= 0)
            overlap[bad] = False
        return CheckedOrder(bad, overlap)

    return refused


def _in_visiting_order(bench: Any, char: Characterisation, plan: FieldPlan, cmds: Commands,
                       fields: np.ndarray, params: dict[str, Any], orders: list[PlannedOrder],
                       park: Commands, beta_start: float, learn: bool = False) -> Commands:
    """The acquire commands in the order the phase visits them (``order: motion|file``), from
    the phase's one plan, ordered from the park (β = 0); with ``learn``, remade where the check
    refuses a move (:func:`sequences.phases.acquire.visiting_order`, :func:`_refused_moves`:
    the park commands ``park`` from ``beta_start``); where the model overlaps moves, the
    moves robot and stage may not make together learned as sequential the same way. The
    order (file indices) is added to
    ``orders`` when every field was planned (otherwise the run is refused anyway)."""
    from sequences.phases.acquire import order_key, visiting_order

    method = str(params.get("order", "motion"))
    model = _time_model(bench, params)
    pose = park_pose(bench)
    check = None  # what the ordering learns: refusals (with ``learn``), sequential moves
    if learn or model.overlap_moves:
        check = _refused_moves(bench, char, park, plan, beta_start, refusals=learn)
    order = visiting_order(plan, list(range(len(cmds.index))), model, method,
                           start=(pose.rotation, pose.origin, 0.0), refused=check)
    index = cmds.index[order]
    if len(index) == len(fields):
        orders.append(PlannedOrder(str(cmds.phase[0]) if cmds.phase else "", index,
                                   order_key(model, method, fields)))
    out = Commands.from_plan(plan.take(order), index=index, phase=cmds.phase[0]
                             if cmds.phase else None)
    return out if cmds.steps is None else replace(out, steps=step_names(cmds.steps).take(order))


class _Lines:
    """``file:line`` of a key path of the sequence file (its nearest key that has a line)."""

    def __init__(self, sequence: Any) -> None:
        self.file = str(getattr(sequence, "path", "<sequence>"))
        try:
            self.doc: Any = load_text(sequence.text, file=self.file)
        except (ConfigurationError, AttributeError):
            self.doc = None

    def line(self, path: tuple[str | int, ...]) -> int | None:
        return None if self.doc is None else self.doc.line_of(path)

    def at(self, path: tuple[str | int, ...]) -> str:
        line = self.line(path)
        return self.file if line is None else f"{self.file}:{line}"


def _phase_steps(lines: _Lines, ref: Any, n: int) -> StepNames:
    """``file:line: phases[i] kind, field k`` for the phase's n fields: the line of the field
    in a ``fields:`` list, else of the ``grid:`` (or ``fields: auto``) that made it; each name
    made when a message needs it."""
    base = ("phases", ref.index, ref.kind)
    listed = isinstance(ref.params.get("fields"), list)
    key = "fields" if "fields" in ref.params else "grid"
    where = lines.at((*base, key))
    head = f"phases[{ref.index}] {ref.kind}, field"

    def name(k: int) -> str:
        return f"{lines.at((*base, key, k)) if listed else where}: {head} {k}"

    return StepNames.of(name, n)


def _held_steps(lines: _Lines, ref: Any, betas: np.ndarray, given: bool) -> list[str]:
    """The characterise steps: the stage at each angle (the line of ``betas_deg[k]`` when the
    phase gives them), then back to 0."""
    base = ("phases", ref.index, ref.kind)
    out = [f"{lines.at((*base, 'betas_deg', k) if given else base)}: phases[{ref.index}] "
           f"characterise, stage angle {k} (β = {math.degrees(b):.4g} deg, robot at home)"
           for k, b in enumerate(betas)]
    return [*out, f"{lines.at(base)}: phases[{ref.index}] characterise, stage back to β = 0 "
                  "deg (robot at home)"]


def _park_steps(lines: _Lines, ref: Any) -> list[str]:
    where = f"{lines.at(('phases', ref.index, ref.kind))}: phases[{ref.index}] acquire, park pose"
    return [f"{where} (dark, β = {math.degrees(DARK_BETA_RAD):g} deg)",
            f"{where} (source reference, β = 0 deg)"]


def excluded_text(spec: Any) -> str | None:
    """What a phase's ``exclude:`` regions dropped, in words (None without regions):
    ``9 of 30 fields excluded: retro-reflection cone 6° (detector shadow) 4, specular cone 1°
    2, range θs 40..50° (cable) 3``; the one text of ``sequence check`` and ``--dry-run``."""
    excluded = getattr(spec, "excluded", ())
    if not excluded:
        return None
    total = sum(e.count for e in excluded)
    return (f"{total} of {spec.n_listed} fields excluded: "
            + ", ".join(f"{e.label} {e.count}" for e in excluded))


def exclusion_notes(sequence: Any) -> list[str]:
    """Per phase with ``exclude:`` regions, ``file:line: phases[i] kind: <excluded_text>`` at
    the line of its ``exclude:``."""
    lines = _Lines(sequence)
    out = []
    for spec in sequence.phases:
        text = excluded_text(spec)
        if text is not None:
            where = lines.at(("phases", spec.index, spec.kind, "exclude"))
            out.append(f"{where}: phases[{spec.index}] {spec.kind}: {text}")
    return out


def reused_table(ref: Any, sequence: Any = None) -> tuple[str, CompensationTable] | None:
    """(run folder, table) when acquire phase ``ref`` names another run's calibration; one
    that cannot be read is refused at the ``calibration`` line of ``sequence``."""
    from drivers.errors import CalibrationError
    from sequences.phases.calibration_source import load_run_table

    spec = str(ref.params.get("calibration", "this"))
    if ref.kind != "acquire" or spec in ("this", "none"):
        return None
    try:
        return spec, load_run_table(Path(spec))
    except CalibrationError as exc:
        path = ("phases", ref.index, ref.kind, "calibration")
        if sequence is None:
            raise ConfigurationError(exc.message, field=dotted(path), value=spec,
                                     hint=exc.hint) from None
        raise _sequence_error(sequence, path, exc.message, spec, exc.hint) from None


def characterisation_betas(bench: Any, sequence: Any,
                           file_betas: np.ndarray | None = None) -> np.ndarray:
    """The stage angles (rad) characterise will visit, which the α(β) table is tabulated at:
    the characterisation file's when the bench reads one, else the phase's ``betas_deg``, else
    the geometry's ``characterisation_betas_deg``."""
    if file_betas is not None:
        return np.asarray(file_betas, float)
    for spec in sequence.phases:
        if spec.kind == "characterise" and spec.params.get("betas_deg"):
            return np.radians(np.asarray(spec.params["betas_deg"], float))
    return np.asarray(bench.geometry.characterisation_betas, float)


def sequence_commands(bench: Any, sequence: Any, char: Characterisation,
                      file_betas: np.ndarray | None = None, notes: list[str] | None = None,
                      *, nominal: bool = True, orders: list[PlannedOrder] | None = None,
                      learn: frozenset[str] = frozenset()
                      ) -> tuple[list[tuple[str, int]], list[Commands], list[Violation]]:
    """(phase key, field count) per phase, the commands in motion order, early violations.
    ``file_betas``: the characterisation file's stage angles (rad), which characterise visits
    instead of the phase's or the geometry's when the bench reads the file.

    An acquire that reuses another run's calibration is planned with that table, so the
    commands checked carry the corrections the robot will get; every entry of the table is
    checked against the correction bound too. ``notes`` receives what was planned with what,
    ``orders`` each acquire phase's visiting order; the acquire phases named in ``learn``
    order learning the moves the check refuses. Each phase's fields are planned once."""
    from sequences.machine import phase_refs
    from sequences.phases.calibration_source import bound_violations, largest_correction

    limits: SafetyLimits = getattr(bench, "safety_limits", None) or SafetyLimits()
    g = bench.geometry
    lines = _Lines(sequence)
    counts: list[tuple[str, int]] = []
    chunks: list[Commands] = []
    early: list[Violation] = []
    notes = [] if notes is None else notes
    beta = 0.0  # the stage is homed at connection
    for ref in phase_refs(sequence):
        if ref.kind == "characterise":
            betas = characterisation_betas(bench, sequence, file_betas)
            given = file_betas is None and bool(ref.params.get("betas_deg"))
            chunks.append(held_commands(char, g.home, np.r_[betas, 0.0], ref.key,
                                        steps=_held_steps(lines, ref, betas, given)))
            counts.append((ref.key, 0))
            beta = 0.0
            continue
        if ref.fields is None:
            counts.append((ref.key, 0))
            continue
        fields = np.asarray(ref.fields, float).reshape(-1, 4)
        counts.append((ref.key, len(fields)))
        steps = _phase_steps(lines, ref, len(fields))
        reused = reused_table(ref, sequence)
        table = None if reused is None else reused[1]
        if reused is not None:
            rot, tr = largest_correction(reused[1])
            where = f"{lines.at(('phases', ref.index, ref.kind, 'calibration'))}: " \
                    f"phases[{ref.index}] acquire, calibration: "
            early += [replace(v, message=where + v.message)
                      for v in bound_violations(reused[1], limits, ref.key)]
            notes.append(f"{ref.key}: planned with the corrections of run {reused[0]} "
                         f"({len(reused[1])} entries, largest {rot:.4g} arcsec and "
                         f"{1e3 * tr:.4g} mm; bound {_bound_text(limits)}), as the robot gets "
                         "them")
        method = str(ref.params.get("compensation", "nearest"))
        plan, cmds, bad = planned_fields(char, ref.key, fields, table, nominal=nominal,
                                         steps=steps, method=method)
        early += bad
        if cmds is None or plan is None:
            continue
        if ref.kind == "calibrate":  # robot only: the stage stays at β
            chunks.append(replace(cmds, beta=np.full(len(cmds.beta), beta)))
        else:
            park = held_commands(char, park_pose(bench), [DARK_BETA_RAD, 0.0], ref.key,
                                 home_turns=True, steps=_park_steps(lines, ref))
            chunks.append(park)
            cmds = _in_visiting_order(bench, char, plan, cmds, fields, dict(ref.params),
                                      [] if orders is None else orders, park, beta,
                                      ref.key in learn)
            chunks.append(cmds)
            beta = float(cmds.beta[-1])
    return counts, chunks, early


def _bound_text(limits: SafetyLimits) -> str:
    rot, tr = limits.max_correction_rotation_rad, limits.max_correction_translation_m
    return (f"{'unset' if rot is None else f'{rot / ARCSEC:.4g} arcsec'} and "
            f"{'unset' if tr is None else f'{1e3 * tr:.4g} mm'}")


# --- what would fail once connected: refused before --------------------------------------
def _sequence_error(sequence: Any, path: tuple[str | int, ...], message: str, value: object,
                    hint: str | None = None) -> ConfigurationError:
    """A ConfigurationError at ``path`` of the sequence file, with its line."""
    try:
        line = load_text(sequence.text, file=str(sequence.path)).line_of(path)
    except ConfigurationError:
        line = None
    return ConfigurationError(message, file=str(sequence.path), line=line, field=dotted(path),
                              value=value, hint=hint)


def range_problem(bench: Any, range_a: float) -> str | None:
    """Why the bench's radiometer would refuse the fixed range ``range_a`` (A) when acquire
    configures it, or None (accepted, or a driver whose ranges are not known here)."""
    spec = bench.instruments.get("radiometer")
    if spec is None:
        return None
    ranges = bench_facts.radiometer_ranges_a(bench)
    if ranges is not None:  # a back end that takes one of its ranges exactly (the twin's)
        if any(math.isclose(range_a, r) for r in ranges):
            return None
        return f"the twin radiometer's ranges are {[float(r) for r in ranges]} A"
    if spec.driver in ("keithley6485", "keithley6487"):  # snapped up to a standard range
        from drivers.keithley6485 import RANGES_A, range_for

        try:
            range_for(range_a)
        except ValueError:
            return (f"the {spec.driver} ranges are {RANGES_A[0]:g} ... {RANGES_A[-1]:g} A "
                    "(5 % over-range)")
    return None


def check_radiometer_settings(bench: Any, sequence: Any) -> None:
    """Refuse an acquire ``range_a`` the bench's radiometer would refuse after the moves."""
    for spec in sequence.phases:
        value = spec.params.get("range_a", "auto") if spec.kind == "acquire" else "auto"
        if value in (None, "auto"):
            continue
        problem = range_problem(bench, float(value))
        if problem is not None:
            raise _sequence_error(sequence, ("phases", spec.index, spec.kind, "range_a"),
                                  f"range {float(value):g} A is not a range of this bench's "
                                  f"radiometer: {problem}", value,
                                  hint="write `auto` or one of the ranges")


def reads_characterisation_file(bench: Any) -> bool:
    """Whether characterise will read the bench's ``characterisation_file``: unless the
    instruments are the twin's (its theodolite gives the vectors)."""
    from sequences.runner import uses_twin

    return not uses_twin(bench)


def file_characterisation(bench: Any, sequence: Any) -> Vectors | None:
    """The bench's characterisation file, read and checked now, when a characterise phase
    will use it (None otherwise); refused like the phase would refuse it, but before, at the
    line of the bench's ``characterisation_file``."""
    if not any(spec.kind == "characterise" for spec in sequence.phases):
        return None
    if not reads_characterisation_file(bench):
        return None
    try:
        return bench_characterisation(bench)
    except ConfigurationError as exc:
        if exc.file == str(bench.path) and exc.line is None and hasattr(bench, "locate"):
            raise bench.locate(exc) from None
        raise


def check_inputs(bench: Any, sequence: Any, *, available_bytes: int | None = None) -> None:
    """What the run would refuse only after connecting (the tracker initialised, the robot
    powered, the stage homed), refused before anything is built: a plan that cannot fit in
    memory (checked first, before anything is planned), a radiometer range the bench's
    radiometer does not have, a characterisation file that is missing or bad.
    ``available_bytes``: the memory figure to compare with (default: the machine's)."""
    from sequences.memory import check_memory

    check_memory(sequence, available=available_bytes)
    check_radiometer_settings(bench, sequence)
    file_characterisation(bench, sequence)


def preflight(bench: Any, sequence: Any, characterisation: Characterisation | None = None
              ) -> DryRunReport:
    """Every command of the sequence checked against ``bench.safety_limits``."""
    limits: SafetyLimits = getattr(bench, "safety_limits", None) or SafetyLimits()
    bench.require("geometry")
    nominal = characterisation is None
    vectors = file_characterisation(bench, sequence) if nominal else None
    file_betas = None if vectors is None else vectors.betas
    # α(β) is tabulated at the angles characterise will visit (file, phase or geometry)
    geometry = replace(bench.geometry, characterisation_betas=characterisation_betas(
        bench, sequence, file_betas))
    char = characterisation or nominal_characterisation(geometry)
    if vectors is not None:  # the run's α(β) and V_incident are the file's, exactly
        table = AlphaTable.from_vectors(vectors.betas, vectors.incident_s0,
                                        vectors.observation_s0)
        char = replace(char, alpha_table=table, incident_s0=np.asarray(table.v_incident))
    reused: list[str] = []
    # the α range has the as-built margin only when α(β) is the nominal one
    orders: list[PlannedOrder] = []
    counts, chunks, early = sequence_commands(bench, sequence, char, file_betas, notes=reused,
                                              nominal=nominal and vectors is None,
                                              orders=orders)
    lever = float(np.linalg.norm(char.tool.origin))
    notes = ["motion as the sequencer moves: characterise at home (stage through the angles and "
             "back to 0), calibrate robot only, acquire park + dark/reference then per field in "
             "the phase's visiting order; calibrate and `calibration: this` are planned without "
             "corrections, each of which is bounded by limits.correction "
             f"({_bound_text(limits)}: a real command differs by at most "
             f"{limits.correction_allowance_m(lever):.3g} m at the flange)", *reused]
    arm = getattr(bench, "arm", None)
    if arm is not None and limits.joints is not None:
        from bsdf_instrument.joint_checks import branch_text

        notes.append(f"robot moves followed in joint space on the {arm.model.name}'s "
                     f"{branch_text(arm.branch)} from the home joints (straight moves: reach, "
                     "branch, path, joint limits, singularity margins, joint excursion)")
    else:
        notes.append("joint-space checks not made (they need the bench's `arm:` section and "
                     "`limits.joints`)")
    if nominal:
        notes.append("nominal characterisation: each move is checked again at run time with the "
                     "measured one")
    notes.extend(exclusion_notes(sequence))
    report = check_and_report(limits, char, counts, chunks, early, nominal=nominal,
                              beta_start=0.0, notes=notes, arm=arm)
    learn = _learning_phases(sequence, report)
    if learn:  # an order the check refuses a move of: remade avoiding the refused moves
        orders = []
        counts, chunks, early = sequence_commands(bench, sequence, char, file_betas, notes=[],
                                                  nominal=nominal and vectors is None,
                                                  orders=orders, learn=learn)
        notes.append(f"{', '.join(sorted(learn))}: the visiting order was remade avoiding the "
                     f"moves the check refused ({report.violations[0].message})")
        report = check_and_report(limits, char, counts, chunks, early, nominal=nominal,
                                  beta_start=0.0, notes=notes, arm=arm)
    return replace(report, orders=tuple(orders))


def _learning_phases(sequence: Any, report: DryRunReport) -> frozenset[str]:
    """The motion-ordered acquire phases of which the check refused a move (not a pose:
    :data:`~sequences.phases.common.MOVE_KINDS`), which another visiting order may avoid."""
    from sequences.machine import phase_refs
    from sequences.phases.common import MOVE_KINDS

    motion = {ref.key for ref in phase_refs(sequence) if ref.kind == "acquire"
              and str(ref.params.get("order", "motion")) == "motion"}
    return frozenset(v.phase for v in report.violations
                     if v.kind in MOVE_KINDS and v.phase in motion)


# --- the one engine: sequence check, run --dry-run and run -------------------------------
#: the instrument roles each phase drives
PHASE_ROLES = {"characterise": ("tracker", "robot", "stage"), "calibrate": ("tracker", "robot"),
               "acquire": ("robot", "stage", "radiometer")}


def check_roles(bench: Any, sequence: Any) -> None:
    """Refuse a sequence whose phases need an instrument (or the geometry) the bench lacks."""
    needed = [role for spec in sequence.phases for role in PHASE_ROLES.get(spec.kind, ())]
    bench.require("geometry", *dict.fromkeys(needed))


def check_drivers(bench: Any) -> None:
    """Refuse a ``driver:`` the registry cannot resolve for its role (a typo gets "did you
    mean"), at its line in the bench file; the class is found, nothing is built."""
    from drivers.registry import resolve

    for role, spec in bench.instruments.items():
        try:
            resolve(spec.driver, role)
        except ConfigurationError as exc:
            locate = getattr(bench, "locate", None)
            raise (locate(exc, f"instruments.{role}.") if locate else exc) from None


def check_calibration_sources(bench: Any, sequence: Any) -> None:
    """Refuse an acquire that names an earlier run's calibration that is missing or was made
    on another bench configuration, at the ``calibration`` line of the sequence file. (Its
    entries beyond this bench's ``limits.correction`` are limit violations of the report.)"""
    from sequences.machine import phase_refs

    for ref in phase_refs(sequence):
        reused = reused_table(ref, sequence)
        if reused is None:
            continue
        folder, table = reused
        made_for = table.metadata.get("bench_config_hash")
        if made_for != bench.config_hash:
            raise _sequence_error(
                sequence, ("phases", ref.index, ref.kind, "calibration"),
                f"the calibration of run {folder} was made on another bench configuration "
                f"(config hash {str(made_for)[:12]}…, this bench {bench.config_hash[:12]}…)",
                folder, hint="calibrate on this bench, or use the bench file that run used")


def run_preflight(bench: Any, sequence: Any, *, available_bytes: int | None = None
                  ) -> DryRunReport:
    """Every check of a sequence on a bench before anything is built or connected, the same
    for ``sequence check``, ``run --dry-run`` and ``run``: input findings raise a
    ConfigurationError (exit 2), in this order: instrument roles, driver names, twin
    parameters, plan size against memory, radiometer range, characterisation file, reused
    calibrations; then the limits over every planned move, returned as the report (its
    violations: exit 1, :func:`refuse_violations`)."""
    from sequences.memory import memory_refused
    from sequences.runner import check_twin  # the composition root knows the twin

    check_roles(bench, sequence)
    check_drivers(bench)
    check_twin(bench)
    with memory_refused(sequence):  # a MemoryError despite the estimate: exit 2, with it
        check_inputs(bench, sequence, available_bytes=available_bytes)
        check_calibration_sources(bench, sequence)
        return preflight(bench, sequence)


def refuse_violations(report: DryRunReport) -> None:
    """Raise :class:`~drivers.errors.LimitViolation` (exit 1) with the report's first
    violation and the count, when there is any (``sequence check`` and ``run``)."""
    from bsdf_instrument.limits import raise_if

    raise_if(report.violations)
