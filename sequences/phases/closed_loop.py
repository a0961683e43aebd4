"""Closed-loop fine control at acquisition (``acquire.fine_control: closed_loop``).

After the move to a field the tracker measures S3 (Table 2's statistic: the rotation vector of
the orientation error on the S0 axes). The pose is kept when the measured error is within
``tolerance_arcsec`` (geodesic); otherwise the robot moves again, to the *average* of the
commands every measurement so far implies (:func:`bsdf_instrument.planning.correction_for` of
each try, averaged on SO(3)), until within tolerance or after ``max_moves`` corrective moves.
Why the average: what a measurement shows is the residual systematic error (repeatable,
correctable) plus the move's non-repeatable error and the tracker's noise (neither repeats);
correcting by the last measurement alone would add the last move's random error to the next
command, the average converges on the systematic part. Below the non-repeatable error no
correction helps: there the loop works by selection — it keeps a move that measured small.

Cost per field: one S3 measurement per try plus the corrective moves; the bench time model's
``track_after_robot_move`` counts the first measurement in the ETA, the phase's summary counts
tries and moves.

Honest error. The kept try is selection-biased twice: the loop stops *because* a measurement
came out small, and that measurement carries the tracker's noise. With the measured components
m, the measurement's 1σ σ_n (the S3 fit covariance) and the expected scatter of the true error
σ_t per component (the calibration's after-compensation RMS), the Gaussian posterior of the true
error is m·σ_t²/(σ_t²+σ_n²) with variance σ_t²σ_n²/(σ_t²+σ_n²) per component; the point's
control error is that posterior's RMS per component, √(Σ shrunk²/3 + variance) — per S0
component like every other method's control error (Table 2's statistic) — not |m|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.planning import (
    FieldPlan,
    correction_for,
    orientation_error_s0,
    plan_fields,
)
from bsdf_instrument.rotations import exp_map, log_map
from bsdf_instrument.units import ARCSEC
from sequences.phases.common import measure_s3, move_robot, require_geometry
from sequences.phases.context import RunContext

Arr = NDArray[np.float64]
DEFAULT_TOLERANCE_ARCSEC = 8.0
DEFAULT_MAX_MOVES = 15


@dataclass(frozen=True)
class LoopSettings:
    """``acquire.closed_loop``: stop below ``tolerance_rad`` (geodesic) or after ``max_moves``
    corrective moves; ``smr_samples`` shots per SMR per measurement."""

    tolerance_rad: float = DEFAULT_TOLERANCE_ARCSEC * ARCSEC
    max_moves: int = DEFAULT_MAX_MOVES
    smr_samples: int = 1

    @classmethod
    def of(cls, params: dict[str, Any]) -> LoopSettings:
        d = dict(params.get("closed_loop") or {})
        return cls(float(d.get("tolerance_arcsec", DEFAULT_TOLERANCE_ARCSEC)) * ARCSEC,
                   int(d.get("max_moves", DEFAULT_MAX_MOVES)), int(d.get("smr_samples", 1)))


@dataclass(frozen=True)
class LoopResult:
    """The kept try: measured error (S0 axes, rad), its 1σ per component, the tries (S3
    measurements) and corrective moves made, the posterior RMS of the true error per
    component (rad), and the measured S3 rotation in S0 (the achieved pose)."""

    measured_s0: Arr
    sigma_rad: float
    tries: int
    moves: int
    estimate_rad: float
    within: bool
    measured_rotation_s0: Arr | None = None


def posterior_rms(measured: Arr, sigma_n: float, sigma_t: float) -> float:
    """RMS per component of the true error given the measured components (see the module
    docstring)."""
    vt, vn = sigma_t * sigma_t, sigma_n * sigma_n
    if vt + vn <= 0:
        return float(np.linalg.norm(measured)) / math.sqrt(3)
    shrink = vt / (vt + vn)
    return float(math.sqrt(float(np.sum((shrink * measured) ** 2)) / 3 + vt * vn / (vt + vn)))


def settle(ctx: RunContext, plan: FieldPlan, i: int, settings: LoopSettings,
           sigma_t: float) -> LoopResult:
    """Measure S3 at field ``i`` of ``plan`` (the robot is at its command) and correct until
    within tolerance or out of moves. The robot is left at the kept (last) pose."""
    char = ctx.characterisation
    geometry = require_geometry(ctx)
    f = plan.fields[i]
    cmd = plan
    k_cmd = i
    moves = 0
    implied: list[tuple[Arr, Arr]] = []
    while True:
        fit = measure_s3(ctx, char, geometry, cmd, k_cmd, settings.smr_samples)
        err = orientation_error_s0(cmd, k_cmd, fit.frame)
        sigma_n = float(np.sqrt(np.mean(np.diag(fit.covariance))))
        norm = float(np.linalg.norm(err))
        ctx.log.debug("closed_loop_try", move=moves, error_arcsec=norm / ARCSEC)
        if norm <= settings.tolerance_rad or moves >= settings.max_moves:
            return LoopResult(err, sigma_n, moves + 1, moves,
                              posterior_rms(err, sigma_n, sigma_t),
                              norm <= settings.tolerance_rad,
                              np.asarray(fit.frame.rotation, float))
        implied.append(correction_for(cmd, k_cmd, fit.frame))
        r_corr, t_corr = average_correction(implied)
        cmd = plan_fields(char, f[None], CompensationTable.single(f, r_corr, t_corr))
        k_cmd = 0
        move_robot(ctx, *cmd.pose(0), correction=cmd.correction(0))
        moves += 1


def average_correction(corrections: list[tuple[Arr, Arr]]) -> tuple[Arr, Arr]:
    """Mean of corrections (R, T): rotations averaged as rotation vectors about the first (they
    differ by arcseconds), translations arithmetically."""
    R0 = corrections[0][0]
    w = np.mean([log_map(R0.T @ R) for R, _ in corrections], axis=0)
    return R0 @ exp_map(w), np.mean([T for _, T in corrections], axis=0)
