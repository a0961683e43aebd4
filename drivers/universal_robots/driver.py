"""``ur``: Universal Robots e-Series (and CB3 >= 3.10) over Dashboard, URScript and RTDE.

Three connections to one controller:

- Dashboard (the bench-file address, ``TCPIP0::<host>::29999::SOCKET``): identify, power on,
  brake release, protective-stop recovery.
- URScript on the secondary interface (``script_port``, default dashboard port + 3 = 30002):
  ``movel``/``stopl``, ``movej(get_inverse_kin(...))``/``stopj`` and the IK secondary program,
  each on a connection of its own that is closed after the write (the port streams RobotState
  packets that nobody reads here).
- RTDE (``rtde_port``, default dashboard port + 5 = 30004, binary): the pose, joints
  (``actual_q``), robot mode, safety mode, runtime state and (e-Series >= 5.3) the IK answer's
  output registers, read as fresh snapshots (start → one data package → pause).

``move_to`` sends ``movel`` and polls RTDE ``actual_TCP_pose`` until it has been within
``position_tolerance`` (m) and ``angle_tolerance`` (rad) of the target for ``settle_samples``
consecutive polls; a safety mode other than NORMAL/REDUCED raises
:class:`~drivers.errors.ProtectiveStop` naming the mode, and ``timeout`` raises
:class:`~drivers.errors.MotionTimeout` after a ``stopl``. Poses cross the wire as a rotation
vector through :mod:`scipy.spatial.transform` (``Pose.rotvec`` / ``Pose.from_rotvec``).

``move_joint`` sends ``movej(get_inverse_kin(p[...], qnear=[...]), a, v)`` and settles like
``move_to`` (its timeout sends ``stopj``). ``inverse_kinematics`` sends a secondary program
(:func:`~drivers.universal_robots.urscript.format_ik_program`) and reads its answer back from
RTDE output registers (:class:`~drivers.universal_robots.urscript.IKRegisters`) until the
request's sequence number shows; controllers before e-Series 5.10 are not asked
(NotImplementedError). See ``docs/drivers_ur.md``.
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import (
    BenchError,
    ConfigurationError,
    InstrumentFault,
    InstrumentTimeout,
    LimitViolation,
    MotionError,
    MotionTimeout,
    ProtectiveStop,
    ProtocolError,
    TransportError,
)
from drivers.interfaces import Identity, InstrumentStatus, Pose, RobotController
from drivers.registry import DriverFactoryMixin
from drivers.transport import VisaTransport
from drivers.universal_robots.dashboard import (
    MOVABLE_SAFETY_MODES,
    DashboardClient,
    RobotMode,
    robot_mode_name,
    safety_mode_name,
)
from drivers.universal_robots.rtde import RTDEClient, RuntimeState, check_finite, served
from drivers.universal_robots.urscript import (
    IK_HAS_SOLUTION_SINCE,
    IK_PROGRAM_NAME,
    IKRegisters,
    format_ik_program,
    format_movej_ik,
    format_movel,
    format_stopj,
    format_stopl,
)

SCRIPT_PORT_OFFSET = 3  # 29999 -> 30002
RTDE_PORT_OFFSET = 5  # 29999 -> 30004
RECIPE: tuple[str, ...] = (
    "timestamp",
    "actual_TCP_pose",
    "target_TCP_pose",
    "actual_TCP_speed",
    "actual_q",
    "robot_mode",
    "safety_mode",
    "runtime_state",
)
_T = TypeVar("_T")
_ADDRESS = re.compile(r"^TCPIP(?P<board>\d*)::(?P<host>[^:]+)::(?P<port>\d+)::SOCKET$", re.I)


@dataclass(frozen=True, eq=False)
class RobotState:
    """One RTDE snapshot: poses as (x, y, z, rx, ry, rz) in m and rad."""

    timestamp: float
    actual: NDArray[np.float64]
    target: NDArray[np.float64]
    speed: NDArray[np.float64]
    robot_mode: int
    safety_mode: int
    runtime_state: int
    #: ``actual_q``: joint positions (rad)
    joints: NDArray[np.float64] | None = None
    #: the other outputs of the recipe (the IK answer's registers), by RTDE name
    extra: Mapping[str, Any] | None = None

    @property
    def pose(self) -> Pose:
        return Pose.from_rotvec(self.actual[3:], self.actual[:3])


def parse_address(address: str) -> tuple[str, str, int]:
    """(board, host, port) of ``TCPIP[n]::host::port::SOCKET``."""
    m = _ADDRESS.match(address.strip())
    if not m:
        raise ConfigurationError(
            f"UR address {address!r} is not 'TCPIP0::<host>::29999::SOCKET'",
            field="address", value=address,
            hint="give the Dashboard server's VISA SOCKET resource",
        )
    return m.group("board"), m.group("host"), int(m.group("port"))


def _positive(value: float, what: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ConfigurationError(f"UR option {what} must be positive, got {value}", field=what,
                                 value=value)
    return value


class URRobot(DriverFactoryMixin, RobotController):
    """A UR e-Series arm (see module docstring). Options are the keyword arguments."""

    def __init__(
        self,
        name: str,
        address: str,
        *,
        script_port: int | None = None,
        rtde_port: int | None = None,
        speed: float = 0.25,
        acceleration: float = 1.2,
        stop_acceleration: float = 2.0,
        position_tolerance: float = 1e-4,
        angle_tolerance: float = 2e-4,
        settle_samples: int = 2,
        move_timeout: float = 60.0,
        power_on_timeout: float = 60.0,
        reset_timeout: float = 5.0,
        poll_interval: float = 0.02,
        timeout_s: float = 2.0,
        rtde_frequency: float = 125.0,
        joint_speed: float = 1.05,
        joint_acceleration: float = 1.4,
        joint_stop_acceleration: float = 3.0,
        ik_timeout: float = 2.0,
        ik_registers: Mapping[str, int] | IKRegisters | None = None,
        expect_banner: bool = True,
        visa_library: str = "@py",
        clock: Clock = SYSTEM_CLOCK,
        rm: Any = None,
        transports: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(name, address)
        board, host, port = parse_address(address)
        sport = script_port or port + SCRIPT_PORT_OFFSET
        rport = rtde_port or port + RTDE_PORT_OFFSET
        self.script_address = f"TCPIP{board}::{host}::{sport}::SOCKET"
        self.rtde_address = f"TCPIP{board}::{host}::{rport}::SOCKET"
        self.speed = _positive(speed, "speed")
        self.acceleration = _positive(acceleration, "acceleration")
        self.stop_acceleration = _positive(stop_acceleration, "stop_acceleration")
        self.position_tolerance = _positive(position_tolerance, "position_tolerance")
        self.angle_tolerance = _positive(angle_tolerance, "angle_tolerance")
        self.settle_samples = max(1, int(settle_samples))
        self.move_timeout = _positive(move_timeout, "move_timeout")
        self.power_on_timeout = _positive(power_on_timeout, "power_on_timeout")
        self.reset_timeout = _positive(reset_timeout, "reset_timeout")
        self.poll_interval = _positive(poll_interval, "poll_interval")
        self.rtde_frequency = _positive(rtde_frequency, "rtde_frequency")
        self.joint_speed = _positive(joint_speed, "joint_speed")
        self.joint_acceleration = _positive(joint_acceleration, "joint_acceleration")
        self.joint_stop_acceleration = _positive(joint_stop_acceleration,
                                                 "joint_stop_acceleration")
        self.ik_timeout = _positive(ik_timeout, "ik_timeout")
        try:
            self.ik_registers = ik_registers if isinstance(ik_registers, IKRegisters) else (
                IKRegisters(**dict(ik_registers or {})))
        except (TypeError, ValueError) as exc:
            raise ConfigurationError(f"UR option ik_registers {ik_registers!r}: {exc}",
                                     field="ik_registers", value=ik_registers) from exc
        self.expect_banner = bool(expect_banner)
        self.clock = clock
        given = dict(transports or {})

        def link(kind: str, addr: str, **kw: Any) -> Any:
            if kind in given:
                return given[kind]
            return VisaTransport(f"{name}.{kind}", addr, rm=rm, visa_library=visa_library,
                                 timeout_s=timeout_s, **kw)

        self.dashboard_link = link("dashboard", address)
        self.script_link = link("script", self.script_address)
        self.rtde_link = link("rtde", self.rtde_address, read_termination=None,
                              write_termination="")
        self.dashboard = DashboardClient(self.dashboard_link, name=name, address=address)
        self.rtde = RTDEClient(self.rtde_link, name=name, address=self.rtde_address,
                               timeout_s=timeout_s)
        # a link reopened after a failed exchange (transport resynchronisation) is set up again
        if isinstance(self.dashboard_link, VisaTransport) and self.expect_banner:
            self.dashboard_link.after_reopen = self.dashboard.read_banner
        if isinstance(self.rtde_link, VisaTransport):
            self.rtde_link.after_reopen = self._setup_rtde
        self.controller_version: tuple[int, int, int, int] | None = None
        self.recipe: tuple[str, ...] = RECIPE

    # -- lifecycle --------------------------------------------------------------------------
    def _connect(self) -> None:
        try:
            self.dashboard_link.open()
            if self.expect_banner:
                self.dashboard.read_banner()
            self.script_link.open()  # reachable? (each script then has its own connection)
            self.script_link.close()
            self.rtde_link.open()
            self._setup_rtde()
        except BaseException:
            self._close()
            raise

    def _setup_rtde(self) -> None:
        """Negotiate the protocol and set up the output recipe (per connection)."""
        self.rtde.negotiate()
        self.controller_version = self.rtde.controller_version()
        self.recipe = RECIPE + (self.ik_registers.names if self._ik_supported() is None else ())
        self.rtde.setup_outputs(self.recipe, self.rtde_frequency)

    def _ik_supported(self) -> str | None:
        """None if the controller can be asked for its IK, else why not."""
        version = self.controller_version
        if version is None:
            return "the controller version is not known yet (not connected)"
        if tuple(version[: len(IK_HAS_SOLUTION_SINCE)]) < IK_HAS_SOLUTION_SINCE:
            need = ".".join(str(v) for v in IK_HAS_SOLUTION_SINCE)
            return (f"controller software {'.'.join(str(v) for v in version[:3])} is older than "
                    f"e-Series {need} (get_inverse_kin_has_solution)")
        missing = [n for n in self.ik_registers.names if not served(n, version)]
        if missing:
            return f"the controller has no RTDE outputs {missing}"
        return None

    def _close(self) -> None:
        for link in (self.rtde_link, self.script_link, self.dashboard_link):
            with contextlib.suppress(Exception):
                link.close()

    def identify(self) -> Identity:
        with self.lock:
            version = self.dashboard.polyscope_version()
            serial = self.dashboard.serial_number()
        model = "e-Series" if int(version.split(".")[0]) >= 5 else "CB3"
        return Identity("Universal Robots", model, serial, version)

    def status(self) -> InstrumentStatus:
        state = self.state()
        fault = self._fault_name(state)
        return InstrumentStatus(
            ok=fault is None and state.robot_mode == RobotMode.RUNNING,
            state=robot_mode_name(state.robot_mode),
            detail={
                "safety_mode": safety_mode_name(state.safety_mode),
                "runtime_state": state.runtime_state,
                "pose": state.actual.tolist(),
                "joints": None if state.joints is None else state.joints.tolist(),
            },
        )

    # -- state ------------------------------------------------------------------------------
    def state(self) -> RobotState:
        """A fresh RTDE snapshot."""
        with self.lock:
            values = self.rtde.snapshot()
        check_finite(values, name=self.name, address=self.rtde_address)
        return RobotState(
            timestamp=float(values["timestamp"]),
            actual=np.asarray(values["actual_TCP_pose"], float),
            target=np.asarray(values["target_TCP_pose"], float),
            speed=np.asarray(values["actual_TCP_speed"], float),
            robot_mode=int(values["robot_mode"]),
            safety_mode=int(values["safety_mode"]),
            runtime_state=int(values["runtime_state"]),
            joints=(np.asarray(values["actual_q"], float) if "actual_q" in values else None),
            extra={k: v for k, v in values.items() if k not in RECIPE},
        )

    def joints(self) -> NDArray[np.float64] | None:
        """The actual joint positions (RTDE ``actual_q``, rad)."""
        return self.state().joints

    def current_pose(self) -> Pose:
        return self._pose_of(self.state().actual)

    def is_moving(self) -> bool:
        state = self.state()
        return bool(
            state.runtime_state == RuntimeState.PLAYING
            or float(np.linalg.norm(state.speed[:3])) > 0.1 * self.position_tolerance
        )

    def _pose_of(self, pose6: NDArray[np.float64]) -> Pose:
        try:
            return Pose.from_rotvec(pose6[3:], pose6[:3])
        except ValueError as exc:
            raise ProtocolError(f"RTDE pose {pose6.tolist()} is not a pose: {exc}",
                                instrument=self.name, address=self.rtde_address) from exc

    @staticmethod
    def _fault_name(state: RobotState) -> str | None:
        if state.safety_mode in MOVABLE_SAFETY_MODES:
            return None
        return safety_mode_name(state.safety_mode)

    def fault(self) -> str | None:
        return self._fault_name(self.state())

    def _check_safety(self, state: RobotState, doing: str) -> None:
        fault = self._fault_name(state)
        if fault is not None:
            raise ProtectiveStop(
                f"{doing}: safety mode {fault} at pose {np.round(state.actual, 6).tolist()}",
                instrument=self.name, address=self.address,
                hint="make the cell safe, then reset_fault() (emergency stops: release the "
                     "button and power on again)",
            )

    # -- power ------------------------------------------------------------------------------
    def power_on(self) -> None:
        with self.lock:
            if self.dashboard.is_in_remote_control() is False:
                raise InstrumentFault(
                    "the robot is in local control: the URScript this driver sends to port "
                    "30002 would be ignored without notice",
                    code="local control", instrument=self.name, address=self.address,
                    hint="switch the teach pendant to Remote Control, then power on again",
                )
            mode = self.dashboard.robot_mode()
            if mode == RobotMode.RUNNING:
                return
            if mode not in (RobotMode.IDLE, RobotMode.POWER_ON):
                self.dashboard.power_on()
                mode = self._wait_mode({RobotMode.IDLE, RobotMode.RUNNING}, "power on")
            if mode != RobotMode.RUNNING:
                self.dashboard.brake_release()
                self._wait_mode({RobotMode.RUNNING}, "brake release")

    def _wait_mode(self, wanted: set[RobotMode], doing: str) -> RobotMode:
        def timed_out(mode: RobotMode) -> BenchError:
            return MotionTimeout(
                f"after {doing!r} the robot mode is still {mode.name} after "
                f"{self.power_on_timeout:g} s (wanted {sorted(m.name for m in wanted)})",
                instrument=self.name, address=self.address,
                hint="check the teach pendant for popups and that the robot is in remote mode",
            )
        return self._poll(self.dashboard.robot_mode, lambda mode: mode in wanted,
                          self.power_on_timeout, timed_out)

    def _poll(self, read: Callable[[], _T], ok: Callable[[_T], bool], limit: float,
              timed_out: Callable[[_T], BenchError]) -> _T:
        """``read()`` every ``poll_interval`` until ``ok`` of its value, or raise ``timed_out``
        of the last value after ``limit`` s (on the driver's clock)."""
        deadline = self.clock.monotonic() + limit
        while True:
            value = read()
            if ok(value):
                return value
            if self.clock.monotonic() >= deadline:
                raise timed_out(value)
            self.clock.sleep(self.poll_interval)

    # -- motion -----------------------------------------------------------------------------
    def move_to(
        self,
        pose: Pose,
        *,
        speed: float | None = None,
        acceleration: float | None = None,
        timeout: float | None = None,
    ) -> Pose:
        self.start_move(pose, speed=speed, acceleration=acceleration, timeout=timeout)
        return self.wait_move()

    #: ``movel``/``movej`` run on the controller after the script is sent: the driver returns
    #: at once and :meth:`wait_move` polls the RTDE pose until it settles
    concurrent_moves = True

    def start_move(self, pose: Pose, *, near: ArrayLike | None = None,
                   speed: float | None = None, acceleration: float | None = None,
                   timeout: float | None = None) -> None:
        """Send the move (``movel``, or with ``near`` ``movej`` to the IK nearest it) and return
        while the arm moves; :meth:`wait_move` settles it (timeout from now)."""
        if near is not None:
            q_near = self._near(near)
            v = self._motion_value(speed, self.joint_speed, "speed")
            a = self._motion_value(acceleration, self.joint_acceleration, "acceleration")
        else:
            v = self._motion_value(speed, self.speed, "speed")
            a = self._motion_value(acceleration, self.acceleration, "acceleration")
        limit = self._motion_value(timeout, self.move_timeout, "timeout")
        target6 = np.concatenate([pose.translation, pose.rotvec])
        with self.lock:
            self._ready_to_move()
            if near is None:
                self._send_script(format_movel(target6, a=a, v=v))
                self._pending_move = (pose, self.clock.monotonic() + limit, limit, None, None)
            else:
                self._send_script(format_movej_ik(target6, q_near, a=a, v=v))
                self._pending_move = (pose, self.clock.monotonic() + limit, limit,
                                      self._stop_joints, lambda st: self._on_turn_of(st, q_near))

    def wait_move(self) -> Pose:
        """Poll until the started move has settled on its pose (:meth:`_settle`); a protective
        stop raises, a timeout stops the arm and raises MotionTimeout."""
        pending = getattr(self, "_pending_move", None)
        if pending is None:
            raise MotionError("wait_move without a started move", instrument=self.name,
                              address=self.address)
        pose, deadline, limit, stop, accept = pending
        try:
            with self.lock:
                settled = self._settle(pose, limit, stop, accept, deadline=deadline)
        except (TransportError, ProtocolError):
            raise  # the move is still started: a retry after a reconnect polls it again
        except BaseException:
            self._pending_move = None
            raise
        self._pending_move = None
        return settled

    def _ready_to_move(self) -> None:
        """Raise unless the safety mode lets the arm move and the robot mode is RUNNING."""
        state = self.state()
        self._check_safety(state, "cannot move")
        if state.robot_mode != RobotMode.RUNNING:
            raise MotionError(
                f"cannot move: robot mode is {robot_mode_name(state.robot_mode)}",
                instrument=self.name, address=self.address, hint="call power_on() first",
            )

    def _near(self, near: ArrayLike) -> NDArray[np.float64]:
        try:
            q = np.asarray(near, float).reshape(6)
        except (TypeError, ValueError):
            q = None
        if q is None or not np.all(np.isfinite(q)):
            raise LimitViolation(f"near must be 6 finite joint angles (rad), got {near!r}",
                                 instrument=self.name, address=self.address)
        return q

    def move_joint(
        self,
        pose: Pose,
        *,
        near: ArrayLike,
        speed: float | None = None,
        acceleration: float | None = None,
        timeout: float | None = None,
    ) -> Pose:
        """``movej(get_inverse_kin(pose, qnear=near), a, v)``; settles on ``pose`` like
        :meth:`move_to` (``speed`` rad/s, ``acceleration`` rad/s² of the leading joint,
        defaults ``joint_speed``/``joint_acceleration``); a timeout sends ``stopj``."""
        q_near = self._near(near)  # None is no joint move: refused like any bad near
        self.start_move(pose, near=q_near, speed=speed, acceleration=acceleration,
                        timeout=timeout)
        return self.wait_move()

    @staticmethod
    def _on_turn_of(state: RobotState, near: NDArray[np.float64]) -> bool:
        """Every joint within π of ``near``: the arm is on the turns the move asked for (at the
        start of an unwinding the pose is already the target's, the joints a turn away)."""
        q = state.joints
        return q is not None and bool(np.all(np.abs(q - near) <= math.pi))

    def _stop_joints(self) -> None:
        self._send_script(format_stopj(self.joint_stop_acceleration))

    def inverse_kinematics(self, pose: Pose, near: ArrayLike) -> NDArray[np.float64] | None:
        """The controller's ``get_inverse_kin`` of ``pose`` nearest ``near``, None when
        ``get_inverse_kin_has_solution`` says there is none. Asked with a secondary program
        whose answer comes back in RTDE output registers; NotImplementedError on a controller
        that cannot be asked (before e-Series 5.10, CB3), InstrumentTimeout if no answer with
        this request's sequence number shows within ``ik_timeout`` s."""
        q_near = self._near(near)
        reason = self._ik_supported()
        if reason is not None:
            raise NotImplementedError(f"{self.name}: cannot ask the controller's IK: {reason}")
        target6 = np.concatenate([pose.translation, pose.rotvec])
        regs = self.ik_registers
        with self.lock:
            last = self._ik_answer(self.state())
            sequence = last[0] % (2**31 - 1) + 1 if last[0] > 0 else 1
            self._send_script(format_ik_program(target6, q_near, sequence, regs))

            def timed_out(answer: tuple[int, int, NDArray[np.float64]]) -> BenchError:
                return InstrumentTimeout(
                    f"no answer to IK request {sequence} within {self.ik_timeout:g} s "
                    f"({regs.sequence_name} is {answer[0]})",
                    instrument=self.name, address=self.address,
                    hint="check the controller log for an error in the secondary program "
                         f"{IK_PROGRAM_NAME}, that the pendant is in Remote Control, and that no "
                         f"other client writes output registers {regs.names}")

            _, flag, q = self._poll(lambda: self._ik_answer(self.state()),
                                      lambda answer: answer[0] == sequence, self.ik_timeout,
                                      timed_out)
        if flag == 0:
            return None
        if flag != 1:
            raise ProtocolError(f"IK answer {sequence}: flag {regs.flag_name} is {flag}, "
                                "expected 0 or 1", instrument=self.name,
                                address=self.rtde_address)
        return q

    def _ik_answer(self, state: RobotState) -> tuple[int, int, NDArray[np.float64]]:
        """(sequence, flag, joints) in the IK registers of a snapshot."""
        extra = state.extra or {}
        regs = self.ik_registers
        try:
            return (int(extra[regs.sequence_name]), int(extra[regs.flag_name]),
                    np.array([float(extra[n]) for n in regs.double_names]))
        except KeyError as exc:
            raise ProtocolError(f"RTDE recipe lacks the IK register {exc}", instrument=self.name,
                                address=self.rtde_address) from exc

    def _motion_value(self, value: float | None, default: float, what: str) -> float:
        v = default if value is None else float(value)
        if not (math.isfinite(v) and v > 0):
            raise LimitViolation(f"move {what} must be positive and finite, got {value}",
                                 instrument=self.name, address=self.address)
        return v

    def _settle(self, target: Pose, limit: float, stop: Callable[[], None] | None = None,
                accept: Callable[[RobotState], bool] | None = None, *,
                deadline: float | None = None) -> Pose:
        """Poll until the pose has been within the tolerances (and ``accept`` of the state
        true) for ``settle_samples`` polls; on timeout (``limit`` s from now, or at
        ``deadline`` on the driver's clock) ``stop`` (default :meth:`stop`) and raise
        MotionTimeout."""
        if deadline is None:
            deadline = self.clock.monotonic() + limit
        inside = 0
        while True:
            state = self.state()
            self._check_safety(state, "move interrupted")
            actual = self._pose_of(state.actual)
            dpos, dang = actual.distance_to(target)
            if (dpos <= self.position_tolerance and dang <= self.angle_tolerance
                    and (accept is None or accept(state))):
                inside += 1
                if inside >= self.settle_samples:
                    return actual
            else:
                inside = 0
            if self.clock.monotonic() >= deadline:
                with contextlib.suppress(BenchError):
                    (stop or self.stop)()
                joints = "" if accept is None or state.joints is None else (
                    f" (joints {np.degrees(state.joints).round(2).tolist()} deg)")
                raise MotionTimeout(
                    f"pose not settled within {limit:g} s: {dpos * 1e3:.3f} mm and "
                    f"{math.degrees(dang) * 3600:.1f} arcsec from the target{joints}",
                    instrument=self.name, address=self.address,
                    hint="raise the timeout or the tolerances, or check the robot's speed slider "
                         "and that the teach pendant is in Remote Control",
                )
            self.clock.sleep(self.poll_interval)

    def stop(self) -> None:
        with self.lock:
            self._send_script(format_stopl(self.stop_acceleration))

    def _send_script(self, statement: str) -> None:
        """Send one URScript statement on a connection of its own, closed right after.

        The secondary interface streams a version message and RobotState packets (10 Hz) to
        every client; a link held open and never read would fill its receive buffer until the
        controller drops or stalls it. The controller runs what it received after the close.
        """
        try:
            self.script_link.open()
            self.script_link.write(statement)
        finally:
            with contextlib.suppress(Exception):
                self.script_link.close()

    def reset_fault(self) -> None:
        with self.lock:
            if self.fault() is None:
                return
            self.dashboard.unlock_protective_stop()
            with contextlib.suppress(InstrumentFault):
                self.dashboard.close_safety_popup()
            self._wait_until(lambda s: self._fault_name(s) is None, self.reset_timeout,
                             "unlock protective stop")

    def _wait_until(self, ok: Callable[[RobotState], bool], limit: float, doing: str) -> None:
        def timed_out(state: RobotState) -> BenchError:
            return ProtectiveStop(
                f"after {doing!r} the safety mode is still "
                f"{safety_mode_name(state.safety_mode)}",
                instrument=self.name, address=self.address,
                hint="an emergency stop needs the button released and power_on()",
            )
        self._poll(self.state, ok, limit, timed_out)
