"""ophyd-async devices for the bench's four roles, over any back end (twin, emulator + real
driver, real hardware), for a bluesky RunEngine.

A :class:`BenchSession` holds one bench: its instruments (built from the bench file as a run
builds them, behind the same fault policies), its clock and twin, and the
:class:`~sequences.phases.context.RunContext` the phases' own move and read functions take. The
devices call those functions, so a move through a device is the move a run makes:

* :class:`StageDevice` ``set(β deg)`` → :func:`sequences.phases.common.move_stage` (stage soft
  limits, detector-arm keep-out with the held pose);
* :class:`RobotDevice` ``set(Pose | FlangeTarget)`` → :func:`sequences.phases.common.move_robot`
  (workspace, sample envelope, keep-out at the held β, joint space, the correction bound);
* :class:`RadiometerDevice` ``trigger()`` → the acquire phase's reading (``samples`` readings:
  mean and standard error of the mean, A); ``stage()`` configures it (range, NPLC) and
  zero-corrects it as acquire does;
* :class:`TrackerDevice` ``trigger()`` → :func:`sequences.phases.common.measure_smrs` of the
  sample frame's SMRs (beam-break retries, averaging), aimed from the robot's pose.

A move the guard refuses raises :class:`~drivers.errors.LimitViolation` in the device's status
(nothing moved). Driver calls run in a worker thread (``asyncio.to_thread``), never on the
RunEngine's loop, and one at a time per session (a lock): the guard checks each move with the
other mover held, so a plan that sets robot and stage together gets them in sequence. Readbacks
are uncached (each read asks the back end), so a staged read is never stale.

Units: β in degrees (what a facility scans in), robot translation in m and rotation vector in
rad, currents in A, tracker coordinates in m (tracker frame).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from bluesky.protocols import Locatable, Location, Stoppable, Triggerable
from numpy.typing import NDArray
from ophyd_async.core import (
    Array1D,
    AsyncStatus,
    StandardReadable,
    soft_signal_r_and_setter,
    soft_signal_rw,
)
from ophyd_async.core import StandardReadableFormat as Format

from drivers.clock import Clock
from drivers.errors import ConfigurationError
from drivers.interfaces import Instrument, Pose
from sequences import logs
from sequences.phases.context import Aborted, RunContext
from sequences.progress import ProgressBar

T = TypeVar("T")
Arr = NDArray[np.float64]


class BenchSession:
    """One bench for the devices: instruments, clock, twin, characterisation and compensation
    table, and the run context the phases' functions take (its motion guard is the run's).

    ``characterisation``/``calibration``: the bench's measured frames and compensation table
    (:meth:`from_run` takes a run's); without a characterisation the guard places poses with the
    nominal one, as a run does before its characterise phase."""

    def __init__(self, bench: Any, instruments: Mapping[str, Instrument], *, clock: Clock,
                 twin: Any = None, characterisation: Any = None, calibration: Any = None) -> None:
        self.bench = bench
        self.instruments = dict(instruments)
        self.log = logs.get_logger("bsdf_instrument.facility")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.ctx = RunContext(
            bench=bench, sequence=None, store=None, instruments=self.instruments, clock=clock,
            twin=twin, log=self.log, checkpoint=self._checkpoint, progress=self._progress,
            characterisation=characterisation, calibration=calibration)

    # --- construction ---------------------------------------------------------------------
    @classmethod
    def from_bench(cls, bench: str | Path | None = None, *, seed: int | None = None,
                   characterisation: Any = None, calibration: Any = None) -> BenchSession:
        """The bench file (a path or a shipped name; default the twin, csl-config1) with its
        instruments built as ``bsdf-bench run`` builds them: the twin for ``sim`` drivers
        (``seed``: the twin's, default the file's), the registry's drivers otherwise."""
        from bsdf_instrument.config import load_bench
        from sequences.runner import bench_file

        return cls._build(load_bench(bench_file(bench)), seed, characterisation, calibration)

    @classmethod
    def from_run(cls, run_dir: str | Path) -> BenchSession:
        """The bench of a stored run (its copy of the bench file, its twin seed) with the run's
        compensation table and the characterisation it records, checked as ``acquire`` checks
        an earlier run's table (:mod:`sequences.phases.calibration_source`)."""
        from bsdf_instrument.config import load_bench
        from sequences.phases import calibration_source
        from sequences.runner import read_metadata, stored_seed

        run_dir = Path(run_dir)
        metadata = read_metadata(run_dir)
        bench = load_bench(run_dir / "bench.yaml")
        table, _ = calibration_source.load_run_calibration(run_dir)
        origin = f"run {run_dir}"
        char = calibration_source.table_characterisation(table, origin)
        session = cls._build(bench, stored_seed(metadata, run_dir), char, table)
        calibration_source.check_compatible(table, session.ctx, origin)
        calibration_source.check_bound(table, getattr(bench, "safety_limits", None), origin)
        return session

    @classmethod
    def _build(cls, bench: Any, seed: int | None, characterisation: Any,
               calibration: Any) -> BenchSession:
        from drivers.clock import SYSTEM_CLOCK, ManualClock
        from sequences.faults import wrap_instruments
        from sequences.runner import build_instruments, build_twin, default_seed, uses_twin

        twin = None
        clock: Clock = SYSTEM_CLOCK
        if uses_twin(bench):
            twin = build_twin(bench, default_seed(bench) if seed is None else int(seed), None)
            clock = getattr(twin, "clock", None) or ManualClock()
        log = logs.get_logger("bsdf_instrument.facility")

        def record(event: str, instrument: str | None = None, **data: Any) -> None:
            log.warning(event, instrument=instrument, **data)

        instruments = wrap_instruments(build_instruments(bench, twin=twin, clock=clock), bench,
                                       clock=clock, record=record)
        return cls(bench, instruments, clock=clock, twin=twin,
                   characterisation=characterisation, calibration=calibration)

    # --- lifecycle ------------------------------------------------------------------------
    def connect(self) -> None:
        """Connect every instrument and make it ready as a run's ``connecting`` state does:
        tracker initialised, robot powered, stage homed."""
        for role, inst in self.instruments.items():
            with logs.bound(instrument=role):
                self.log.info("connected", identity=str(inst.connect()), address=inst.address)
        tracker: Any = self.instruments.get("tracker")
        if tracker is not None:
            tracker.initialise()
        robot: Any = self.instruments.get("robot")
        if robot is not None:
            robot.power_on()
        stage: Any = self.instruments.get("stage")
        if stage is not None:
            stage.home()

    def close(self) -> None:
        """Leave every instrument safe and close it (errors are logged, not raised)."""
        for role, inst in self.instruments.items():
            with contextlib.suppress(Exception):
                inst.safe()
            try:
                if inst.connected:
                    inst.close()
            except Exception as exc:
                self.log.warning("close_failed", instrument=role, error=str(exc))

    def __enter__(self) -> BenchSession:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- what the devices use -------------------------------------------------------------
    @property
    def twin(self) -> Any:
        return self.ctx.twin

    def instrument(self, role: str) -> Any:
        return self.ctx.instrument(role)

    def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Call ``fn`` (a phase function or a driver call) holding the session's lock."""
        with self._lock:
            return fn(*args, **kwargs)

    async def call(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """:meth:`run` in a worker thread: the RunEngine's loop never waits on a socket."""
        return await asyncio.to_thread(self.run, fn, *args, **kwargs)

    async def move(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """A guarded move (:meth:`call`): a stop request left from an earlier move is cleared
        first; a move that fails or is stopped leaves the guard not knowing the pose or β,
        so the next move is checked from what the instruments report."""
        self._stop.clear()
        try:
            return await self.call(fn, *args, **kwargs)
        except BaseException:
            guard = getattr(self.ctx, "guard", None)
            if guard is not None:
                guard.flange = guard.beta = guard.joints = None
                guard.plan = None
            raise

    async def stop_motion(self, role: str) -> None:
        """Stop ``role`` now (not waiting for the lock a move holds); the move's next
        checkpoint raises :class:`~sequences.phases.context.Aborted`."""
        self._stop.set()
        inst = self.instruments.get(role)
        if inst is not None:
            await asyncio.to_thread(inst.safe)

    def _checkpoint(self) -> None:
        if self._stop.is_set():
            self._stop.clear()
            raise Aborted("stopped through the device")

    def _progress(self, label: str, total: int, done: int = 0) -> ProgressBar:
        return ProgressBar(label, total, stream=None, done=done)


# --- movables ---------------------------------------------------------------------------------


class StageDevice(StandardReadable, Locatable[float], Stoppable):
    """The detector rotation stage: ``set(β)`` in degrees through the motion guard; ``beta`` the
    back end's position (deg); the bench's soft limits as configuration."""

    def __init__(self, session: BenchSession, name: str = "") -> None:
        self._session = session
        self._setpoint = math.nan
        limits = getattr(session.bench, "safety_limits", None)
        lo = getattr(limits, "beta_min_rad", None)
        hi = getattr(limits, "beta_max_rad", None)
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            self.beta, _ = soft_signal_r_and_setter(float, units="deg", precision=5,
                                                    getter=self._position)
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.beta_min, _ = soft_signal_r_and_setter(
                float, -math.inf if lo is None else math.degrees(lo), units="deg")
            self.beta_max, _ = soft_signal_r_and_setter(
                float, math.inf if hi is None else math.degrees(hi), units="deg")
        super().__init__(name=name)

    async def _position(self) -> float:
        stage = self._session.instrument("stage")
        return math.degrees(await self._session.call(stage.position))

    @AsyncStatus.wrap
    async def set(self, value: float) -> None:
        """Turn to ``value`` deg (:func:`~sequences.phases.common.move_stage`)."""
        from sequences.phases.common import move_stage

        beta = float(value)
        self._setpoint = beta
        await self._session.move(move_stage, self._session.ctx, math.radians(beta))
        await self.beta.get_value()  # the getter refreshes any subscriber

    async def locate(self) -> Location[float]:
        return {"setpoint": self._setpoint, "readback": await self.beta.get_value()}

    async def stop(self, success: bool = True) -> None:
        await self._session.stop_motion("stage")


@dataclass(frozen=True, eq=False)
class FlangeTarget:
    """A robot command: the flange S2 in S1 (rotation 3x3, translation m) and the fine-control
    correction (R_corr, T_corr) it carries, which the guard checks against the bench's bound.
    ``home_turns``: the flange is there already; a joint a turn from home is taken back."""

    rotation: Arr
    translation: Arr
    correction: tuple[Arr, Arr] | None = None
    home_turns: bool = False

    @classmethod
    def of(cls, value: Pose | FlangeTarget) -> FlangeTarget:
        if isinstance(value, FlangeTarget):
            return value
        if isinstance(value, Pose):
            return cls(value.rotation, value.translation)
        raise ConfigurationError(f"a robot target is a Pose or a FlangeTarget, got "
                                 f"{type(value).__name__}", field="robot.set", value=repr(value))


class RobotDevice(StandardReadable, Locatable[Any], Stoppable):
    """The robot: ``set(Pose | FlangeTarget)`` through the motion guard; ``translation`` (m) and
    ``rotvec`` (rad) the flange pose the controller reports, S2 in S1."""

    def __init__(self, session: BenchSession, name: str = "") -> None:
        self._session = session
        self._setpoint: FlangeTarget | None = None
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            self.translation, _ = soft_signal_r_and_setter(
                Array1D[np.float64], np.zeros(3), units="m", precision=7,
                getter=lambda: self._pose_part("translation"))
            self.rotvec, _ = soft_signal_r_and_setter(
                Array1D[np.float64], np.zeros(3), units="rad", precision=8,
                getter=lambda: self._pose_part("rotvec"))
        super().__init__(name=name)

    async def _pose_part(self, part: str) -> Arr:
        robot = self._session.instrument("robot")
        pose = await self._session.call(robot.current_pose)
        return np.asarray(getattr(pose, part), dtype=np.float64)

    @AsyncStatus.wrap
    async def set(self, value: Pose | FlangeTarget) -> None:
        """Move the flange (:func:`~sequences.phases.common.move_robot`)."""
        from sequences.phases.common import move_robot

        target = FlangeTarget.of(value)
        self._setpoint = target
        await self._session.move(move_robot, self._session.ctx, target.rotation,
                                 target.translation, correction=target.correction,
                                 home_turns=target.home_turns)

    async def locate(self) -> Location[Any]:
        robot = self._session.instrument("robot")
        return {"setpoint": self._setpoint, "readback": await self._session.call(
            robot.current_pose)}

    async def stop(self, success: bool = True) -> None:
        await self._session.stop_motion("robot")


# --- detectors --------------------------------------------------------------------------------


class RadiometerDevice(StandardReadable, Triggerable):
    """The radiometer as a detector: ``trigger()`` takes ``samples`` readings (the acquire
    phase's read: checkpoint, driver, mean and standard error of the mean); ``current`` (A),
    ``current_sem`` (A), ``readings`` and ``bench_time`` (s, the bench clock) are that reading.
    What it reads is the scattered or the reference signal, as the stage points the detector.
    Configuration: ``samples``, ``nplc``, ``range_a`` (0 = auto), applied on ``stage()``, which
    also zero-corrects (the acquire phase's set-up)."""

    def __init__(self, session: BenchSession, name: str = "", *, samples: int = 10,
                 nplc: float = 1.0, range_a: float = 0.0) -> None:
        self._session = session
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            self.current, self._set_current = soft_signal_r_and_setter(
                float, math.nan, units="A", precision=15)
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            self.current_sem, self._set_sem = soft_signal_r_and_setter(
                float, math.nan, units="A", precision=15)
            self.readings, self._set_readings = soft_signal_r_and_setter(int, 0)
            self.bench_time, self._set_time = soft_signal_r_and_setter(float, math.nan,
                                                                       units="s")
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.samples = soft_signal_rw(int, int(samples))
            self.nplc = soft_signal_rw(float, float(nplc))
            self.range_a = soft_signal_rw(float, float(range_a), units="A")
        super().__init__(name=name)

    @AsyncStatus.wrap
    async def stage(self) -> None:
        await super().stage()
        radiometer = self._session.instrument("radiometer")
        range_a = await self.range_a.get_value()
        nplc = await self.nplc.get_value()
        await self._session.call(radiometer.configure, range_a=range_a or None, nplc=nplc)
        await self._session.call(radiometer.zero_correct)

    @AsyncStatus.wrap
    async def trigger(self) -> None:
        from sequences.phases.acquire import read_radiometer

        samples = await self.samples.get_value()
        mean, sem, n, t = await self._session.call(read_radiometer, self._session.ctx, samples)
        self._set_current(mean)
        self._set_sem(sem)
        self._set_readings(n)
        self._set_time(t)


class TrackerDevice(StandardReadable, Triggerable):
    """The laser tracker as a readable of SMR positions: ``trigger()`` measures ``targets``
    (default: the sample frame S3's SMRs) ``samples`` times each and averages
    (:func:`~sequences.phases.common.measure_smrs`), aimed where the robot's reported pose
    puts them (the run's characterisation, else the nominal one). One signal per SMR, its
    averaged tracker-frame coordinates (m), and ``sigma`` the per-coordinate 1σ of one shot.
    ``near``: another aim, ``() -> (N, 3)`` tracker-frame metres for ``targets``."""

    def __init__(self, session: BenchSession, name: str = "", *,
                 targets: Sequence[str] | None = None, samples: int = 1,
                 near: Callable[[], Arr] | None = None) -> None:
        self._session = session
        geometry = getattr(session.bench, "geometry", None)
        if targets is None:
            if geometry is None:
                raise ConfigurationError("the tracker device needs targets or the bench "
                                         "geometry's S3 layout", field="geometry")
            targets = geometry.layouts["S3"].names
        self._targets = tuple(str(t) for t in targets)
        self._near = near
        self._setters: dict[str, Callable[[Any], None]] = {}
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            for target in self._targets:
                signal, setter = soft_signal_r_and_setter(
                    Array1D[np.float64], np.full(3, np.nan), units="m", precision=7)
                setattr(self, _attr(target), signal)
                self._setters[target] = setter
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            self.sigma, self._set_sigma = soft_signal_r_and_setter(float, math.nan, units="m")
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.samples = soft_signal_rw(int, int(samples))
        super().__init__(name=name)

    @property
    def targets(self) -> tuple[str, ...]:
        return self._targets

    def _aim(self) -> Arr:
        """Where the targets are expected (tracker frame, m): the S3 SMRs placed by the robot's
        reported flange pose."""
        if self._near is not None:
            return np.asarray(self._near(), float).reshape(len(self._targets), 3)
        from bsdf_instrument.dryrun import nominal_characterisation
        from bsdf_instrument.frames import Frame

        ctx = self._session.ctx
        geometry = ctx.bench.geometry
        char = ctx.characterisation or nominal_characterisation(geometry)
        pose = ctx.instrument("robot").current_pose()
        flange = Frame(pose.rotation, pose.translation, "S2", "S1")
        s3 = char.s0_in_tracker.compose(char.s1_in_s0.compose(flange).compose(char.tool))
        layout = geometry.layouts["S3"]
        coords = dict(zip(layout.names, np.asarray(layout.coords, float), strict=True))
        missing = [t for t in self._targets if t not in coords]
        if missing:
            raise ConfigurationError(f"no aim for {missing}: the default aims at the S3 "
                                     "SMRs only; give near=", field="tracker.targets",
                                     value=missing)
        return np.asarray(s3.to_parent(np.array([coords[t] for t in self._targets])), float)

    def _measure(self, samples: int) -> Any:
        from sequences.phases.common import measure_smrs

        return measure_smrs(self._session.ctx, self._targets, self._aim(), samples)

    @AsyncStatus.wrap
    async def trigger(self) -> None:
        samples = await self.samples.get_value()
        m = await self._session.call(self._measure, samples)
        for target, xyz in zip(self._targets, m.points, strict=True):
            self._setters[target](np.asarray(xyz, dtype=np.float64))
        self._set_sigma(float(m.sigma_m))


def _attr(target: str) -> str:
    """An attribute (and data key) name for an SMR name: ``S3-1`` → ``S3_1``."""
    name = "".join(c if c.isalnum() else "_" for c in target)
    return name if name and not name[0].isdigit() else f"smr_{name}"


#: the values a :class:`BsdfPointDevice` holds: (name, units)
POINT_KEYS: tuple[tuple[str, str | None], ...] = (
    ("bsdf", "1/sr"), ("bsdf_std", "1/sr"), ("theta_i", "deg"), ("phi_i", "deg"),
    ("theta_s", "deg"), ("phi_s", "deg"), ("beta", "deg"), ("s_scat", "A"),
    ("s_scat_std", "A"), ("s_src", "A"), ("s_src_std", "A"), ("s_dark", "A"),
    ("orientation_error", "rad"), ("true_bsdf", "1/sr"))


class BsdfPointDevice(StandardReadable):
    """The last BSDF point a plan computed (eq. 1 with its 1σ, the field, the signals), as a
    readable for the plan's ``bsdf`` stream; ``true_bsdf`` is the twin's truth (NaN on a real
    bench)."""

    def __init__(self, name: str = "") -> None:
        self._setters: dict[str, Callable[[float], None]] = {}
        with self.add_children_as_readables(Format.HINTED_UNCACHED_SIGNAL):
            for key, units in POINT_KEYS[:2]:
                self._add(key, units)
        with self.add_children_as_readables(Format.UNCACHED_SIGNAL):
            for key, units in POINT_KEYS[2:]:
                self._add(key, units)
        super().__init__(name=name)

    def _add(self, key: str, units: str | None) -> None:
        signal, setter = soft_signal_r_and_setter(float, math.nan, units=units)
        setattr(self, key, signal)
        self._setters[key] = setter

    def update(self, values: Mapping[str, float | None]) -> None:
        """Set every value (a missing or None one is NaN)."""
        for key, _ in POINT_KEYS:
            v = values.get(key)
            self._setters[key](math.nan if v is None else float(v))


@dataclass(frozen=True)
class BenchDevices:
    """The four devices of one session, named ``tracker``, ``robot``, ``stage``, ``radiometer``
    (only the roles the bench has), and ``bsdf``, the point the BSDF plans compute."""

    session: BenchSession
    stage: StageDevice | None
    robot: RobotDevice | None
    radiometer: RadiometerDevice | None
    tracker: TrackerDevice | None
    bsdf: BsdfPointDevice

    def all(self) -> list[StandardReadable]:
        """Every device there is, in role order, then ``bsdf``."""
        found = [self.tracker, self.robot, self.stage, self.radiometer, self.bsdf]
        return [d for d in found if d is not None]

    async def connect(self, *, mock: bool = False) -> None:
        """Connect every device (on the RunEngine's loop: ``call_in_bluesky_event_loop``)."""
        await asyncio.gather(*(d.connect(mock=mock) for d in self.all()))


def make_devices(session: BenchSession, *, prefix: str = "") -> BenchDevices:
    """A device per role of the session's bench, named ``prefix + role`` (not connected: call
    ``await device.connect()`` on the RunEngine's loop, or use ``init_devices``)."""
    roles = session.instruments

    def named(cls: Any, role: str) -> Any:
        return cls(session, name=f"{prefix}{role}") if role in roles else None

    return BenchDevices(session, named(StageDevice, "stage"), named(RobotDevice, "robot"),
                        named(RadiometerDevice, "radiometer"), named(TrackerDevice, "tracker"),
                        BsdfPointDevice(name=f"{prefix}bsdf"))
