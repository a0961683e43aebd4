"""How long a measurement takes on the bench: a kinematic time model of robot, stage and readings.

A point of an acquisition costs the robot move to its flange pose and the stage move to its β —
the two move at the same time, so the slower one counts — then the readings: the radiometer
integration and, optionally after a robot move, a tracker measurement of the sample frame S3
(the acquire phase does not re-measure S3; a validation run does). A move that
does not change the commanded value (below ``*_min_move_*``) costs nothing: no motion, no settling
and no new tracker measurement.

Moves follow trapezoidal velocity profiles (constant acceleration up to the speed limit, cruise,
symmetric deceleration). The robot profile is the slower of its reorientation (geodesic angle of
the flange rotation) and its translation (flange displacement), plus a settling time for the arm's
vibration to decay. Defaults are typical of a large industrial arm moving a sample at reduced
(collaborative-style) speed and a motorised precision rotation stage; they are parameters, not
measured facts: fit them to a real bench by timing a few moves.

Pure computation, vectorised over moves; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument.planning import FieldPlan

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class BenchTimeModel:
    """Kinematic and reading-time parameters (SI: s, rad, m).

    Robot (flange in S1): ``robot_angular_speed_rad_s`` / ``robot_angular_accel_rad_s2`` limit
    the reorientation, ``robot_linear_speed_m_s`` / ``robot_linear_accel_m_s2`` the translation;
    ``robot_settle_s`` is waited after every robot move. Stage: ``stage_speed_rad_s``,
    ``stage_accel_rad_s2``, ``stage_settle_s``. Radiometer: one reading of ``radiometer_samples``
    samples integrates ``samples × nplc / line_frequency_hz`` plus ``radiometer_overhead_s``
    (range/trigger/transfer). ``tracker_measure_s`` is one S3 measurement (all sample SMRs),
    paid after each robot move only when ``track_after_robot_move`` — the acquire phase reads
    without re-measuring S3 (its control error is the calibration's residual), a Table-2 style
    validation measures S3 at every field. Moves smaller than ``robot_min_move_rad`` /
    ``robot_min_move_m`` / ``stage_min_move_rad`` are not commanded.
    """

    robot_angular_speed_rad_s: float = math.radians(20.0)
    robot_angular_accel_rad_s2: float = math.radians(40.0)
    robot_linear_speed_m_s: float = 0.25
    robot_linear_accel_m_s2: float = 0.5
    robot_settle_s: float = 1.0
    stage_speed_rad_s: float = math.radians(20.0)
    stage_accel_rad_s2: float = math.radians(80.0)
    stage_settle_s: float = 0.2
    radiometer_samples: int = 5
    radiometer_nplc: float = 1.0
    line_frequency_hz: float = 50.0
    radiometer_overhead_s: float = 0.1
    tracker_measure_s: float = 2.0
    track_after_robot_move: bool = False
    robot_min_move_rad: float = 1e-9
    robot_min_move_m: float = 1e-9
    stage_min_move_rad: float = 1e-9

    def __post_init__(self) -> None:
        for name in ("robot_angular_speed_rad_s", "robot_angular_accel_rad_s2",
                     "robot_linear_speed_m_s", "robot_linear_accel_m_s2", "stage_speed_rad_s",
                     "stage_accel_rad_s2", "line_frequency_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"time model: {name} must be a positive number, got {v!r}")
        for name in ("robot_settle_s", "stage_settle_s", "radiometer_nplc",
                     "radiometer_overhead_s", "tracker_measure_s", "robot_min_move_rad",
                     "robot_min_move_m", "stage_min_move_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"time model: {name} must be >= 0, got {v!r}")
        if int(self.radiometer_samples) != self.radiometer_samples or self.radiometer_samples < 1:
            raise ValueError(
                f"time model: radiometer_samples must be a whole number >= 1, "
                f"got {self.radiometer_samples!r}"
            )

    @property
    def read_s(self) -> float:
        """One radiometer reading: samples × NPLC / line frequency + overhead (s)."""
        return (self.radiometer_samples * self.radiometer_nplc / self.line_frequency_hz
                + self.radiometer_overhead_s)


DEFAULT_TIME_MODEL = BenchTimeModel()


def trapezoid_time(distance: ArrayLike, speed: float, accel: float) -> Arr:
    """Duration (s) of a rest-to-rest move over ``distance`` (≥ 0, any unit) with a trapezoidal
    (or, when too short to reach ``speed``, triangular) velocity profile."""
    d = np.abs(np.asarray(distance, dtype=float))
    reach = speed * speed / accel  # distance needed to accelerate to speed and stop again
    return np.where(d < reach, 2.0 * np.sqrt(d / accel), d / speed + speed / accel)


def rotation_angle_between(Ra: ArrayLike, Rb: ArrayLike) -> Arr:
    """Geodesic angle (rad) between rotation stacks ``(..., 3, 3)``, accurate near 0 and π."""
    M = np.swapaxes(np.asarray(Ra, float), -1, -2) @ np.asarray(Rb, float)
    s = 0.5 * np.sqrt((M[..., 2, 1] - M[..., 1, 2]) ** 2 + (M[..., 0, 2] - M[..., 2, 0]) ** 2
                      + (M[..., 1, 0] - M[..., 0, 1]) ** 2)
    c = 0.5 * (np.trace(M, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def robot_move_time(
    R_from: ArrayLike, t_from: ArrayLike, R_to: ArrayLike, t_to: ArrayLike,
    model: BenchTimeModel = DEFAULT_TIME_MODEL,
) -> Arr:
    """Robot move duration (s) between flange poses (rotation ``(..., 3, 3)``, translation
    ``(..., 3)`` m): the slower of the rotation and translation profiles, plus settling; 0 when
    the pose does not change."""
    angle = rotation_angle_between(R_from, R_to)
    dist = np.linalg.norm(np.asarray(t_to, float) - np.asarray(t_from, float), axis=-1)
    return robot_time_for(angle, dist, model)


def robot_time_for(angle: ArrayLike, dist: ArrayLike, model: BenchTimeModel) -> Arr:
    """Robot move duration (s) for a reorientation ``angle`` (rad) and a displacement ``dist``
    (m): the slower profile plus settling, 0 below the no-move thresholds."""
    move = np.maximum(
        trapezoid_time(angle, model.robot_angular_speed_rad_s, model.robot_angular_accel_rad_s2),
        trapezoid_time(dist, model.robot_linear_speed_m_s, model.robot_linear_accel_m_s2),
    )
    return np.where(robot_moves(angle, dist, model), move + model.robot_settle_s, 0.0)


def robot_moves(angle: ArrayLike, dist: ArrayLike, model: BenchTimeModel) -> NDArray[np.bool_]:
    """Whether a pose change of ``angle`` rad and ``dist`` m is commanded as a robot move."""
    return ((np.asarray(angle) > model.robot_min_move_rad)
            | (np.asarray(dist) > model.robot_min_move_m))


def stage_move_time(
    beta_from: ArrayLike, beta_to: ArrayLike, model: BenchTimeModel = DEFAULT_TIME_MODEL
) -> Arr:
    """Stage move duration (s) from ``beta_from`` to ``beta_to`` (rad), settling included; 0 when
    β does not change. The stage does not wrap: β is a travel, not an angle modulo 2π."""
    d = np.abs(np.asarray(beta_to, float) - np.asarray(beta_from, float))
    move = trapezoid_time(d, model.stage_speed_rad_s, model.stage_accel_rad_s2)
    return np.where(d > model.stage_min_move_rad, move + model.stage_settle_s, 0.0)


def point_time(
    robot_s: ArrayLike, stage_s: ArrayLike, robot_moved: ArrayLike,
    model: BenchTimeModel = DEFAULT_TIME_MODEL,
) -> Arr:
    """Cost (s) of one point: max(robot, stage) (concurrent moves) + the radiometer reading + a
    tracker measurement of S3 where the robot moved (if the model tracks after moves)."""
    moved = np.asarray(robot_moved, dtype=bool) & model.track_after_robot_move
    return (np.maximum(np.asarray(robot_s, float), np.asarray(stage_s, float)) + model.read_s
            + np.where(moved, model.tracker_measure_s, 0.0))


def point_times(
    plan: FieldPlan, order: ArrayLike, model: BenchTimeModel = DEFAULT_TIME_MODEL
) -> Arr:
    """Per-point cost (s) of visiting the fields of ``plan`` in ``order``.

    The first point is taken as reached (robot and stage already there; it pays its readings and,
    if the model tracks after moves, one tracker measurement); every later point pays the move
    from its predecessor.
    """
    idx = np.asarray(order, dtype=np.int64)
    if idx.ndim != 1:
        raise ValueError(f"order must be a 1-D array of field indices, got shape {idx.shape}")
    if idx.size == 0:
        return np.zeros(0)
    R = plan.flange_rotation_s1[idx]
    t = plan.flange_translation_s1[idx]
    b = plan.beta[idx]
    angle = rotation_angle_between(R[:-1], R[1:])
    dist = np.linalg.norm(t[1:] - t[:-1], axis=-1)
    robot = robot_move_time(R[:-1], t[:-1], R[1:], t[1:], model)
    stage = stage_move_time(b[:-1], b[1:], model)
    moved = np.concatenate([[True], robot_moves(angle, dist, model)])
    return point_time(np.concatenate([[0.0], robot]), np.concatenate([[0.0], stage]), moved, model)


def sequence_time(
    plan: FieldPlan, order: ArrayLike | None = None, model: BenchTimeModel = DEFAULT_TIME_MODEL
) -> float:
    """Total simulated duration (s) of visiting the fields of ``plan`` in ``order`` (file order
    when None); see :func:`point_times`."""
    if order is None:
        order = np.arange(len(plan))
    return float(np.sum(point_times(plan, order, model)))
