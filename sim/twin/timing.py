"""The twin's time model: how long motions and measurements take (seconds of the twin's clock).

There is one time model in the project, :class:`bsdf_instrument.timing.BenchTimeModel`; the twin
builds it from its own named parameters (:func:`time_model`) so the ordering and the ETA predict
exactly what the twin's clock will show. The mapping:

=================================  ==========================================================
BenchTimeModel                     twin parameter
=================================  ==========================================================
``robot_angular_speed_rad_s``      ``robot.angular_speed_deg_s`` (in rad/s)
``robot_linear_speed_m_s``         ``robot.linear_speed_m_s``
``robot_settle_s``                 ``robot.settle_s``
``stage_speed_rad_s``              ``detector.speed_deg_s`` (in rad/s)
``stage_settle_s``                 ``detector.settle_s``
``line_frequency_hz``              ``radiometer.line_frequency_hz``
``radiometer_overhead_s``          ``radiometer.overhead_s`` × samples (the twin pays it per
                                   sample: n · (NPLC / f + overhead))
``tracker_measure_s``              ``tracker.measure_time_s`` × SMRs measured
``robot_joint_speed_rad_s``        ``robot.joint_speed_deg_s`` (in rad/s; each joint also
                                   within the arm's maximum)
``robot_joint_accel_rad_s2``       ``robot.joint_accel_deg_s2`` (in rad/s²)
``arm``                            the bench's ``arm:`` (the twin's ``arm_setup``) when the
                                   twin's robot is the arm: moves timed in joint space
other accelerations                the time model's defaults: moves are trapezoidal profiles
=================================  ==========================================================

With an arm, the twin's robot (``SimRobot``) times each move from its own joints — the
controller's, before and after — with :func:`robot_joint_move_s`, which is the time model's
:func:`bsdf_instrument.timing.joint_move_time`: the forecast and the twin's clock agree.

The per-call helpers below (used by the twin's back ends) cache the model per parameter group,
so a move costs a dictionary look-up and a few scalar operations.
"""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from bsdf_instrument.kinematics import ArmSetup
from bsdf_instrument.timing import (
    DEFAULT_TIME_MODEL,
    BenchTimeModel,
    joint_move_time,
    joint_speeds,
    robot_time_for,
    stage_move_time,
)
from drivers.errors import ConfigurationError
from sim.twin.params import (
    DetectorParams,
    RadiometerParams,
    RobotParams,
    TrackerParams,
    TwinParams,
)


def _positive(value: float, name: str) -> float:
    if not (math.isfinite(value) and value > 0):
        raise ConfigurationError("must be > 0 for the twin's time model", field=name,
                                 value=value, hint="give a positive speed or frequency")
    return float(value)


@lru_cache(maxsize=64)
def _robot_model(p: RobotParams) -> BenchTimeModel:
    return dataclasses.replace(
        DEFAULT_TIME_MODEL,
        robot_angular_speed_rad_s=math.radians(_positive(p.angular_speed_deg_s,
                                                         "robot.angular_speed_deg_s")),
        robot_linear_speed_m_s=_positive(p.linear_speed_m_s, "robot.linear_speed_m_s"),
        robot_settle_s=float(p.settle_s),
        robot_joint_speed_rad_s=math.radians(_positive(p.joint_speed_deg_s,
                                                       "robot.joint_speed_deg_s")),
        robot_joint_accel_rad_s2=math.radians(_positive(p.joint_accel_deg_s2,
                                                        "robot.joint_accel_deg_s2")),
    )


@lru_cache(maxsize=64)
def _arm_model(p: RobotParams, arm: ArmSetup) -> BenchTimeModel:
    return dataclasses.replace(_robot_model(p), arm=arm)


@lru_cache(maxsize=64)
def _stage_model(p: DetectorParams) -> BenchTimeModel:
    return dataclasses.replace(
        DEFAULT_TIME_MODEL,
        stage_speed_rad_s=math.radians(_positive(p.speed_deg_s, "detector.speed_deg_s")),
        stage_settle_s=float(p.settle_s),
    )


@lru_cache(maxsize=256)
def _read_model(p: RadiometerParams, n: int, nplc: float) -> BenchTimeModel:
    return dataclasses.replace(
        DEFAULT_TIME_MODEL, radiometer_samples=int(n), radiometer_nplc=float(nplc),
        line_frequency_hz=_positive(p.line_frequency_hz, "radiometer.line_frequency_hz"),
        radiometer_overhead_s=float(n) * float(p.overhead_s),
    )


def time_model(params: TwinParams, *, samples: int = 5, nplc: float = 1.0,
               track_after_robot_move: bool = False, smrs: int = 1,
               arm: ArmSetup | None = None) -> BenchTimeModel:
    """The bench time model of this twin for readings of ``samples`` × ``nplc`` (see the table
    above); ``smrs`` SMRs make one S3 measurement when ``track_after_robot_move``; ``arm``: the
    bench's arm (``Twin.arm_setup``, ``BenchConfig.arm``): moves timed in joint space."""
    robot, stage = _robot_model(params.robot), _stage_model(params.detector)
    read = _read_model(params.radiometer, int(samples), float(nplc))
    return dataclasses.replace(
        read,
        robot_angular_speed_rad_s=robot.robot_angular_speed_rad_s,
        robot_linear_speed_m_s=robot.robot_linear_speed_m_s,
        robot_settle_s=robot.robot_settle_s,
        robot_joint_speed_rad_s=robot.robot_joint_speed_rad_s,
        robot_joint_accel_rad_s2=robot.robot_joint_accel_rad_s2, arm=arm,
        stage_speed_rad_s=stage.stage_speed_rad_s, stage_settle_s=stage.stage_settle_s,
        tracker_measure_s=tracker_measure_s(params.tracker, smrs),
        track_after_robot_move=bool(track_after_robot_move),
    )


def robot_move_s(p: RobotParams, angle_rad: ArrayLike, distance_m: ArrayLike) -> np.ndarray:
    """Move time: the slower trapezoidal profile (reorientation, translation) + settle; 0 for a
    null move. Python floats (one move) take :func:`_trapezoid_1`: the same operations in
    IEEE arithmetic, so the same bits, without numpy's per-call cost."""
    m = _robot_model(p)
    if type(angle_rad) is float and type(distance_m) is float:
        if not (angle_rad > m.robot_min_move_rad or distance_m > m.robot_min_move_m):
            return 0.0  # type: ignore[return-value]
        return max(  # type: ignore[return-value]
            _trapezoid_1(angle_rad, m.robot_angular_speed_rad_s, m.robot_angular_accel_rad_s2),
            _trapezoid_1(distance_m, m.robot_linear_speed_m_s, m.robot_linear_accel_m_s2),
        ) + m.robot_settle_s
    return robot_time_for(angle_rad, distance_m, m)


def _trapezoid_1(distance: float, speed: float, accel: float) -> float:
    """:func:`bsdf_instrument.timing.trapezoid_time` of one Python float (bit for bit)."""
    d = abs(distance)
    return 2.0 * math.sqrt(d / accel) if d < speed * speed / accel else d / speed + speed / accel


@lru_cache(maxsize=64)
def _joint_profile(p: RobotParams, arm: ArmSetup, speed_scale: float
                   ) -> tuple[BenchTimeModel, tuple[float, ...], float]:
    """The arm's time model at ``speed_scale``, its joint speed limits and acceleration as
    Python floats (:func:`_joint_move_1`)."""
    m = _arm_model(p, arm)
    if speed_scale != 1.0:
        m = dataclasses.replace(m, robot_joint_speed_rad_s=m.robot_joint_speed_rad_s
                                * float(speed_scale))
    return m, tuple(joint_speeds(m).tolist()), float(m.robot_joint_accel_rad_s2)


def _joint_move_1(dq: list[float], speeds: tuple[float, ...], acc: float) -> float:
    """:func:`bsdf_instrument.timing.joint_move_time` of one finite joint step in Python
    floats: the same IEEE operations per joint, so the same bits."""
    return max(_trapezoid_1(x, v, acc) for x, v in zip(dq, speeds, strict=True))


def robot_joint_move_s(p: RobotParams, arm: ArmSetup, dq: ArrayLike, moved: bool = True,
                       speed_scale: float = 1.0) -> float:
    """Move time of the twin's arm for joint steps ``dq (6,)``: the slowest joint's trapezoid
    (:func:`bsdf_instrument.timing.joint_move_time`, a finite step in Python floats, the same
    bits) + settle; 0 when nothing moves. ``speed_scale`` scales the joint speed cap (a move's
    speed over ``robot.linear_speed_m_s``, as a speed slider)."""
    if not moved:
        return 0.0
    m, speeds, acc = _joint_profile(p, arm, float(speed_scale))
    step = np.asarray(dq, float).tolist()
    if len(step) != len(speeds) or not all(map(math.isfinite, step)):
        return float(joint_move_time(np.asarray(dq, float), m)) + m.robot_settle_s
    return _joint_move_1(step, speeds, acc) + m.robot_settle_s


def rotation_angle_1(Ra: ArrayLike, Rb: ArrayLike) -> float:
    """:func:`bsdf_instrument.timing.rotation_angle_between` of one pair of rotations in Python
    floats (the twin's per-move path; equal to rounding): the geodesic angle, accurate near 0
    and π."""
    (a0, a1, a2), (a3, a4, a5), (a6, a7, a8) = np.asarray(Ra, float).tolist()
    (b0, b1, b2), (b3, b4, b5), (b6, b7, b8) = np.asarray(Rb, float).tolist()
    # M = Raᵀ·Rb: the entries the angle needs
    m00 = a0 * b0 + a3 * b3 + a6 * b6
    m11 = a1 * b1 + a4 * b4 + a7 * b7
    m22 = a2 * b2 + a5 * b5 + a8 * b8
    m01 = a0 * b1 + a3 * b4 + a6 * b7
    m10 = a1 * b0 + a4 * b3 + a7 * b6
    m02 = a0 * b2 + a3 * b5 + a6 * b8
    m20 = a2 * b0 + a5 * b3 + a8 * b6
    m12 = a1 * b2 + a4 * b5 + a7 * b8
    m21 = a2 * b1 + a5 * b4 + a8 * b7
    s = 0.5 * math.sqrt((m21 - m12) ** 2 + (m02 - m20) ** 2 + (m10 - m01) ** 2)
    return math.atan2(s, 0.5 * (m00 + m11 + m22 - 1.0))


def stage_move_s(p: DetectorParams, delta_rad: ArrayLike) -> np.ndarray:
    """Stage time: trapezoidal profile over |Δβ| + settle (0 for a null move); a Python float
    (one move) through :func:`_trapezoid_1`, bit for bit."""
    m = _stage_model(p)
    if type(delta_rad) is float:
        d = abs(delta_rad)
        if not d > m.stage_min_move_rad:
            return 0.0  # type: ignore[return-value]
        return (_trapezoid_1(d, m.stage_speed_rad_s, m.stage_accel_rad_s2)  # type: ignore[return-value]
                + m.stage_settle_s)
    return stage_move_time(0.0, delta_rad, m)


def radiometer_read_s(p: RadiometerParams, n: int, nplc: float) -> float:
    """n readings of NPLC line cycles each, plus the per-reading overhead."""
    return float(_read_model(p, int(n), float(nplc)).read_s)


def tracker_measure_s(p: TrackerParams, n_points: int = 1) -> float:
    return float(n_points * p.measure_time_s)
