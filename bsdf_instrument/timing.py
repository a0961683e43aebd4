"""How long a measurement takes on the bench: a kinematic time model of robot, stage and readings.

A point of an acquisition costs the robot move to its flange pose and the stage move to its β —
the two move at the same time where the keep-out check of both moving together passes, so the
slower one counts (``overlap_moves``; else one after the other, robot + stage) — then the
readings: the radiometer integration and, optionally after a robot move, a tracker measurement
of the sample frame S3 (the acquire phase does not re-measure S3; a validation run does).
A move that does not change the commanded value (below ``*_min_move_*``) costs nothing: no
motion, no settling and no new tracker measurement.

Moves follow trapezoidal velocity profiles (constant acceleration up to the speed limit, cruise,
symmetric deceleration). With an arm (``BenchTimeModel.arm``, the bench file's ``arm:``) a robot
move is timed in joint space: each pose's joints on the arm's branch (the controller's nominal
inverse kinematics, the 2π copy nearest the home joints), and the move lasts as long as its
slowest joint — a trapezoid over |Δq_j| at min(``robot_joint_speed_rad_s``, the arm's maximum
speed of joint j) and ``robot_joint_accel_rad_s2`` (UR publishes no acceleration limits: a named
parameter; defaults are URScript's ``movej`` v = 1.05 rad/s, a = 1.4 rad/s²). A pose the arm
cannot reach falls back to the Cartesian time (the safety checks refuse it before a run).
Without an arm the robot profile is the slower of its reorientation (geodesic angle of the flange
rotation) and its translation (flange displacement). Either way a settling time for the arm's
vibration to decay follows. Defaults are typical of a large industrial arm moving a sample at
reduced (collaborative-style) speed and a motorised precision rotation stage; they are
parameters, not measured facts: fit them to a real bench by timing a few moves.

Pure computation, vectorised over moves; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument.kinematics import LIMIT_TOL_RAD, ArmModel, ArmSetup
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
    ``robot_min_move_m`` / ``stage_min_move_rad`` are not commanded. ``arm``: the bench's arm —
    robot moves are then timed in joint space (slowest joint, ``robot_joint_speed_rad_s`` capped
    by each joint's maximum, ``robot_joint_accel_rad_s2``); the Cartesian speeds remain the
    fallback for a pose out of the arm's reach.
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
    robot_joint_speed_rad_s: float = 1.05
    robot_joint_accel_rad_s2: float = 1.4
    arm: ArmSetup | None = None
    #: the robot and the stage move at the same time (the acquire phase overlaps them where the
    #: keep-out check of both moving together passes, :meth:`MotionGuard.verify_plan`); False:
    #: robot first, then the stage (closed-loop fine control, a back end that cannot start a
    #: move without waiting for it)
    overlap_moves: bool = True

    def __post_init__(self) -> None:
        for name in ("robot_joint_speed_rad_s", "robot_joint_accel_rad_s2",
                     "robot_angular_speed_rad_s", "robot_angular_accel_rad_s2",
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
    ``(..., 3)`` m), settling included; 0 when the pose does not change. With an arm, the
    slowest joint's profile (joints from :func:`arm_joints`); else the slower of the rotation
    and translation profiles."""
    qa = qb = None
    if model.arm is not None:
        qa, qb = arm_joints(model, R_from, t_from), arm_joints(model, R_to, t_to)
    return robot_time_between(model, R_from, t_from, R_to, t_to, qa, qb)


def arm_joints(model: BenchTimeModel, R: ArrayLike, t: ArrayLike) -> Arr:
    """Joints (..., 6) of flange poses in S1 as the time model sees them: the arm's branch, each
    joint the 2π copy nearest the home joints; NaN where the arm cannot reach the pose."""
    arm = model.arm
    if arm is None:
        raise ValueError("time model: arm_joints needs an arm")
    q, ok = arm.branch_joints(R, t)
    return np.where(ok[..., None], q, np.nan)


@lru_cache(maxsize=32)
def _arm_arrays(arm: ArmModel, cap: float) -> tuple[Arr, Arr, Arr]:
    """(lower, upper limits, speed limits) of an arm's joints, computed once per arm and cap."""
    out = (arm.lower, arm.upper, np.minimum(cap, np.asarray(arm.max_speed_rad_s)))
    for a in out:
        a.flags.writeable = False
    return out


def _arrays(model: BenchTimeModel) -> tuple[Arr, Arr, Arr]:
    if model.arm is None:
        raise ValueError("time model: joint-space times need an arm")
    return _arm_arrays(model.arm.model, float(model.robot_joint_speed_rad_s))


def joint_speeds(model: BenchTimeModel) -> Arr:
    """Speed limit (rad/s) of each joint in a move: the model's cap, within the arm's maximum."""
    return _arrays(model)[2]


def joint_step(q_from: ArrayLike, q_to: ArrayLike, model: BenchTimeModel) -> Arr:
    """The joint travel (..., 6) from ``q_from`` to the pose of ``q_to``: each joint goes to the
    2π copy of its target nearest where it is, stepped back inside its limits when that copy
    is outside (the joint then unwinds the long way) — what the twin's arm does. NaN stays."""
    lo, hi, _ = _arrays(model)
    a, b = np.asarray(q_from, float), np.asarray(q_to, float)
    c = b + 2 * np.pi * np.round((a - b) / (2 * np.pi))
    c = np.where(c < lo - LIMIT_TOL_RAD, c + 2 * np.pi, c)
    c = np.where(c > hi + LIMIT_TOL_RAD, c - 2 * np.pi, c)
    return c - a


def follow_joints(q: ArrayLike, model: BenchTimeModel, start: ArrayLike | None = None) -> Arr:
    """The joints (N, 6) along a path of poses whose joints are ``q`` (any 2π copy; NaN: out of
    reach), each joint continuous with the previous point as :func:`joint_step` moves it, from
    ``start`` (default: the first point as given). Out-of-reach points are NaN and the next
    point moves from the last reached one. Per joint a cumulative sum of the short-way steps;
    a joint that meets its limit on the way is followed step by step (scalar, that joint only)."""
    q = np.asarray(q, float)
    n = len(q)
    if n == 0:
        return q.copy()
    lo, hi, _ = _arrays(model)
    good = np.all(np.isfinite(q), axis=-1)
    if not good.any():
        return np.full_like(q, np.nan)
    # forward-fill the gaps: an unreached point leaves the joints where they were
    idx = np.where(good, np.arange(n), -1)
    np.maximum.accumulate(idx, out=idx)
    filled = q[np.where(idx < 0, int(np.argmax(good)), idx)]
    first = filled[0] if start is None else np.asarray(start, float)
    prev = np.concatenate([first[None], filled[:-1]])
    d = np.pi - np.mod(np.pi - (filled - prev), 2 * np.pi)  # the short way round, each step
    d[0] = 0.0 if start is None else joint_step(first, filled[0], model)
    path = first + np.cumsum(d, axis=0)
    lo_t, hi_t = lo - LIMIT_TOL_RAD, hi + LIMIT_TOL_RAD
    tau = 2 * np.pi
    for j in np.flatnonzero(np.any((path < lo_t) | (path > hi_t), axis=0)):
        cur, lj, hj = float(first[j]), float(lo_t[j]), float(hi_t[j])
        col = d[:, j].tolist()
        if start is None:
            col[0] = 0.0
        out = []
        for step in col:
            cur += step
            if cur < lj:
                cur += tau
            elif cur > hj:
                cur -= tau
            out.append(cur)
        path[:, j] = out
    path[~good] = np.nan
    return path


def joint_move_time(dq: ArrayLike, model: BenchTimeModel) -> Arr:
    """Motion time (s, no settling) of joint moves ``dq (..., 6)`` (rad, the travel of each
    joint, :func:`joint_step`): the slowest joint's trapezoid (every joint starts and stops
    together, as a UR ``movej``). NaN stays NaN."""
    d = np.abs(np.asarray(dq, float))
    acc = model.robot_joint_accel_rad_s2
    v = joint_speeds(model)
    reach = v * v / acc
    with np.errstate(invalid="ignore"):
        t = np.where(d < reach, 2.0 * np.sqrt(d / acc), d / v + v / acc)
    return np.max(t, axis=-1)


def robot_path_times(R: ArrayLike, t: ArrayLike, model: BenchTimeModel,
                     q_start: ArrayLike | None = None) -> Arr:
    """Durations (s) of the N − 1 moves along flange poses ``R (N, 3, 3)``, ``t (N, 3)``: with an
    arm, the joints follow the path (:func:`follow_joints`, from ``q_start`` or the first pose's
    joints nearest home), so a joint that winds up over many moves is where the twin's is."""
    R, t = np.asarray(R, float), np.asarray(t, float)
    if model.arm is None or len(R) < 2:
        return robot_time_between(model, R[:-1], t[:-1], R[1:], t[1:])
    q = follow_joints(arm_joints(model, R, t), model, q_start)
    return robot_time_between(model, R[:-1], t[:-1], R[1:], t[1:], q[:-1], q[1:])


def robot_time_between(
    model: BenchTimeModel, R_from: ArrayLike, t_from: ArrayLike, R_to: ArrayLike,
    t_to: ArrayLike, q_from: ArrayLike | None = None, q_to: ArrayLike | None = None,
) -> Arr:
    """Robot move duration (s) between flange poses, their joints given (``q_*`` from
    :func:`arm_joints`, NaN out of reach; the travel is :func:`joint_step`) when the model has
    an arm: the joint-space time where both joint vectors are known, else the Cartesian one;
    settling added, 0 for a null move."""
    angle = rotation_angle_between(R_from, R_to)
    dist = np.linalg.norm(np.asarray(t_to, float) - np.asarray(t_from, float), axis=-1)
    if model.arm is None or q_from is None or q_to is None:
        return robot_time_for(angle, dist, model)
    joint = joint_move_time(joint_step(q_from, q_to, model), model)
    cart = np.maximum(
        trapezoid_time(angle, model.robot_angular_speed_rad_s, model.robot_angular_accel_rad_s2),
        trapezoid_time(dist, model.robot_linear_speed_m_s, model.robot_linear_accel_m_s2),
    )
    move = np.where(np.isnan(joint), cart, joint)
    return np.where(robot_moves(angle, dist, model), move + model.robot_settle_s, 0.0)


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


def move_time(robot_s: ArrayLike, stage_s: ArrayLike, model: BenchTimeModel = DEFAULT_TIME_MODEL,
              overlap: ArrayLike | None = None) -> Arr:
    """Duration (s) of a robot move and a stage move as they are executed: max(robot, stage)
    where they overlap (``model.overlap_moves`` and, per move, ``overlap``: the keep-out check
    of both moving together passed), robot + stage where they run one after the other."""
    r, s = np.asarray(robot_s, float), np.asarray(stage_s, float)
    if not model.overlap_moves:
        return r + s
    if overlap is None:
        return np.maximum(r, s)
    return np.where(np.asarray(overlap, dtype=bool), np.maximum(r, s), r + s)


def point_time(
    robot_s: ArrayLike, stage_s: ArrayLike, robot_moved: ArrayLike,
    model: BenchTimeModel = DEFAULT_TIME_MODEL, overlap: ArrayLike | None = None,
) -> Arr:
    """Cost (s) of one point: the moves (:func:`move_time`) + the radiometer reading + a
    tracker measurement of S3 where the robot moved (if the model tracks after moves)."""
    moved = np.asarray(robot_moved, dtype=bool) & model.track_after_robot_move
    return (move_time(robot_s, stage_s, model, overlap) + model.read_s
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
    robot = robot_path_times(R, t, model)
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
