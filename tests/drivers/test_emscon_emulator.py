"""EmsconTracker against EmsconEmulator over real loopback sockets through pyvisa-py.

Also: a third-party client (raw ``socket`` + ``struct``, no project code) against the emulator,
fault injection, and the tracker conformance suite.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.clock import SYSTEM_CLOCK, ManualClock
from drivers.conformance.tracker import TrackerConformance
from drivers.errors import (
    BeamBroken,
    InstrumentFault,
    InstrumentTimeout,
    TransportError,
)
from drivers.leica_emscon.driver import EmsconTracker
from sim.emulators.emscon import (
    DEFAULT_REFLECTORS,
    EmsconEmulator,
    ReflectorField,
    make_tracker_emulator,
)

TRUTH = {name: np.array(xyz) for name, xyz in DEFAULT_REFLECTORS.items()}


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def emulator(clock: ManualClock) -> Iterator[EmsconEmulator]:
    emu = make_tracker_emulator(port=0, clock=clock, model=ReflectorField(seed=7))
    with emu:
        yield emu


def make_driver(emu: EmsconEmulator, clock: object, **options: object) -> EmsconTracker:
    options.setdefault("timeout_s", 2.0)
    return EmsconTracker("tracker", emu.visa_address, clock=clock, **options)  # type: ignore[arg-type]


@pytest.fixture
def tracker(emulator: EmsconEmulator, clock: ManualClock) -> Iterator[EmsconTracker]:
    drv = make_driver(emulator, clock, busy_delay_s=0.2)
    drv.connect()
    drv.initialise()
    yield drv
    drv.close()


# --- driver <-> emulator ---------------------------------------------------------------------
def test_connect_initialise_measure(emulator: EmsconEmulator, clock: ManualClock) -> None:
    drv = make_driver(emulator, clock)
    t0 = clock.monotonic()
    ident = drv.connect()
    assert ident.model == "AT401" and ident.serial == str(emulator.serial_number)
    drv.initialise()
    assert clock.monotonic() - t0 >= emulator.init_time_s  # Initialize took (virtual) time
    p = drv.measure("SMR2", near=TRUTH["SMR2"] + 0.01)
    assert np.linalg.norm(p.xyz - TRUTH["SMR2"]) < 1e-4
    assert emulator.state.units.length == 0 and emulator.state.meas_time_ms == 1000
    drv.close()


def test_driver_bytes_on_the_wire(emulator: EmsconEmulator, tracker: EmsconTracker) -> None:
    emulator.rx_log.clear()
    tracker.measure("SMR1", near=[2.0, 0.0, 0.0])
    wire = b"".join(emulator.rx_log)
    assert wire == struct.pack("<iIIdddi", 40, 0, 55, 2.0, 0.0, 0.0, 1) + struct.pack(
        "<iII", 12, 0, 49
    )


def test_measurement_takes_meas_time(emulator: EmsconEmulator, clock: ManualClock) -> None:
    drv = make_driver(emulator, clock, meas_time_ms=4000)
    drv.connect()
    drv.initialise()
    t0 = clock.monotonic()
    drv.measure("SMR1", near=TRUTH["SMR1"])
    assert clock.monotonic() - t0 >= 4.0
    drv.close()


def test_state_persists_across_connections(emulator: EmsconEmulator, clock: ManualClock) -> None:
    first = make_driver(emulator, clock)
    first.connect()
    first.initialise()
    first.close()
    second = make_driver(emulator, clock)
    second.connect()
    assert second.status().ok  # still initialised: a reconnect does not re-initialise
    second.close()


# --- faults ----------------------------------------------------------------------------------
@pytest.mark.parametrize("when", ["during", "before"])
def test_beam_break_fault(emulator: EmsconEmulator, tracker: EmsconTracker, when: str) -> None:
    emulator.faults.arm("beam_break", when=when)
    with pytest.raises(BeamBroken):
        tracker.measure("SMR1", near=TRUTH["SMR1"])
    # no GoPosition in between: nothing of the aborted measurement may end this one
    assert tracker.measure("SMR1").target == "SMR1"
    p = tracker.measure("SMR3", near=TRUTH["SMR3"])  # recovers; no stale result
    assert np.linalg.norm(p.xyz - TRUTH["SMR3"]) < 1e-4


def test_beam_blocked_in_model(emulator: EmsconEmulator, tracker: EmsconTracker) -> None:
    model = emulator.model
    assert isinstance(model, ReflectorField)
    model.blocked = True
    with pytest.raises(BeamBroken):
        tracker.measure("SMR1", near=TRUTH["SMR1"])
    assert tracker.beam_locked() is False
    model.blocked = False
    assert tracker.measure("SMR1", near=TRUTH["SMR1"]).target == "SMR1"
    assert tracker.beam_locked() is True


def test_pointing_far_from_any_reflector_is_beam_broken(tracker: EmsconTracker) -> None:
    with pytest.raises(BeamBroken):
        tracker.measure("nowhere", near=[0.0, 0.0, 3.0])


def test_non_beam_status_is_fault(emulator: EmsconEmulator, tracker: EmsconTracker) -> None:
    emulator.faults.arm("beam_break", when="before", status=10015)
    with pytest.raises(InstrumentFault) as info:
        tracker.measure("SMR1", near=TRUTH["SMR1"])
    assert info.value.code == 10015


def test_busy_is_retried(emulator: EmsconEmulator, tracker: EmsconTracker) -> None:
    emulator.faults.arm("busy", count=2)
    assert tracker.measure("SMR1", near=TRUTH["SMR1"]).target == "SMR1"
    emulator.faults.arm("busy", count=10)
    with pytest.raises(InstrumentFault) as info:
        tracker.measure("SMR1", near=TRUTH["SMR1"])
    assert info.value.code == 1


def test_not_initialised_fault(emulator: EmsconEmulator, tracker: EmsconTracker) -> None:
    emulator.faults.arm("not_initialised")
    with pytest.raises(InstrumentFault, match="initialise") as info:
        tracker.measure("SMR1", near=TRUTH["SMR1"])
    assert info.value.code == 39
    assert not tracker.status().ok
    tracker.initialise()
    assert tracker.measure("SMR1", near=TRUTH["SMR1"]).target == "SMR1"


def test_dropped_connection_is_transport_error(
    emulator: EmsconEmulator, clock: ManualClock
) -> None:
    drv = make_driver(emulator, clock, timeout_s=0.3)
    drv.connect()
    emulator.faults.arm("drop_connection")
    t0 = time.monotonic()
    with pytest.raises(TransportError):
        drv.beam_locked()
    assert time.monotonic() - t0 < 2.0
    drv.close()


def test_slow_reply_beyond_timeout() -> None:
    # slow_reply sleeps on the emulator's clock: a real clock here, tiny timings
    with make_tracker_emulator(port=0, clock=SYSTEM_CLOCK, init_time_s=0.01,
                               slew_time_s=0.0) as emu:
        drv = EmsconTracker("tracker", emu.visa_address, timeout_s=0.2, meas_time_ms=10)
        drv.connect()
        emu.faults.arm("slow_reply", delay=0.6)
        with pytest.raises(InstrumentTimeout):
            drv.beam_locked()
        drv.close()


def test_second_client_refused(emulator: EmsconEmulator, tracker: EmsconTracker,
                               clock: ManualClock) -> None:
    intruder = make_driver(emulator, clock, timeout_s=1.0)
    with pytest.raises(TransportError, match="one client"):
        intruder.connect()
    assert tracker.beam_locked() in (True, False)  # the first client is unaffected


def test_command_during_pending_measurement_gets_busy() -> None:
    emu = make_tracker_emulator(port=0, clock=SYSTEM_CLOCK, init_time_s=0.0, slew_time_s=0.0)
    with emu, socket.create_connection((emu.host, emu.port), timeout=2) as s:
        s.sendall(struct.pack("<iII", 12, 0, 7))
        assert recv_packet(s)[:16] == struct.pack("<iIII", 16, 0, 7, 0)
        s.sendall(struct.pack("<iIIii", 20, 0, 28, 300, 1))  # 300 ms measurements
        recv_packet(s)
        s.sendall(struct.pack("<iII", 12, 0, 49))
        assert recv_packet(s) == struct.pack("<iIII", 16, 0, 49, 0)  # ack
        s.sendall(struct.pack("<iII", 12, 0, 2))  # GetTrackerStatus while measuring
        busy = recv_packet(s)
        assert struct.unpack_from("<iIII", busy) == (20, 0, 2, 1)
        result = recv_packet(s)
        assert struct.unpack_from("<iII", result) == (156, 2, 0)


# --- a third-party client: raw socket + struct only ------------------------------------------
def recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        assert chunk, "server closed the connection"
        buf += chunk
    return buf


def recv_packet(s: socket.socket) -> bytes:
    header = recv_exact(s, 8)
    size = struct.unpack("<i", header[:4])[0]
    return header + recv_exact(s, size - 8)


def test_third_party_client_cesapi_sequence(emulator: EmsconEmulator) -> None:
    with socket.create_connection((emulator.host, emulator.port), timeout=5) as s:
        # SetUnits: millimetre, degree, Fahrenheit, mmHg, RH
        s.sendall(struct.pack("<iII5I", 32, 0, 5, 1, 1, 1, 3, 0))
        assert recv_packet(s) == struct.pack("<iIII", 16, 0, 5, 0)
        # GetSystemStatus -> 56 bytes, not yet initialised (CompensationSet 4)
        s.sendall(struct.pack("<iII", 12, 0, 1))
        sysstat = recv_packet(s)
        assert len(sysstat) == 56
        _, _, cmd, status, _last, tps, *_rest = struct.unpack("<iIIIIIIIiiiIii", sysstat)
        assert (cmd, status, tps) == (1, 0, 4)
        # Initialize
        s.sendall(struct.pack("<iII", 12, 0, 7))
        assert recv_packet(s) == struct.pack("<iIII", 16, 0, 7, 0)
        # GetTrackerInfo -> 164 bytes with a UTF-16 name
        s.sendall(struct.pack("<iII", 12, 0, 132))
        info = recv_packet(s)
        assert len(info) == 164
        assert struct.unpack_from("<I", info, 16)[0] == 70  # ES_LTS_AT401
        assert info[20:84].decode("utf-16-le").rstrip("\0") == "AT401"
        # SetMeasurementMode, SetStationaryModeParams, SetCoordinateSystemType
        for packet in (struct.pack("<iIII", 16, 0, 24, 0), struct.pack("<iIIii", 20, 0, 28, 500, 1),
                       struct.pack("<iIII", 16, 0, 26, 0)):
            s.sendall(packet)
            assert struct.unpack("<iIII", recv_packet(s))[3] == 0
        # GoPosition in mm, then StartMeasurement: ack, then SingleMeasResultT
        target_mm = TRUTH["SMR2"] * 1000
        s.sendall(struct.pack("<iIIdddi", 40, 0, 55, *target_mm, 1))
        assert recv_packet(s) == struct.pack("<iIII", 16, 0, 55, 0)
        s.sendall(struct.pack("<iII", 12, 0, 49))
        assert recv_packet(s) == struct.pack("<iIII", 16, 0, 49, 0)
        result = recv_packet(s)
        assert len(result) == 156
        size, dtype, status, mode, trymode, *d = struct.unpack("<iIIIi17d", result)
        assert (size, dtype, status, mode, trymode) == (156, 2, 0, 0, 0)
        np.testing.assert_allclose(d[0:3], target_mm, atol=0.1)  # mm
        assert 0 < d[3] < 0.1  # std in mm
        assert d[14] == pytest.approx(68.0)  # 20 °C in Fahrenheit
        assert d[15] == pytest.approx(1013.25 * 0.750061683)  # mmHg
        # a second client is refused with 10011 and closed
        with socket.create_connection((emulator.host, emulator.port), timeout=5) as s2:
            refused = recv_packet(s2)
            assert struct.unpack("<iIII", refused) == (16, 1, 64, 10011)
            s2.sendall(struct.pack("<iII", 12, 0, 1))
            assert struct.unpack_from("<iIII", recv_packet(s2))[3] == 10011
        # unknown command -> NotImplemented, wrong size -> WrongParameter
        s.sendall(struct.pack("<iII", 12, 0, 99))
        assert struct.unpack("<iIII", recv_packet(s)) == (16, 0, 99, 2)
        s.sendall(struct.pack("<iIIi", 16, 0, 49, 0))
        assert struct.unpack("<iIII", recv_packet(s)) == (16, 0, 49, 3)


# --- conformance -----------------------------------------------------------------------------
class TestEmsconConformance(TrackerConformance):
    tolerance_m = 1e-4  # sigma 10 µm per axis: 1e-4 is > 5 sigma of the 3D error

    @pytest.fixture
    def instrument(self, emulator: EmsconEmulator, clock: ManualClock) -> Iterator[EmsconTracker]:
        self._emulator = emulator
        drv = make_driver(emulator, clock)
        drv.connect()
        drv.initialise()
        yield drv
        drv.close()

    def true_positions(self) -> dict[str, np.ndarray]:
        return dict(TRUTH)

    def inject_fault(self, kind: str) -> bool:
        if kind != "beam_break":
            return False
        self._emulator.faults.arm("beam_break")
        return True
