"""In-process simulated back ends of the four roles on a :class:`~sim.twin.physics.Twin`
(driver short name ``sim``). Time passes on the twin's clock with the time model of
``sim.twin.timing``.

``from_config(name=, address=, options=, context=)`` takes the twin from ``context.twin``; without
one it builds a twin from ``options["profile"]`` (default: csl-config1) on ``context.clock`` —
back ends built that way do not share a bench, so give the twin in the context for a real run.

The robot controller reports the pose it believes (the commanded one, like encoder kinematics):
the twin's systematic and non-repeatable errors are only visible to the tracker. The robot is
'parked' (sample out of the beam, for the S_src reference) at the twin's park pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from bsdf_instrument.frames import Frame
from drivers.errors import (
    BeamBroken,
    ConfigurationError,
    LimitViolation,
    MotionError,
    ProtectiveStop,
    RadiometerOverflow,
)
from drivers.interfaces import (
    Identity,
    InstrumentStatus,
    LaserTracker,
    Pose,
    Radiometer,
    RadiometerReading,
    RobotController,
    RotationStage,
    TrackerPoint,
)
from drivers.registry import DriverContext
from sim.twin import timing
from sim.twin.profile import shipped_profiles

if TYPE_CHECKING:  # the twin's physics is built by from_config: resolving a driver needs none
    from sim.twin.physics import Twin

IDENTITY_VENDOR = "bsdf-instrument twin"


class _SimBase:
    """Shared construction: a twin and a name/address."""

    twin: Twin

    @classmethod
    def from_config(cls, *, name: str, address: str, options: dict[str, Any],
                    context: DriverContext) -> Any:
        twin = context.twin
        opts = dict(options)
        if twin is None:
            from sim.twin.physics import Twin

            profile = opts.pop("profile", None) or shipped_profiles()[0]
            twin = Twin.from_profile(profile, clock=context.clock)
        else:
            opts.pop("profile", None)
        if opts:
            raise ConfigurationError(f"unknown options for the sim {cls.__name__}",
                                     field="options", value=opts)
        return cls(name, address, twin=twin)

    @classmethod
    def bench_facts(cls, bench: Any) -> Any:
        """The twin's time model, park pose and ranges for a bench file (sim.twin.observer)."""
        from sim.twin.observer import bench_facts

        return bench_facts(bench)


class SimTracker(_SimBase, LaserTracker):
    """Measures the twin's SMRs with per-axis noise; beams break with the twin's probability or
    when armed (``inject_beam_break``); ``near`` farther than ``search_radius_m`` finds nothing."""

    search_radius_m = 0.05

    def __init__(self, name: str, address: str = "twin://tracker", *, twin: Twin) -> None:
        super().__init__(name, address)
        self.twin = twin
        self._locked = False
        self._initialised = False

    def _connect(self) -> None:
        self._locked = False

    def _close(self) -> None:
        self._initialised = False

    def identify(self) -> Identity:
        return Identity(IDENTITY_VENDOR, "SimTracker", self.twin.name, "1")

    def status(self) -> InstrumentStatus:
        return InstrumentStatus(self._initialised, "ready" if self._initialised else "idle",
                                {"beam_locked": self._locked})

    def initialise(self) -> None:
        self._initialised = True

    def inject_beam_break(self, count: int = 1) -> None:
        with self.twin.lock:
            self.twin.beam_break_armed += int(count)

    def measure(self, target: str, near: ArrayLike | None = None) -> TrackerPoint:
        with self.lock:
            if near is not None:
                n = np.asarray(near, dtype=float)
                if n.shape != (3,) or not np.all(np.isfinite(n)):
                    raise MotionError(f"cannot point at near={np.asarray(near).tolist()}",
                                      instrument=self.name, address=self.address,
                                      hint="give 3 finite coordinates in metres")
            try:
                truth = self.twin.smr_true_t(target)
            except KeyError:
                raise BeamBroken(f"no reflector {target!r} on the bench", instrument=self.name,
                                 address=self.address) from None
            self.twin.clock.sleep(timing.tracker_measure_s(self.twin.params.tracker))
            if near is not None and np.linalg.norm(truth - n) > self.search_radius_m:
                self._locked = False
                raise BeamBroken(f"no reflector found within {self.search_radius_m} m of near",
                                 instrument=self.name, address=self.address,
                                 hint="check the nominal position of " + target)
            if self.twin.beam_breaks():
                self._locked = False
                raise BeamBroken(f"beam lost while measuring {target}", instrument=self.name,
                                 address=self.address, hint="clear the line of sight, re-measure")
            self._locked = True
            sigma = self.twin.params.tracker.sigma_m
            xyz = truth + self.twin.tracker_noise((3,))
            return TrackerPoint(target, xyz, np.full(3, sigma), self.twin.clock.monotonic())

    def beam_locked(self) -> bool:
        return self._locked

    def stop(self) -> None:
        """Measurements are atomic on the twin: nothing to stop."""


@dataclass(frozen=True)
class _Move:
    """A twin robot move: from where, to where (and joints), how long, started when, and
    whether an armed protective stop strikes it."""

    start: Frame
    target: Frame
    q: Any
    duration: float
    started: float
    fault: bool
    timeout: float | None


class SimRobot(_SimBase, RobotController):
    """Moves the twin's flange; the controller reports the commanded pose."""

    def __init__(self, name: str, address: str = "twin://robot", *, twin: Twin) -> None:
        super().__init__(name, address)
        self.twin = twin
        self._powered = False
        self._fault: str | None = None
        self._armed: set[str] = set()
        self._pending: _Move | None = None

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        self._powered = False

    def identify(self) -> Identity:
        return Identity(IDENTITY_VENDOR, "SimRobot", self.twin.name, "1")

    def status(self) -> InstrumentStatus:
        ok = self._fault is None
        return InstrumentStatus(ok, self._fault or ("ready" if self._powered else "powered_off"),
                                {"parked": self.twin.parked})

    def power_on(self) -> None:
        self._powered = True

    def inject(self, kind: str) -> None:
        """Arm ``"protective_stop"`` for the next move."""
        self._armed.add(kind)

    def _pose(self, f: Frame) -> Pose:
        return Pose(f.rotation, f.origin)

    def move_to(self, pose: Pose, *, speed: float | None = None,
                acceleration: float | None = None, timeout: float | None = None) -> Pose:
        return self._move(pose, None, speed, acceleration, timeout)

    def move_joint(self, pose: Pose, *, near: ArrayLike, speed: float | None = None,
                   acceleration: float | None = None, timeout: float | None = None) -> Pose:
        """``movej`` to the nominal IK solution of ``pose`` nearest ``near`` (each joint's 2π
        copy nearest it, stepped inside the limits), timed in joint space; ``speed`` rad/s replaces
        the twin's joint speed cap (``robot.joint_speed_deg_s``)."""
        return self._move(pose, self._check_joint_move(near), speed, acceleration, timeout)

    def _check_joint_move(self, near: ArrayLike) -> Any:
        q_near = np.asarray(near, float)
        if q_near.shape != (6,) or not np.all(np.isfinite(q_near)):
            raise MotionError(f"move_joint near must be 6 finite joint angles (rad), got {near!r}",
                              instrument=self.name, address=self.address)
        if self.twin.arm_setup is None:
            raise MotionError("this twin's bench has no arm: no joint moves",
                              instrument=self.name, address=self.address,
                              hint="add an arm: section to the bench file")
        return q_near

    #: a started move runs in twin time while the stage turns (:meth:`start_move`)
    concurrent_moves = True

    def start_move(self, pose: Pose, *, near: ArrayLike | None = None,
                   speed: float | None = None, acceleration: float | None = None,
                   timeout: float | None = None) -> None:
        """Check and time the move, and return at once; the twin's clock runs on while the
        stage moves and :meth:`wait_move` sleeps the rest of it (the move lands then,
        atomically, or its armed fault strikes)."""
        if near is not None:
            self._check_joint_move(near)
        with self.lock:
            if self._pending is not None:
                raise MotionError("a move is in progress: wait_move() first",
                                  instrument=self.name, address=self.address)
            self._pending = self._begin(pose, near, speed, acceleration, timeout)

    def wait_move(self) -> Pose:
        with self.lock:
            pending, self._pending = self._pending, None
            if pending is None:
                raise MotionError("wait_move without a started move", instrument=self.name,
                                  address=self.address)
            return self._end(pending)

    def _move(self, pose: Pose, near: ArrayLike | None, speed: float | None,
              acceleration: float | None, timeout: float | None) -> Pose:
        """A linear move (``near`` None) or a joint move to the solution nearest ``near``."""
        with self.lock:
            if self._pending is not None:
                raise MotionError("a move is in progress: wait_move() first",
                                  instrument=self.name, address=self.address)
            return self._end(self._begin(pose, near, speed, acceleration, timeout))

    def _begin(self, pose: Pose, near: ArrayLike | None, speed: float | None,
               acceleration: float | None, timeout: float | None) -> _Move:
        """The move's checks, target joints and duration, from now (nothing moves yet)."""
        with self.lock:
            for label, v in (("speed", speed), ("acceleration", acceleration),
                             ("timeout", timeout)):
                if v is not None and not (math.isfinite(v) and v > 0):
                    raise MotionError(f"{label} must be positive and finite, got {v!r}",
                                      instrument=self.name, address=self.address)
            if self._fault:
                raise ProtectiveStop(f"robot in {self._fault}", instrument=self.name,
                                     address=self.address, hint="reset_fault() first")
            if not self._powered:
                raise MotionError("robot is not powered", instrument=self.name,
                                  address=self.address, hint="power_on() first")
            start = self.twin.flange_cmd
            target = Frame(pose.rotation, pose.translation, "S2", "S1")
            step = target.origin - start.origin
            dist = math.sqrt(float(step @ step))
            rp = self.twin.params.robot
            arm = self.twin.arm_setup
            q: Any = None
            if arm is not None:  # the controller's IK on its branch, timed in joint space
                q = self._joints_for(target, near)
                # the time model's accurate angle (acos loses 1e-8 rad near 0: a null move)
                exact = timing.rotation_angle_1(start.rotation, target.rotation)
                assert self.twin.joints is not None
                dq = q - self.twin.joints
                moved = bool(timing.robot_move_s(rp, exact, dist) > 0) or bool(
                    near is not None and np.abs(dq).max() > 0)
                if speed is None:
                    scale = 1.0
                elif near is None:
                    scale = speed / rp.linear_speed_m_s
                else:
                    scale = speed / math.radians(rp.joint_speed_deg_s)
                duration = timing.robot_joint_move_s(rp, arm, dq, moved, scale)
            else:
                # trace(R_startᵀ R_target) = Σ R_start ∘ R_target: the angle without a matmul
                cos_angle = (float(np.vdot(start.rotation, target.rotation)) - 1.0) / 2.0
                angle = math.acos(min(1.0, max(-1.0, cos_angle)))
                if speed is not None:
                    rp = type(rp)(**{**rp.__dict__, "linear_speed_m_s": speed})
                duration = float(timing.robot_move_s(rp, angle, dist))
            fault = "protective_stop" in self._armed
            self._armed.discard("protective_stop")
            return _Move(start, target, q, float(duration), self.twin.clock.monotonic(), fault,
                         timeout)

    def _end(self, m: _Move) -> Pose:
        """Sleep the rest of the move in twin time, then land it (or its fault, or timeout)."""
        def sleep_until(t: float) -> None:
            left = m.started + t - self.twin.clock.monotonic()
            if left > 0:
                self.twin.clock.sleep(left)

        if m.fault:
            part = Frame(m.start.rotation,
                         m.start.origin + 0.1 * (m.target.origin - m.start.origin), "S2", "S1")
            sleep_until(0.1 * m.duration)
            self.twin.move_robot(part)
            self._fault = "PROTECTIVE_STOP"
            raise ProtectiveStop("PROTECTIVE_STOP during the move", instrument=self.name,
                                 address=self.address, hint="make the cell safe, reset_fault")
        if m.timeout is not None and m.duration > m.timeout:
            sleep_until(m.timeout)
            from drivers.errors import MotionTimeout

            raise MotionTimeout(f"move needs {m.duration:.1f} s > timeout {m.timeout} s",
                                instrument=self.name, address=self.address)
        sleep_until(m.duration)
        self.twin.move_robot(m.target, m.q)
        return self._pose(m.target)

    def _joints_for(self, target: Frame, near: ArrayLike | None) -> Any:
        """The target joints: a linear move keeps every joint's turn (a pose whose joints it
        would take past a limit is refused, as a controller refuses such a ``movel``); a joint
        move takes the copy nearest ``near`` inside the limits."""
        arm = self.twin.arm_setup
        assert arm is not None
        R, t = target.rotation[None], target.origin[None]
        if near is not None:
            q, ok = self.twin.command_joints(R, t, near)
            if ok[0]:
                return q[0]
        else:
            line = self.twin.line_joints(target.rotation, target.origin)
            if line.ok:
                return line.q[-1]
            if line.limit_joint is not None:
                j = line.limit_joint
                raise MotionError(
                    f"movel to {np.round(target.origin, 4).tolist()} m would take joint {j + 1} "
                    f"past its limit ±{math.degrees(float(arm.model.upper[j])):.0f} deg at "
                    f"{line.s[len(line.q)]:.0%} of the line (it is at "
                    f"{math.degrees(float(line.q[-1][j])):.1f} deg there; a linear move cannot "
                    "change a joint's turn)", instrument=self.name, address=self.address,
                    hint="plan an unwinding joint move (move_joint) first: the sequencer does "
                         "when the bench gives limits.joints")
        where = np.round(target.origin, 4).tolist()
        raise MotionError(
            f"no inverse kinematics solution for {where} m on the arm's branch {arm.branch} "
            "within its joint limits", instrument=self.name, address=self.address,
            hint="the pose is out of the arm's reach: check it with --dry-run")

    def joints(self) -> Any:
        """The twin arm's joints (its controller's, rad), None without an arm."""
        q = self.twin.joints
        return None if q is None else np.array(q, float)

    def inverse_kinematics(self, pose: Pose, near: ArrayLike) -> Any:
        """The twin controller's (nominal) IK on its branch nearest ``near``; None when it has
        none within the limits."""
        if self.twin.arm_setup is None:
            raise NotImplementedError("this twin's bench has no arm")
        q, ok = self.twin.command_joints(np.asarray(pose.rotation)[None],
                                         np.asarray(pose.translation)[None], near)
        return np.array(q[0], float) if ok[0] else None

    def park(self, speed: float | None = None) -> Pose:
        """Move to the twin's park pose (sample out of the beam)."""
        f = self.twin.park_pose
        return self.move_to(Pose(f.rotation, f.origin), speed=speed)

    def current_pose(self) -> Pose:
        return self._pose(self.twin.flange_cmd)

    def is_moving(self) -> bool:
        m = self._pending
        return m is not None and self.twin.clock.monotonic() < m.started + m.duration

    def stop(self) -> None:
        """Stop a started move: moves land atomically in twin time, so the arm stays at the
        pose it started from (a move already over lands); nothing else is in progress."""
        with self.lock:
            m, self._pending = self._pending, None
            if m is not None and not m.fault and self.twin.clock.monotonic() >= (
                    m.started + m.duration):
                self.twin.move_robot(m.target, m.q)

    def fault(self) -> str | None:
        return self._fault

    def reset_fault(self) -> None:
        self._fault = None


class SimStage(_SimBase, RotationStage):
    """The detector block's axis on the twin (β in rad, limits ±``limit_rad``)."""

    limit_rad = math.radians(185.0)

    def __init__(self, name: str, address: str = "twin://stage", *, twin: Twin) -> None:
        super().__init__(name, address)
        self.twin = twin
        self._errors: list[str] = []
        self._armed: set[str] = set()
        self._target: float | None = None
        self._t_end = 0.0

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def identify(self) -> Identity:
        return Identity(IDENTITY_VENDOR, "SimStage", self.twin.name, "1")

    def status(self) -> InstrumentStatus:
        return InstrumentStatus(True, "moving" if self.is_moving() else "idle",
                                {"beta_rad": self.twin.beta_cmd})

    def inject(self, kind: str) -> None:
        """Arm ``"following_error"`` or ``"limit"`` for the next move."""
        self._armed.add(kind)

    def home(self) -> None:
        self.move_to(0.0)

    def move_to(self, angle: float, *, wait: bool = True, timeout: float | None = None) -> float:
        with self.lock:
            a = float(angle)
            if not math.isfinite(a):
                raise LimitViolation(f"stage target {angle!r} is not finite",
                                     instrument=self.name, address=self.address)
            if abs(a) > self.limit_rad or "limit" in self._armed:
                self._armed.discard("limit")
                self._errors.append("limit switch")
                raise LimitViolation(f"target {math.degrees(a):.4f} deg hits a limit",
                                     instrument=self.name, address=self.address)
            if "following_error" in self._armed:
                self._armed.discard("following_error")
                self._errors.append("following error")
                raise MotionError("following error: motion aborted", instrument=self.name,
                                  address=self.address, hint="check the stage for a jam")
            dt = float(timing.stage_move_s(self.twin.params.detector, a - self.twin.beta_cmd))
            self._target = a
            self._t_end = self.twin.clock.monotonic() + dt
            if not wait:
                return a
            return self.wait(timeout)

    def _finish(self) -> None:
        if self._target is not None and self.twin.clock.monotonic() >= self._t_end:
            with self.twin.lock:
                self.twin.beta_cmd = self._target
            self._target = None

    def position(self) -> float:
        self._finish()
        return float(self.twin.beta_cmd)

    def is_moving(self) -> bool:
        self._finish()
        return self._target is not None

    def wait(self, timeout: float | None = None) -> float:
        remaining = self._t_end - self.twin.clock.monotonic()
        if self._target is not None and remaining > 0:
            self.twin.clock.sleep(remaining)
        self._finish()
        return float(self.twin.beta_cmd)

    def stop(self) -> None:
        """Stop now: the twin's stage is left where the move would have been (atomic moves)."""
        with self.lock:
            if self._target is not None:
                self._t_end = self.twin.clock.monotonic()
                self._finish()

    def errors(self) -> list[str]:
        out, self._errors = self._errors, []
        return out


class SimRadiometer(_SimBase, Radiometer):
    """Reads the twin's detector current (A) with ranges, noise, dark current and offset."""

    def __init__(self, name: str, address: str = "twin://radiometer", *, twin: Twin) -> None:
        super().__init__(name, address)
        self.twin = twin
        self.range_a: float | None = None
        self.nplc = 1.0
        self.zeroed = False
        self._armed: set[str] = set()

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def identify(self) -> Identity:
        return Identity(IDENTITY_VENDOR, "SimRadiometer", self.twin.name, "1")

    def status(self) -> InstrumentStatus:
        return InstrumentStatus(True, "ready", {"range_a": self.range_a, "nplc": self.nplc})

    def inject(self, kind: str) -> None:
        """Arm ``"overflow"`` for the next reading."""
        self._armed.add(kind)

    def configure(self, *, range_a: float | None = None, nplc: float | None = None) -> None:
        ranges = self.twin.params.radiometer.ranges_a
        if range_a is not None and not any(math.isclose(range_a, r) for r in ranges):
            raise ConfigurationError(f"range {range_a!r} A is not one of {list(ranges)}",
                                     field=f"{self.name}.range_a", value=range_a)
        if nplc is not None and not (math.isfinite(nplc) and 0.01 <= nplc <= 60):
            raise ConfigurationError("NPLC must be in [0.01, 60]", field=f"{self.name}.nplc",
                                     value=nplc)
        self.range_a = range_a
        if nplc is not None:
            self.nplc = float(nplc)

    def zero_correct(self) -> None:
        self.twin.clock.sleep(timing.radiometer_read_s(self.twin.params.radiometer, 10, 1.0))
        self.zeroed = True

    def read(self, n: int = 1) -> RadiometerReading:
        if not isinstance(n, int) or n < 1:
            raise ConfigurationError("the number of readings must be a positive integer",
                                     field=f"{self.name}.n", value=n)
        with self.lock:
            model = self.twin.reading
            rng_a = self.range_a or model.auto_range(self.twin.detector_current())
            self.twin.clock.sleep(timing.radiometer_read_s(self.twin.params.radiometer, n,
                                                           self.nplc))
            if n == 1:  # one reading (the per-point path): Python floats, the same bits
                value = self.twin.radiometer_sample_1(rng_a, self.nplc, self.zeroed)
                mean, std = value, 0.0
                over = abs(value) > model.params.overrange_rel * rng_a
            else:
                values = self.twin.radiometer_samples(n, rng_a, self.nplc, self.zeroed)
                mean, std = float(values.mean()), float(values.std(ddof=1))
                over = bool(np.any(model.overflowed(values, rng_a)))
            over = over or "overflow" in self._armed
            self._armed.discard("overflow")
            if over:
                raise RadiometerOverflow(f"reading above the {rng_a:.0e} A range",
                                         instrument=self.name, address=self.address,
                                         hint="use a larger range or auto-range")
            return RadiometerReading(mean, std, n, False, self.twin.clock.monotonic(),
                                     self.range_a)
