"""The dry run of a sequence as THIS sequencer will move: every pose, β and limit check of the
whole sequence, before anything is connected (``bsdf-bench run SEQUENCE --dry-run``, and the
check :func:`sequences.runner.prepare_new` makes before a run starts).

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
from dataclasses import replace
from typing import Any

import numpy as np

from bsdf_instrument.alignment import field_alpha
from bsdf_instrument.dryrun import DryRunReport, PhaseSummary, nominal_characterisation
from bsdf_instrument.frames import Frame
from bsdf_instrument.limits import Commands, SafetyLimits, Violation, check_commands
from bsdf_instrument.planning import Characterisation, plan_fields

DARK_BETA_RAD = math.radians(90.0)  # sequences.phases.acquire.DARK_BETA_DEG
DEFAULT_PARK_SHIFT_M = (0.0, 0.0, 0.6)


def _held(char: Characterisation, flange: Frame, betas: np.ndarray, phase: str) -> Commands:
    """The robot holding ``flange`` while the stage visits ``betas``."""
    k = len(betas)
    s3 = char.s1_in_s0.compose(flange).compose(char.tool)
    rep = lambda a: np.broadcast_to(a, (k, *np.shape(a))).copy()  # noqa: E731
    return Commands(np.asarray(betas, float), rep(flange.rotation), rep(flange.origin),
                    rep(s3.rotation), rep(s3.origin), rep(np.eye(3)), np.zeros((k, 3)),
                    np.arange(k), None, (phase,) * k)


def _fields(char: Characterisation, key: str, fields: np.ndarray
            ) -> tuple[Commands | None, list[Violation]]:
    """Plan a phase's fields; a field outside the characterised α range is a violation."""
    f = np.asarray(fields, float).reshape(-1, 4)
    alpha = np.asarray(field_alpha(f[:, 0], f[:, 1], f[:, 2], f[:, 3]), float)
    lo, hi = float(char.alpha_table.alpha.min()), float(char.alpha_table.alpha.max())
    ok = np.isfinite(alpha) & (alpha >= lo) & (alpha <= hi)
    bad = []
    for i in np.flatnonzero(~ok):
        deg = tuple(round(math.degrees(a), 4) for a in f[i])
        bad.append(Violation(
            "alpha_range", f"{key} field {i} (θi, φi, θs, φs) = {deg} deg: α = "
            f"{math.degrees(alpha[i]):.4g} deg is outside the characterised range "
            f"[{math.degrees(lo):.4g}, {math.degrees(hi):.4g}] deg", math.degrees(alpha[i]),
            math.degrees(hi), "deg", int(i), deg, key))  # type: ignore[arg-type]
    idx = np.flatnonzero(ok)
    if not idx.size:
        return None, bad
    return Commands.from_plan(plan_fields(char, f[idx]), index=idx, phase=key), bad


def park_pose(bench: Any) -> Frame:
    """Where acquire parks the sample: the twin's park translation, else the default shift."""
    home = bench.geometry.home
    shift = ((bench.twin or {}).get("robot", {}) or {}).get("park_translation_m",
                                                             DEFAULT_PARK_SHIFT_M)
    return Frame(home.rotation, home.origin + np.asarray(shift, float), "S2", "S1")


def sequence_commands(bench: Any, sequence: Any, char: Characterisation
                      ) -> tuple[list[tuple[str, int]], list[Commands], list[Violation]]:
    """(phase key, field count) per phase, the commands in motion order, early violations."""
    from sequences.machine import phase_refs

    g = bench.geometry
    counts: list[tuple[str, int]] = []
    chunks: list[Commands] = []
    early: list[Violation] = []
    beta = 0.0  # the stage is homed at connection
    for ref in phase_refs(sequence):
        if ref.kind == "characterise":
            betas_deg = ref.params.get("betas_deg")
            betas = (np.radians(np.asarray(betas_deg, float)) if betas_deg
                     else np.asarray(g.characterisation_betas, float))
            chunks.append(_held(char, g.home, np.r_[betas, 0.0], ref.key))
            counts.append((ref.key, 0))
            beta = 0.0
            continue
        if ref.fields is None:
            counts.append((ref.key, 0))
            continue
        counts.append((ref.key, len(ref.fields)))
        cmds, bad = _fields(char, ref.key, ref.fields)
        early += bad
        if cmds is None:
            continue
        if ref.kind == "calibrate":  # robot only: the stage stays at β
            chunks.append(replace(cmds, beta=np.full(len(cmds.beta), beta)))
        else:
            chunks.append(_held(char, park_pose(bench), np.array([DARK_BETA_RAD, 0.0]),
                                f"{ref.key}"))
            chunks.append(cmds)
            beta = float(cmds.beta[-1])
    return counts, chunks, early


def _concat(cmds: list[Commands]) -> Commands:
    cat = lambda name: np.concatenate([getattr(c, name) for c in cmds])  # noqa: E731
    fields = np.concatenate([np.full((len(c.beta), 4), np.nan) if c.fields is None else c.fields
                             for c in cmds])
    phase = tuple(p for c in cmds for p in (c.phase or ("",) * len(c.beta)))
    return Commands(cat("beta"), cat("flange_R_s1"), cat("flange_t_s1"), cat("s3_R"),
                    cat("s3_o"), cat("r_corr"), cat("t_corr"), cat("index").astype(np.int64),
                    fields, phase)


def preflight(bench: Any, sequence: Any, characterisation: Characterisation | None = None
              ) -> DryRunReport:
    """Every command of the sequence checked against ``bench.safety_limits``."""
    limits: SafetyLimits = getattr(bench, "safety_limits", None) or SafetyLimits()
    bench.require("geometry")
    nominal = characterisation is None
    char = characterisation or nominal_characterisation(bench.geometry)
    counts, chunks, early = sequence_commands(bench, sequence, char)
    result = None
    found = list(early)
    all_cmds = _concat(chunks) if chunks else None
    if all_cmds is not None:
        result = check_commands(limits, char, all_cmds, beta_start=0.0)
        found += list(result.violations)
    order = {k: j for j, (k, _) in enumerate(counts)}
    found.sort(key=lambda v: (order.get(v.phase or "", -1), -1 if v.index is None else v.index))
    phases = []
    for key, n in counts:
        mine = [v for v in found if v.phase == key]
        by_kind: dict[str, int] = {}
        for v in mine:
            by_kind[v.kind] = by_kind.get(v.kind, 0) + 1
        planned, bmin, bmax, clr = 0, None, None, None
        if all_cmds is not None and all_cmds.phase is not None and result is not None:
            sel = np.array([p == key for p in all_cmds.phase], bool)
            planned = int(sel.sum())
            if planned:
                b = np.degrees(all_cmds.beta[sel])
                bmin, bmax = float(b.min()), float(b.max())
                if limits.keep_out is not None:
                    clr = float(result.clearance_m[sel].min())
        phases.append(PhaseSummary(key, n, planned, len(mine), by_kind, bmin, bmax, clr))
    clearance = None
    if limits.keep_out is not None and result is not None:
        clearance = float(result.clearance_m.min(initial=math.inf))
    lever = float(np.linalg.norm(char.tool.origin))
    notes = ["motion as the sequencer moves: characterise at home (stage through the angles and "
             "back to 0), calibrate robot only, acquire park + dark/reference then per field; "
             "poses planned without corrections, a real command differs by at most the "
             f"correction bound ({limits.correction_allowance_m(lever):.3g} m at the flange)"]
    if nominal:
        notes.append("nominal characterisation: each move is checked again at run time with the "
                     "measured one")
    return DryRunReport(tuple(phases), tuple(found), dict(result.margins) if result else {},
                        clearance, limits.correction_allowance_m(lever),
                        tuple(limits.unchecked()), nominal, tuple(notes))
