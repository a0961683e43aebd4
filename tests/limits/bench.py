"""A synthetic bench for the safety tests: the sample holder behind the sample (tool along S3 −Z),
the robot base below and beside the detector plane, the detector turning in the S0 XY plane."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from bsdf_instrument.frames import Frame
from bsdf_instrument.geometry import BenchGeometry, SmrLayout

DEG = np.pi / 180
TOOL_LENGTH = 0.25  # S3 origin to flange origin (m)


def frame(rotvec_deg, origin, name, parent) -> Frame:
    R = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    return Frame(R, np.asarray(origin, float), name, parent)


def make_geometry() -> BenchGeometry:
    square = {"a": [0, 0, 0], "b": [1, 0, 0], "c": [0, 1, 0], "d": [1, 1, 0.05]}
    sample = {"p": [-0.02, -0.02, 0], "q": [0.02, -0.02, 0], "r": [0.02, 0.02, 0]}
    return BenchGeometry(
        layouts={"S0": SmrLayout.from_mapping("S0", square),
                 "S1": SmrLayout.from_mapping("S1", square),
                 "S3": SmrLayout.from_mapping("S3", sample)},
        s0_in_tracker=frame([0, 0, 30], [3.0, 1.0, -0.5], "S0", "T"),
        s1_in_s0=frame([0, 0, 0], [0.0, -0.8, -0.6], "S1", "S0"),
        tool=frame([0, 0, 0], [0.0, 0.0, TOOL_LENGTH], "S3", "S2"),
        home=frame([0, 0, 0], [0.0, 0.5, 0.9], "S2", "S1"),
        detector_smr="DET",
        detector_smr_radius_m=0.5,
        detector_centre_s0=[0, 0, 0],
        detector_axis_s0=[0, 0, 1],
        incident_s0=[-1, 0, 0],
        characterisation_betas=np.radians(np.arange(2.0, 179.0, 4.0)),
    )


LIMITS_FILE = {
    "workspace": {"box_s1_m": {"min": [-0.5, 0.3, 0.1], "max": [0.5, 1.3, 1.1]},
                  "sphere_s1_m": {"centre": [0, 0.8, 0.6], "radius": 0.6}},
    "sample": {"shape": "disc", "diameter_m": 0.05, "floor_z_s0_m": -0.1,
               "box_s0_m": {"min": [-0.2, -0.5, -0.2], "max": [0.2, 0.2, 0.7]}},
    "speed": {"max_tool_speed_m_s": 0.25, "max_tool_acceleration_m_s2": 1.0},
    "correction": {"max_rotation_arcsec": 600, "max_translation_m": 0.002},
    "stage": {"beta_min_deg": -170, "beta_max_deg": 175},
    "keep_out": {"arm_inner_radius_m": 0.1, "arm_outer_radius_m": 0.8, "clearance_m": 0.03,
                 "flange_radius_m": 0.06, "tool_radius_m": 0.02},
}


def demo_grid() -> np.ndarray:
    """A demo-like acquisition grid (deg → rad), in-plane, forward scatter."""
    return np.array([[ti, 0, ts, 180] for ti in (0, 30, 45, 70) for ts in range(10, 71, 10)],
                    float) * DEG


