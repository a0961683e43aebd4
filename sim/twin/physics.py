"""The bench twin: the ground truth of the bench in the tracker frame T, and its state.

Truth = nominal geometry ∘ seeded as-built offsets: S0 in T, S1 in S0, the tool (S3 in S2), the
SMRs of each frame, the detector block's true axis (tilted), centre (offset), encoder zero and
wobble, the true beam direction. State: the robot's commanded and actual flange pose, the stage
angle, the clock. Noise sources (tracker, theodolite, source, radiometer, robot repeatability,
beam breaks) draw from their own seeded streams.

The twin knows nothing of drivers: the in-process back ends (``sim.twin.backends``) and the
rehearsal models (``sim.twin.rehearsal``) read and move it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument import so3
from bsdf_instrument.alignment import AlphaTable, angles_from_vectors
from bsdf_instrument.frames import Frame
from bsdf_instrument.geometry import BenchGeometry, BenchOptics, SmrLayout
from bsdf_instrument.kinematics import (
    ArmSetup,
    LinePath,
    follow_line,
    on_branch,
    on_branch_one,
)
from bsdf_instrument.planning import Characterisation, plan_fields
from bsdf_instrument.units import ARCSEC
from drivers.clock import Clock, ManualClock
from drivers.errors import ConfigurationError
from sim.twin.arm import ArmErrorModel, UnreachablePose
from sim.twin.optics import ReadingModel, angles_from_unit_vectors, sample_bsdf
from sim.twin.params import TwinParams
from sim.twin.profile import Profile, load_profile
from sim.twin.robot import RobotErrorModel

Arr = NDArray[np.float64]
#: sampling of a linear move's path when the twin follows its joints (rotation, translation):
#: a joint cannot turn by half a turn between samples this close away from a singularity
LINE_STEP_RAD = math.radians(15.0)
LINE_STEP_M = 0.25
STREAMS = ("frames", "robot_field", "robot_repeat", "tracker", "beam", "theodolite", "source",
           "radiometer", "fields")


def sample_layout(spacing_m: float, kind: str) -> SmrLayout:
    """S3's SMRs on the sample plane (z = 0), origin at the sample centre."""
    h = spacing_m / 2
    if kind == "square":
        pts = {"S3-1": [-h, -h, 0.0], "S3-2": [h, -h, 0.0], "S3-3": [h, h, 0.0],
               "S3-4": [-h, h, 0.0]}
    else:
        pts = {"S3-1": [-h, -h, 0.0], "S3-2": [h, -h, 0.0], "S3-3": [-h, h, 0.0]}
    return SmrLayout.from_mapping("S3", pts)


def _small_rotation(rng: np.random.Generator, sigma_rad: float) -> Arr:
    return so3.rotvec_to_matrix(rng.normal(scale=sigma_rad, size=3))


def rotation_matrices(axis: Arr, angle: ArrayLike) -> Arr:
    """Rodrigues: rotations (..., 3, 3) by ``angle`` (...) rad about the unit ``axis`` (3,) —
    plain numpy (no scipy ``Rotation`` object per call)."""
    a = np.asarray(angle, float)[..., None, None]
    k = np.asarray(axis, float)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def _rotate(axis: tuple[float, float, float], angle: float,
            v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Rodrigues on one vector with scalar math: ``v`` turned by ``angle`` about unit ``axis``."""
    kx, ky, kz = axis
    vx, vy, vz = v
    c, s = math.cos(angle), math.sin(angle)
    d = (kx * vx + ky * vy + kz * vz) * (1.0 - c)
    return (vx * c + (ky * vz - kz * vy) * s + kx * d,
            vy * c + (kz * vx - kx * vz) * s + ky * d,
            vz * c + (kx * vy - ky * vx) * s + kz * d)


def _mul_t(M: list[list[float]], v: tuple[float, float, float] | list[float]
           ) -> tuple[float, float, float]:
    """Mᵀ·v of a 3×3 matrix (rows as lists) and a 3-vector, in Python floats."""
    (a, b, c), (d, e, f), (g, h, i) = M
    x, y, z = v
    return (a * x + d * y + g * z, b * x + e * y + h * z, c * x + f * y + i * z)


@dataclasses.dataclass(frozen=True, eq=False)
class TrueState:
    """The truth of one (actual flange pose, commanded β) state, computed once: the true field
    angles (rad), cos θi, the sample's BSDF there (sr⁻¹), whether light and detector are in
    front of the sample, whether the sample is parked and the detector then sees the beam."""

    flange: Frame
    beta_cmd: float
    angles: tuple[float, float, float, float]
    cos_theta_i: float
    bsdf: float
    lit: bool
    parked: bool
    sees_beam: bool


def _perturb(f: Frame, rng: np.random.Generator, rot_arcsec: float, pos_m: float) -> Frame:
    return Frame(_small_rotation(rng, rot_arcsec * ARCSEC) @ f.rotation,
                 f.origin + rng.normal(scale=pos_m, size=3), f.name, f.parent)


def random_fields(rng: np.random.Generator, n: int, theta_max_rad: float,
                  alpha_range: tuple[float, float]) -> Arr:
    """``n`` fields (θi, φi, θs, φs) rad: θ uniform in [0, θmax], φ uniform, with α (eq. 12)
    inside the characterised range (others redrawn)."""
    from bsdf_instrument.alignment import field_alpha

    out = np.empty((0, 4))
    while len(out) < n:
        m = 2 * n
        f = np.column_stack([rng.uniform(0, theta_max_rad, m), rng.uniform(0, 2 * np.pi, m),
                             rng.uniform(0, theta_max_rad, m), rng.uniform(0, 2 * np.pi, m)])
        a = field_alpha(f[:, 0], f[:, 1], f[:, 2], f[:, 3])
        out = np.vstack([out, f[(a > alpha_range[0]) & (a < alpha_range[1])]])
    return out[:n]


def nominal_characterisation(g: BenchGeometry) -> Characterisation:
    """What a perfect characterisation would return for the nominal bench (α(β) = |β|)."""
    axis = g.detector_axis_s0
    u0 = g.incident_s0 - (g.incident_s0 @ axis) * axis
    u0 = u0 / np.linalg.norm(u0)
    betas = g.characterisation_betas
    obs = so3.rotvec_to_matrix(betas[:, None] * axis) @ u0
    return Characterisation(g.s0_in_tracker, g.s1_in_s0, g.tool, g.detector_centre_s0, axis,
                            g.incident_s0, AlphaTable.from_vectors(betas, g.incident_s0, obs))


class Twin:
    """Ground truth and state of one simulated bench (thread-safe for the sim back ends)."""

    def __init__(self, geometry: BenchGeometry, optics: BenchOptics,
                 params: TwinParams | None = None, *, clock: Clock | None = None,
                 name: str = "twin", arm: ArmSetup | None = None) -> None:
        self.params = p = params or TwinParams()
        self.name = name
        self.arm_setup = arm
        self._branch: int | None = None
        self.clock: Clock = clock if clock is not None else ManualClock()
        self.lock = threading.RLock()
        seeds = np.random.SeedSequence(p.seed).spawn(len(STREAMS))
        self.rng = {s: np.random.default_rng(q) for s, q in zip(STREAMS, seeds, strict=True)}
        layouts = dict(geometry.layouts)
        layouts["S3"] = sample_layout(p.sample.smr_spacing_m, p.sample.smr_layout)
        self.bench_geometry = geometry
        self.geometry = dataclasses.replace(geometry, layouts=layouts)
        self.optics = optics
        self.bsdf = sample_bsdf(p.sample)
        self.reading = ReadingModel(p.radiometer)
        self._sigma: dict[tuple[float, float], float] = {}
        self._build_truth()
        self._build_robot()
        self.flange_cmd: Frame = self.geometry.home
        #: the controller's joints (rad; None without an arm): the home pose's on the arm's
        #: branch nearest the bench file's home joints, then those of every commanded pose
        self.joints: Arr | None = None
        if arm is not None:
            q, ok = self.command_joints(self.geometry.home.rotation[None],
                                        self.geometry.home.origin[None], arm.home_joints)
            if not ok[0]:
                raise ConfigurationError(
                    "the arm cannot reach the home pose on the branch of its home joints",
                    field="arm.home_joints_deg",
                    value=list(np.degrees(arm.home_joints).round(2)),
                    hint="give joints near home (they fix the IK branch), or move arm.base_in_s1")
            self.joints = q[0]
        self.flange_actual: Frame = self._actual(self.geometry.home, repeat=False)
        self.beta_cmd = 0.0
        self.beam_break_armed = 0
        self.t0 = self.clock.monotonic()

    def attach_run(self, ctx: Any) -> None:
        """A run on this twin: its time model and the truth observer (:mod:`sim.twin.observer`)."""
        from sim.twin.observer import attach

        attach(self, ctx)

    def require_layout_of_bench(self, *, file: str | None = None) -> None:
        """Refuse a twin whose S3 SMRs (``twin.sample.smr_spacing_m`` / ``smr_layout``) are not
        the bench geometry's (``geometry.smrs.S3``): a run aims the tracker at the bench file's
        SMRs, so it would measure nothing (``validate`` changes the layout freely: it does not
        aim). Raises ConfigurationError naming both."""
        mine, bench = self.geometry.layouts["S3"], self.bench_geometry.layouts["S3"]
        same = mine.names == bench.names and np.allclose(mine.coords, bench.coords, atol=1e-3)
        if not same:
            raise ConfigurationError(
                f"the twin's S3 SMRs ({self.params.sample.smr_layout}, "
                f"{self.params.sample.smr_spacing_m:g} m apart) are not the bench geometry's",
                file=file, field="twin.sample.smr_spacing_m",
                value=self.params.sample.smr_spacing_m,
                hint="change geometry.smrs.S3 with it (the tracker aims at the geometry's SMRs), "
                     "or leave the twin's sample layout at the geometry's")

    @classmethod
    def from_profile(cls, path: str | Path | Profile, overrides: dict[str, Any] | None = None,
                     *, clock: Clock | None = None) -> Twin:
        prof = path if isinstance(path, Profile) else load_profile(path)
        params = TwinParams.from_mapping(prof.twin, file=str(prof.path))
        if overrides:
            params = params.with_overrides(overrides)
        return cls(prof.geometry, prof.optics, params, clock=clock, name=prof.name,
                   arm=prof.arm)

    # -- truth ---------------------------------------------------------------------------------
    def _build_truth(self) -> None:
        p, g, rng = self.params, self.geometry, self.rng["frames"]
        f = p.frames
        self.s0_true = _perturb(g.s0_in_tracker, rng, f.s0_rot_arcsec, f.s0_pos_m)
        self.s1_true = _perturb(g.s1_in_s0, rng, f.s1_rot_arcsec, f.s1_pos_m)
        self.tool_true = _perturb(g.tool, rng, f.tool_rot_arcsec, f.tool_pos_m)
        self.smr_true = {k: lay.coords + rng.normal(scale=f.smr_layout_sigma_m,
                                                    size=lay.coords.shape)
                         for k, lay in g.layouts.items()}
        d = p.detector
        self.axis_true = _small_rotation(rng, d.axis_tilt_arcsec * ARCSEC / np.sqrt(2)) \
            @ g.detector_axis_s0
        self.centre_true = g.detector_centre_s0 + rng.normal(scale=d.centre_offset_m, size=3)
        inc = _small_rotation(rng, p.source.incident_tilt_arcsec * ARCSEC) @ g.incident_s0
        self.incident_true = inc / np.linalg.norm(inc)
        u0 = self.incident_true - (self.incident_true @ self.axis_true) * self.axis_true
        self.u0_true = u0 / np.linalg.norm(u0)  # true β = 0: looking back along the beam
        self.beta_offset = d.beta_offset_arcsec * ARCSEC
        self._prepare_hot_path()

    def _prepare_hot_path(self) -> None:
        """Constants of the per-reading truth (unit axes as tuples, wobble in rad) and the
        cache of the current state's truth (:meth:`true_state`)."""
        d = self.params.detector
        tilt = np.cross(self.u0_true, self.axis_true)
        self._tilt_norm = float(np.linalg.norm(tilt))
        self._tilt_unit = tilt / self._tilt_norm
        self._axis_norm = float(np.linalg.norm(self.axis_true))
        self._axis_unit = self.axis_true / self._axis_norm
        self._tilt_t = tuple(float(x) for x in self._tilt_unit)
        self._axis_t = tuple(float(x) for x in self._axis_unit)
        self._u0_t = tuple(float(x) for x in self.u0_true)
        self._wobble_rad = d.wobble_arcsec * ARCSEC
        self._wobble_phase = math.radians(d.wobble_phase_deg)
        R1 = self.s1_true.rotation.tolist()
        self._s3_rows = (R1, self.tool_true.rotation.tolist(),
                         _mul_t(R1, tuple(self.incident_true.tolist())))
        self._state: TrueState | None = None
    def _build_robot(self) -> None:
        """The robot's error model: the arm (``robot.error_model`` arm, or auto on a bench with
        an arm) or the sinusoid field; both normalised on the same seeded workspace."""
        r = self.params.robot
        g = self.geometry
        char = nominal_characterisation(g)
        a = char.alpha_table.alpha
        ws = random_fields(self.rng["robot_field"], r.workspace_fields,
                           np.radians(r.workspace_theta_max_deg), (a.min(), a.max()))
        plan = plan_fields(char, ws)
        kind = r.error_model
        if kind == "auto":
            kind = "arm" if self.arm_setup is not None else "field"
        if kind == "arm" and self.arm_setup is None:
            raise ConfigurationError("the arm error model needs the bench's arm: section",
                                     field="twin.robot.error_model", value=r.error_model,
                                     hint="add arm: (model, base_in_s1, payload, home joints) "
                                          "or choose 'field'")
        self.error_model = kind
        self.robot_model: RobotErrorModel | None = None
        self.arm: ArmErrorModel | None = None
        if kind == "arm":
            assert self.arm_setup is not None
            self.arm = ArmErrorModel.build(
                self.arm_setup, self.rng["robot_field"], length_sigma_m=r.arm_length_sigma_m,
                twist_sigma_arcsec=r.arm_twist_sigma_arcsec,
                parallel_twist_sigma_arcsec=r.arm_parallel_twist_sigma_arcsec,
                zero_sigma_arcsec=r.arm_zero_sigma_arcsec,
                joint_deflection_arcsec=r.joint_deflection_arcsec,
                systematic_rot_arcsec=r.systematic_rot_arcsec,
                repeat_rot_arcsec=r.repeat_rot_arcsec, repeat_pos_m=r.repeat_pos_m,
                workspace_R=plan.flange_rotation_s1, workspace_t=plan.flange_translation_s1,
                tool_error=self.tool_true.rotation @ g.tool.rotation.T,
                home=(g.home.rotation, g.home.origin))  # the tool is inferred there
        else:
            self.robot_model = RobotErrorModel.build(
                self.rng["robot_field"], terms=r.systematic_terms,
                wavenumber_rot=r.systematic_wavenumber,
                wavenumber_pos=r.systematic_wavenumber_per_m, t_home=g.home.origin,
                workspace_R=plan.flange_rotation_s1, workspace_t=plan.flange_translation_s1,
                systematic_rot_arcsec=r.systematic_rot_arcsec,
                systematic_pos_m=r.systematic_pos_m, repeat_rot_arcsec=r.repeat_rot_arcsec,
                repeat_pos_m=r.repeat_pos_m)
        self.park_pose = Frame(g.home.rotation, g.home.origin + np.asarray(r.park_translation_m),
                               "S2", "S1")

    # -- robot ---------------------------------------------------------------------------------
    def command_joints(self, R_s1: ArrayLike, t_s1: ArrayLike, current: ArrayLike | None = None,
                       *, fold: bool = True) -> tuple[Arr, NDArray[np.bool_]]:
        """The controller's joints for flange poses (N,3,3), (N,3) in S1: the nominal IK on the
        arm's branch (that of the bench's home joints), each joint the 2π copy nearest
        ``current`` (the twin's joints by default) — with ``fold`` (a joint move) stepped back
        inside the limits, without it (a linear move) not found when outside
        (:func:`bsdf_instrument.kinematics.on_branch`). ``(q (N,6), found (N,))``; a twin
        without an arm has no joints (ValueError). The joints do not depend on
        ``robot.error_model``: with the field model on a bench with an arm they still give the
        reach and the move times."""
        setup = self.arm_setup
        if setup is None:
            raise ValueError("this twin's bench has no arm: no joints")
        if self._branch is None:
            self._branch = setup.branch  # an FK of the home joints: once
        cur = self.joints if current is None else current
        R = np.asarray(R_s1, float).reshape(-1, 3, 3)
        Rb, tb = setup.to_base(R, np.asarray(t_s1, float).reshape(-1, 3))
        if len(R) == 1 and np.ndim(cur) == 1:  # one move: the scalar closed form (faster)
            q, ok = on_branch_one(setup.model, Rb[0], tb[0], self._branch, np.asarray(cur),
                                  fold=fold)
            return q[None], np.array([ok])
        return on_branch(setup.model, Rb, tb, self._branch, np.broadcast_to(cur, (len(R), 6)),
                         fold=fold)

    def line_joints(self, R_s1: Arr, t_s1: Arr) -> LinePath:
        """The joints a linear move (``movel``) from the current command to the flange pose
        ``R_s1 (3, 3)``, ``t_s1 (3,)`` ends at: the controller follows the straight line
        continuously (:func:`bsdf_instrument.kinematics.follow_line`, sampled every
        :data:`LINE_STEP_RAD` and :data:`LINE_STEP_M`) — the nearest copy of the end pose alone
        can differ by a turn of a wrist after a large reorientation. Not ``ok`` when a sample
        is out of reach or a joint passes its limit (the move is refused)."""
        setup = self.arm_setup
        assert setup is not None and self.joints is not None
        if self._branch is None:
            self._branch = setup.branch
        start = self.flange_cmd
        return follow_line(setup, self._branch, start.rotation, start.origin, R_s1, t_s1,
                           self.joints, step_rad=LINE_STEP_RAD, step_m=LINE_STEP_M)

    def actual_batch(self, R_cmd: Arr, t_cmd: Arr, repeat: bool = True) -> tuple[Arr, Arr]:
        """Actual flange poses for commands (N,3,3), (N,3) in S1, each reached from the home
        joints' branch (validate's batch moves; a fresh non-repeatable error per pose unless
        ``repeat`` is False). An arm pose it cannot reach raises :class:`UnreachablePose`."""
        rng = self.rng["robot_repeat"] if repeat else None
        q = None
        if self.arm_setup is not None:
            q, ok = self.command_joints(R_cmd, t_cmd, self.arm_setup.home_joints)
            if not ok.all():
                raise UnreachablePose(f"{int((~ok).sum())} of {ok.size} commanded poses are out "
                                      f"of the arm's reach on branch {self.arm_setup.branch}")
        if self.arm is None:
            assert self.robot_model is not None
            return self.robot_model.actual(R_cmd, t_cmd, rng)
        assert q is not None
        return self.arm.actual(q, rng)

    def _actual(self, cmd: Frame, repeat: bool = True) -> Frame:
        rng = self.rng["robot_repeat"] if repeat else None
        if self.arm is None:
            assert self.robot_model is not None
            R, t = self.robot_model.actual(cmd.rotation[None], cmd.origin[None], rng)
        else:
            assert self.joints is not None
            R1, t1 = self.arm.actual_one(self.joints, rng)
            return Frame(R1, t1, "S2", "S1")
        return Frame(R[0], t[0], "S2", "S1")

    def reachable(self, cmd: Frame) -> bool:
        """Whether a linear move from the current joints reaches ``cmd`` (always, arm-less)."""
        if self.arm_setup is None:
            return True
        with self.lock:
            return bool(self.command_joints(cmd.rotation[None], cmd.origin[None])[1][0])

    def move_robot(self, cmd: Frame, joints: Arr | None = None) -> Frame:
        """Command the flange (S2 in S1); the actual pose gets the systematic error of this
        command and a fresh non-repeatable draw. Returns the actual pose (time not advanced).
        With an arm, the joints go to the command's IK solution on the current branch
        (``joints``: that solution, when the caller has just computed it with
        :meth:`command_joints`); a pose it cannot reach raises :class:`UnreachablePose` and
        nothing moves (a controller refuses a ``movel`` without an IK solution)."""
        with self.lock:
            if self.arm_setup is not None and joints is not None:
                self.joints = np.asarray(joints, float).copy()
            elif self.arm_setup is not None:
                q, ok = self.command_joints(cmd.rotation[None], cmd.origin[None])
                if not ok[0]:
                    raise UnreachablePose(
                        f"flange pose {np.round(cmd.origin, 4).tolist()} m (S1) has no IK "
                        f"solution on the arm's branch {self.arm_setup.branch} within its "
                        "limits")
                self.joints = q[0]
            self.flange_cmd = cmd
            self.flange_actual = self._actual(cmd)
            return self.flange_actual

    @property
    def parked(self) -> bool:
        """True when the flange is at the park pose: the sample is out of the beam."""
        return self.true_state().parked

    def _parked(self, flange: Frame) -> bool:
        d = math.dist(flange.origin.tolist(), self.park_pose.origin.tolist())
        return d < self.params.robot.park_tolerance_m

    def s3_in_s0(self, flange: Frame | None = None) -> Frame:
        """True S3 in S0 for an actual flange pose (the current one by default)."""
        fl = self.flange_actual if flange is None else flange
        return self.s1_true.compose(fl).compose(self.tool_true)

    def s3_batch_s0(self, R_fl: Arr, t_fl: Arr) -> tuple[Arr, Arr]:
        """True S3 rotation and origin in S0 for actual flange poses (N,3,3), (N,3)."""
        R1, t1 = self.s1_true.rotation, self.s1_true.origin
        Rt, tt = self.tool_true.rotation, self.tool_true.origin
        R2 = R1 @ R_fl
        return R2 @ Rt, t1 + t_fl @ R1.T + R2 @ tt

    # -- detector block ------------------------------------------------------------------------
    def block_rotation(self, beta_cmd: ArrayLike) -> Arr:
        """True block rotation (S0) at commanded β: about the true axis by the true β, then the
        wobble tilt out of the rotation plane."""
        d = self.params.detector
        b = np.asarray(beta_cmd, float) + self.beta_offset
        w = d.wobble_arcsec * ARCSEC * np.sin(b + np.radians(d.wobble_phase_deg))
        W = rotation_matrices(self._tilt_unit, w * self._tilt_norm)
        B = rotation_matrices(self._axis_unit, b * self._axis_norm)
        return B @ W

    def _observation_scalar(self, beta_cmd: float) -> tuple[float, float, float]:
        """:meth:`observation_true` of one commanded β with scalar math (the hot path)."""
        b = float(beta_cmd) + self.beta_offset
        w = self._wobble_rad * math.sin(b + self._wobble_phase)
        v = _rotate(self._tilt_t, w * self._tilt_norm, self._u0_t)
        return _rotate(self._axis_t, b * self._axis_norm, v)

    def observation_true(self, beta_cmd: ArrayLike) -> Arr:
        """True direction (S0) from the centre towards the detector at commanded β."""
        return self.block_rotation(beta_cmd) @ self.u0_true

    def detector_smr_s0(self, beta_cmd: ArrayLike) -> Arr:
        r = self.geometry.detector_smr_radius_m
        return self.centre_true + r * self.observation_true(beta_cmd)

    # -- tracker -------------------------------------------------------------------------------
    def smr_true_t(self, name: str) -> Arr:
        """True position in T of a named SMR in the current state."""
        with self.lock:
            if name == self.geometry.detector_smr:
                return self.s0_true.to_parent(self.detector_smr_s0(self.beta_cmd))
            for frame, lay in self.geometry.layouts.items():
                if name in lay.names:
                    local = self.smr_true[frame][lay.names.index(name)]
                    return self._frame_in_t(frame).to_parent(local)
        raise KeyError(name)

    def _frame_in_t(self, frame: str) -> Frame:
        if frame == "S0":
            return self.s0_true
        if frame == "S1":
            return self.s0_true.compose(self.s1_true)
        if frame == "S2":
            return self.s0_true.compose(self.s1_true).compose(self.flange_actual)
        if frame == "S3":
            return self.s0_true.compose(self.s3_in_s0())
        raise KeyError(frame)

    def smr_names(self) -> list[str]:
        names = [n for lay in self.geometry.layouts.values() for n in lay.names]
        return [*names, self.geometry.detector_smr]

    def tracker_noise(self, shape: tuple[int, ...], tof: bool = False) -> Arr:
        t = self.params.tracker
        return self.rng["tracker"].normal(scale=t.tof_sigma_m if tof else t.sigma_m, size=shape)

    def beam_breaks(self) -> bool:
        """Draw whether this measurement loses the beam (probability or an armed fault)."""
        with self.lock:
            if self.beam_break_armed > 0:
                self.beam_break_armed -= 1
                return True
        return bool(self.rng["beam"].random() < self.params.tracker.beam_break_prob)

    # -- characterisation by theodolite ---------------------------------------------------------
    def theodolite_vectors(self, betas: ArrayLike) -> tuple[Arr, Arr]:
        """V_incident and V_observation(β) in S0 as the theodolite chain gives them (sec. 4.2):
        each vector with ε_theo (the observation also with atan(A/l) from the centre SMR), then
        one basis-change rotation with RSS(ε_theo, atan(A*/L)) per component."""
        p, rng = self.params, self.rng["theodolite"]
        th = p.theodolite
        eps = th.sigma_arcsec * ARCSEC
        psi = np.arctan(p.tracker.sigma_m / th.distance_m)
        basis = np.hypot(eps, np.arctan(p.tracker.tof_sigma_m / th.mirror_distance_m))
        B = _small_rotation(rng, basis)
        b = np.atleast_1d(np.asarray(betas, float))

        def tilt(v: Arr, sigma: float) -> Arr:
            e = rng.normal(scale=sigma, size=v.shape)
            e -= np.sum(e * v, -1, keepdims=True) * v  # perpendicular: two angles of σ each
            return np.einsum("...ij,...j->...i", so3.rotvec_to_matrix(e), v)

        inc = B @ tilt(self.incident_true[None], eps)[0]
        obs = tilt(self.observation_true(b), float(np.hypot(eps, psi))) @ B.T
        return inc, obs

    # -- optics --------------------------------------------------------------------------------
    def source_signal(self, t: float | None = None) -> float:
        """S_src (A) at the twin time ``t``: nominal current with its linear drift."""
        s = self.params.source
        now = self.clock.monotonic() if t is None else t
        return s.signal_a * (1.0 + s.drift_rel_per_h * (now - self.t0) / 3600.0)

    def true_state(self) -> TrueState:
        """The truth of the current (actual flange pose, commanded β), computed once per state
        (a move replaces ``flange_actual`` or ``beta_cmd``, so the next call recomputes)."""
        with self.lock:
            fl, b = self.flange_actual, self.beta_cmd
            st = self._state
            if st is not None and st.flange is fl and st.beta_cmd == b:
                return st
            # the directions in S3: R3ᵀ·v with R3 = R1·R_fl·R_tool, as Python floats (R1ᵀ of
            # the fixed incident direction once)
            R1, Rt, inc_s1 = self._s3_rows
            F = fl.rotation.tolist()
            obs = self._observation_scalar(b)
            ti, pi, ts, ps = angles_from_unit_vectors(
                _mul_t(Rt, _mul_t(F, inc_s1)), _mul_t(Rt, _mul_t(F, _mul_t(R1, obs))))
            lit = ti < math.pi / 2 and ts < math.pi / 2
            parked = self._parked(fl)
            inc = self.incident_true
            cos_beam = obs[0] * inc[0] + obs[1] * inc[1] + obs[2] * inc[2]
            sees = math.acos(min(1.0, max(-1.0, cos_beam))) < math.radians(
                self.params.detector.acceptance_deg)
            st = TrueState(fl, b, (ti, pi, ts, ps), math.cos(ti),
                           float(self.bsdf(ti, pi, ts, ps)), lit, parked, sees)
            self._state = st
            return st

    def true_angles(self, s3: Frame | None = None, beta_cmd: float | None = None) -> Arr:
        """True (θi, φi, θs, φs) rad of the actual sample and detector (of the current state
        when no S3 placement and β are given)."""
        if s3 is None and beta_cmd is None:
            return np.array(self.true_state().angles)
        f = self.s3_in_s0() if s3 is None else s3
        b = self.beta_cmd if beta_cmd is None else beta_cmd
        return angles_from_vectors(f.rotation.T @ self.incident_true,
                                   f.rotation.T @ self.observation_true(b))

    def true_bsdf(self) -> float:
        """The sample's BSDF at the true angles of the current state (sr⁻¹)."""
        return self.true_state().bsdf

    def detector_current(self) -> float:
        """Noise-free photocurrent (A) now: the direct beam when the sample is parked and the
        detector looks into the beam, else the scattered signal (eq. 1, overfilled: zero where
        light or detector is behind the sample)."""
        with self.lock:
            st = self.true_state()
            src = self.source_signal()
            if st.parked:
                return src if st.sees_beam else 0.0
            if not st.lit:
                return 0.0
            return src * self.optics.omega_det_sr * st.cos_theta_i * st.bsdf

    def radiometer_samples(self, n: int, range_a: float, nplc: float,
                           zero_corrected: bool) -> Arr:
        """``n`` readings (A): current·(1 + source noise) + dark (+ offset if not zeroed)
        + reading noise."""
        p = self.params
        rng = self.rng["radiometer"]
        i0 = self.detector_current()
        src_noise = self.rng["source"].normal(scale=p.source.noise_rel, size=n)
        value = i0 * (1 + src_noise) + p.radiometer.dark_a
        if not zero_corrected:
            value = value + p.radiometer.offset_a
        return value + rng.normal(scale=self._reading_sigma(range_a, nplc), size=n)

    def radiometer_sample_1(self, range_a: float, nplc: float, zero_corrected: bool) -> float:
        """:meth:`radiometer_samples` of one reading in Python floats (the per-point path): the
        same draws from the same streams, the same operations, the same bits."""
        p = self.params
        rng = self.rng["radiometer"]
        i0 = self.detector_current()
        value = i0 * (1.0 + float(self.rng["source"].normal(scale=p.source.noise_rel))) \
            + p.radiometer.dark_a
        if not zero_corrected:
            value = value + p.radiometer.offset_a
        return value + float(rng.normal(scale=self._reading_sigma(range_a, nplc)))

    def _reading_sigma(self, range_a: float, nplc: float) -> float:
        """:meth:`ReadingModel.sigma`, remembered per (range, NPLC): a reading's noise."""
        key = (range_a, nplc)
        sigma = self._sigma.get(key)
        if sigma is None:
            sigma = self._sigma[key] = self.reading.sigma(range_a, nplc)
        return sigma
