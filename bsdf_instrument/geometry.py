"""The nominal geometry of a bench: what the control software knows before it measures anything.

Frames (paper §4.1): the tracker frame ``T`` (where every SMR is measured), the bench frame S0, the
robot base S1 (constant in S0), the flange S2 (moved by the robot in S1) and the sample S3 (fixed in
S2). Each frame is materialised by SMRs whose coordinates *in that frame* are the nominal layout.
The as-built truth differs from these nominal values; characterisation measures it.

Conventions (shared by the twin, the planner and the sequencer):

* ``V_incident`` (S0) points from the sample towards the source (against the beam); eq. 11's
  ``Vinc`` has +z, so it is the same sense in S3.
* ``V_observation(β)`` (S0) points from the detector rotation centre towards the detector.
* The stage angle β is zero where the detector looks back along the incident beam
  (α(0) ≈ 0, the source-reference position used to measure S_src with the sample out of the beam)
  and α(β) ≈ |β| for a detector turning in the horizontal plane of S0.

Pure values, no I/O: the bench file loader builds these, the twin generates its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.frames import Frame

Vec = NDArray[np.float64]
Mat = NDArray[np.float64]


def _arr(x: object, shape: tuple[int, ...], what: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.shape != shape:
        raise ValueError(f"{what}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: non-finite value in {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class SmrLayout:
    """Named SMRs with their nominal coordinates in their own frame (m)."""

    frame: str
    names: tuple[str, ...]
    coords: NDArray[np.float64]  # (N, 3)

    def __post_init__(self) -> None:
        c = np.asarray(self.coords, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] != len(self.names):
            raise ValueError(f"SMR layout of {self.frame}: need one xyz per name, got {c.shape}")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"SMR layout of {self.frame}: duplicate SMR names {self.names}")
        object.__setattr__(self, "coords", c)
        object.__setattr__(self, "names", tuple(self.names))

    @classmethod
    def from_mapping(cls, frame: str, smrs: dict[str, object]) -> SmrLayout:
        names = tuple(smrs)
        return cls(frame, names, np.array([np.asarray(smrs[n], float) for n in names]))

    @property
    def spacing(self) -> float:
        """The largest distance between two SMRs (the paper's L)."""
        d = self.coords[:, None, :] - self.coords[None, :, :]
        return float(np.max(np.linalg.norm(d, axis=-1)))


@dataclass(frozen=True, eq=False)
class BenchGeometry:
    """Nominal bench geometry.

    ``s0_in_tracker`` is only approximate (it lets the tracker point at SMRs before S0 is
    measured). ``s1_in_s0`` and ``tool`` (S3 in S2) are nominal and get characterised.
    ``home`` is the flange pose (S2 in S1) at the robot's home. ``detector_smr`` sits on the
    detector block at ``detector_smr_radius_m`` from the axis; ``characterisation_betas`` are the
    stage angles (rad) of the circle fit and the α(β) table. ``detector_centre_s0`` and
    ``incident_s0`` are the nominal rotation centre and V_incident.
    """

    layouts: dict[str, SmrLayout]
    s0_in_tracker: Frame  # name "S0", parent "T"
    s1_in_s0: Frame  # name "S1", parent "S0"
    tool: Frame  # name "S3", parent "S2"
    home: Frame  # name "S2", parent "S1"
    detector_smr: str
    detector_smr_radius_m: float
    detector_centre_s0: Vec
    detector_axis_s0: Vec
    incident_s0: Vec
    characterisation_betas: NDArray[np.float64]
    extras: dict[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for attr, name, parent in (("s0_in_tracker", "S0", "T"), ("s1_in_s0", "S1", "S0"),
                                   ("tool", "S3", "S2"), ("home", "S2", "S1")):
            f = getattr(self, attr)
            if (f.name, f.parent) != (name, parent):
                raise ValueError(
                    f"{attr} must place {name} in {parent}, got {f.name} in {f.parent}"
                )
        for frame in ("S0", "S1", "S3"):
            if frame not in self.layouts:
                raise ValueError(f"bench geometry needs an SMR layout for {frame}")
            if len(self.layouts[frame].names) < 3:
                raise ValueError(f"frame {frame} needs at least 3 SMRs")
        for name in ("detector_centre_s0", "detector_axis_s0", "incident_s0"):
            object.__setattr__(self, name, _arr(getattr(self, name), (3,), name))
        for name in ("detector_axis_s0", "incident_s0"):
            v = getattr(self, name)
            n = float(np.linalg.norm(v))
            if not n > 1e-12:
                raise ValueError(f"{name} must be a non-zero direction, got {v.tolist()}")
            object.__setattr__(self, name, v / n)
        betas = np.asarray(self.characterisation_betas, float)
        if betas.ndim != 1 or betas.size < 3:
            raise ValueError("characterisation_betas needs at least 3 stage angles")
        object.__setattr__(self, "characterisation_betas", betas)

    def nominal_in_tracker(self, frame: str, s3_in_s0: Frame | None = None) -> Vec:
        """Approximate tracker coordinates of a frame's SMRs (for pointing the beam).

        ``s3_in_s0`` is where S3 is expected (after a move); by default its home placement.
        """
        layout = self.layouts[frame]
        if frame == "S0":
            return self.s0_in_tracker.to_parent(layout.coords)
        if frame == "S1":
            placed = self.s1_in_s0
        elif frame == "S2":
            placed = self.s1_in_s0.compose(self.home)
        elif frame == "S3":
            placed = s3_in_s0 or self.s1_in_s0.compose(self.home).compose(self.tool)
        else:
            raise KeyError(f"unknown frame {frame!r}")
        return self.s0_in_tracker.compose(placed).to_parent(layout.coords)


@dataclass(frozen=True)
class BenchOptics:
    """Detector and source facts a BSDF measurement must record (ASTM E2387)."""

    omega_det_sr: float
    wavelength_m: float
    bandwidth_m: float
    incident_polarisation: str = "unpolarised"
    detected_polarisation: str = "unpolarised"
    spot_diameter_m: float = 0.0
    pinhole_diameter_m: float | None = None
    focal_length_m: float | None = None
    #: the source's stated power drift (relative, per hour; its datasheet's stability): the
    #: acquisition's u(S_src) grows with the time since the reference by it (0: not stated)
    source_drift_rel_per_h: float = 0.0
    #: relative standard uncertainty of Ω_det (its calibration, or the pin-hole's and focal
    #: length's tolerances); each point's budget carries it (0: not stated)
    omega_det_u_rel: float = 0.0
    #: relative standard uncertainty of the detector's gain between the point's reading and the
    #: source reference's (nonlinearity, range changes); each point's budget carries it
    #: (0: not stated)
    detector_linearity_u_rel: float = 0.0
