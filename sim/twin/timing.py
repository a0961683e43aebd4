"""The twin's time model: how long motions and measurements take (seconds of the twin's clock).

Deliberately simple and separate, so a finer performance model can replace these functions:
robot moves at a wrist angular speed or a tool linear speed (the slower wins) and settles; the
stage turns at constant speed and settles; a radiometer reading integrates NPLC line cycles; a
tracker measurement takes a fixed time.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from sim.twin.params import DetectorParams, RadiometerParams, RobotParams, TrackerParams


def robot_move_s(p: RobotParams, angle_rad: ArrayLike, distance_m: ArrayLike) -> np.ndarray:
    """Move time: max(angle / angular speed, distance / linear speed) + settle."""
    t_rot = np.asarray(angle_rad, float) / np.radians(p.angular_speed_deg_s)
    t_lin = np.asarray(distance_m, float) / p.linear_speed_m_s
    return np.maximum(t_rot, t_lin) + p.settle_s


def stage_move_s(p: DetectorParams, delta_rad: ArrayLike) -> np.ndarray:
    """Stage time: |Δβ| / speed + settle (no settle for a null move)."""
    d = np.abs(np.asarray(delta_rad, float))
    return np.where(d > 0, d / np.radians(p.speed_deg_s) + p.settle_s, 0.0)


def radiometer_read_s(p: RadiometerParams, n: int, nplc: float) -> float:
    """n readings of NPLC line cycles each, plus the per-reading overhead."""
    return float(n * (nplc / p.line_frequency_hz + p.overhead_s))


def tracker_measure_s(p: TrackerParams, n_points: int = 1) -> float:
    return float(n_points * p.measure_time_s)
