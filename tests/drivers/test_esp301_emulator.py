"""ESP301 driver against its emulator over real sockets (pyvisa-py) and its pyvisa-sim file."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import pyvisa

from drivers.clock import SYSTEM_CLOCK, ManualClock
from drivers.conformance.stage import StageConformance
from drivers.errors import (
    InstrumentFault,
    InstrumentTimeout,
    MotionError,
    ProtocolError,
    TransportError,
)
from drivers.esp301 import ESP301Stage
from sim.emulators.base import LineServer
from sim.emulators.esp301 import Esp301Emulator, StageModel, TrapezoidStage, make_stage_emulator
from sim.instruments import copy_to


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def emulator(clock: ManualClock) -> Iterator[Esp301Emulator]:
    with make_stage_emulator(port=0, clock=clock) as emu:
        yield emu  # type: ignore[misc]


@pytest.fixture
def stage(emulator: Esp301Emulator, clock: ManualClock) -> Iterator[ESP301Stage]:
    drv = ESP301Stage("stage", emulator.visa_address, clock=clock, timeout_s=0.5)
    drv.connect()
    yield drv
    drv.close()


class TestESP301OnEmulator(StageConformance):
    @pytest.fixture
    def instrument(self, stage: ESP301Stage, emulator: Esp301Emulator) -> ESP301Stage:
        self._emulator = emulator
        return stage

    def inject_fault(self, kind: str) -> bool:
        if kind not in ("following_error", "limit"):
            return False
        self._emulator.faults.arm(kind)
        return True


class TestESP301OnPyvisaSim(StageConformance):
    """The packaged YAML (instant moves), a fresh copy per test so no state leaks."""

    @pytest.fixture(params=["ASRL1::INSTR", "TCPIP0::127.0.0.1::5001::SOCKET"])
    def instrument(self, request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[ESP301Stage]:
        rm = pyvisa.ResourceManager(f"{copy_to('esp301', tmp_path)}@sim")
        drv = ESP301Stage("stage", request.param, rm=rm, clock=ManualClock(), timeout_s=0.3)
        drv.connect()
        yield drv
        drv.close()
        rm.close()


def test_default_model_satisfies_the_protocol() -> None:
    assert isinstance(TrapezoidStage(), StageModel)


def test_exact_bytes_on_the_wire(stage: ESP301Stage, emulator: Esp301Emulator) -> None:
    stage.home()
    emulator.rx_log.clear()
    stage.move_to(0.5)
    wire = b"".join(emulator.rx_log)
    assert wire.startswith(b"1PA28.6479\rTB?\r1MD?\r")
    assert wire.endswith(b"1MD?\rTB?\r1TP?\r")


def test_motion_takes_the_trapezoid_time(stage: ESP301Stage, clock: ManualClock) -> None:
    stage.home()
    t0 = clock.monotonic()
    assert stage.move_to(math.pi / 2, wait=False) == math.pi / 2
    assert stage.is_moving()
    clock.advance(1.0)  # 0.25 s ramp (2.5 deg) + 0.75 s at 20 deg/s
    assert math.degrees(stage.position()) == pytest.approx(17.5, abs=1e-4)
    assert stage.is_moving()
    pos = stage.wait()
    # 90 deg at VA 20 deg/s, AC 80 deg/s^2: two 0.25 s ramps + 4.25 s cruise = 4.75 s
    elapsed = clock.monotonic() - t0
    assert 4.75 <= elapsed <= 4.75 + 2 * stage.poll_interval_s
    assert pos == pytest.approx(math.pi / 2, abs=1e-6)


def test_not_homed_moves_from_the_power_on_zero(stage: ESP301Stage) -> None:
    # the controller has no homing error for PA (manual); our sequencer homes first anyway
    assert stage.move_to(0.1) == pytest.approx(0.1, abs=1e-6)


def test_following_error_leaves_motor_off(stage: ESP301Stage, emulator: Esp301Emulator) -> None:
    stage.home()
    emulator.faults.arm("following_error", at=0.5)
    with pytest.raises(MotionError) as info:
        stage.move_to(1.0)
    assert getattr(info.value, "code", None) == 103
    # stopped at half the move's duration: half the distance (the trapezoid is symmetric)
    assert stage.position() == pytest.approx(0.5, abs=1e-6)
    with pytest.raises(InstrumentFault) as again:
        stage.move_to(1.0)
    assert again.value.code == 113


def _session(port: int) -> Any:
    sock = socket.create_connection(("127.0.0.1", port), timeout=2)
    buf = bytearray()

    def ask(text: bytes) -> bytes:
        nonlocal buf
        sock.sendall(text)
        while b"\r\n" not in buf:
            buf += sock.recv(4096)
        line, _, rest = bytes(buf).partition(b"\r\n")
        buf = bytearray(rest)
        return line

    return sock, ask


def test_third_party_raw_socket_session(emulator: Esp301Emulator, clock: ManualClock) -> None:
    """A client that is not our driver: lower case, spaces, chained commands, both TP forms."""
    sock, ask = _session(emulator.port)
    try:
        assert ask(b"VE?\r") == b"ESP301 Version 3.0.1 6/1/99"
        sock.sendall(b"1mo; 1OR\r")
        clock.advance(1.0)
        assert ask(b"1PA45.0;1MD?\r") == b"0"
        clock.advance(10.0)
        assert ask(b"1TP;1TP?;1MD?\r") == b"45.00000,45.00000,1"
        sock.sendall(b"1PA 500\r")
        code, _, message = ask(b"TB?\r").split(b", ")
        assert (code, message) == (b"106", b"AXIS-1 POSITIVE SOFTWARE LIMIT DETECTED")
        sock.sendall(b"1XX\r")
        assert ask(b"TE?\r") == b"6"
        assert ask(b"TB?\r").startswith(b"0, ")
        sock.sendall(b"1VA 5;1PR-5\r")
        assert ask(b"1VA?;1DP?\r") == b"5.0000,40.00000"
    finally:
        sock.close()


def test_slow_reply_is_a_timeout_and_drop_is_a_transport_error() -> None:
    with Esp301Emulator(port=0, clock=SYSTEM_CLOCK) as emu:
        drv = ESP301Stage("stage", emu.visa_address, timeout_s=0.2)
        drv.connect()
        emu.faults.arm("slow_reply", delay=0.4)
        with pytest.raises(InstrumentTimeout):
            drv.position()
        drv.close()
        drv.connect()  # reconnecting recovers
        emu.faults.arm("drop_connection")
        with pytest.raises(TransportError):
            drv.position()
        drv.close()
        drv.connect()
        assert math.isfinite(drv.position())
        drv.close()


class _Flood(LineServer):
    terminator = b"\r"
    reply_terminator = b"\r\n"

    def handle_line(self, line: str, session: dict[str, Any]) -> str | None:
        return "ESP301 Version 3.0.1" if line == "VE?" else "1" * 70_000


def test_oversized_reply_is_a_protocol_error() -> None:
    with _Flood(port=0) as srv:
        drv = ESP301Stage("stage", srv.visa_address, timeout_s=0.5, enable_on_connect=False)
        with pytest.raises(ProtocolError):
            drv.connect()


def test_refused_connection_is_a_transport_error() -> None:
    with _Flood(port=0) as srv:
        address = srv.visa_address
    with pytest.raises(TransportError):
        ESP301Stage("stage", address, timeout_s=0.2).connect()


def test_sim_error_queue_reports_unknown_commands(tmp_path: Path) -> None:
    rm = pyvisa.ResourceManager(f"{copy_to('esp301', tmp_path)}@sim")
    try:
        drv = ESP301Stage("stage", "ASRL1::INSTR", rm=rm, timeout_s=0.3)
        drv.connect()
        with pytest.raises(InstrumentFault) as info:
            drv._command("1ZZ")
        assert info.value.code == 6
        drv.close()
    finally:
        rm.close()


def test_registry_builds_the_driver_from_a_bench_entry(emulator: Esp301Emulator,
                                                       clock: ManualClock) -> None:
    from drivers.registry import DriverContext, create

    stage = create("stage", "esp301", name="detector", address=emulator.visa_address,
                   options={"timeout_s": 0.5, "home_mode": 2},
                   context=DriverContext(clock=clock))
    assert isinstance(stage, ESP301Stage) and stage.home_mode == 2
    assert stage.connect().model == "ESP301"
    stage.close()


def test_an_absurd_axis_prefix_is_error_6_not_a_dead_session(emulator: Esp301Emulator) -> None:
    sock, ask = _session(emulator.port)
    try:
        sock.sendall(b"9" * 5000 + b"TP?\r")
        assert ask(b"TE?\r") == b"6"  # command does not exist; the session goes on
        assert ask(b"VE?\r").startswith(b"ESP301")
    finally:
        sock.close()
