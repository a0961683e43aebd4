"""Keithley 6485/6487 drivers against the SCPI emulator over sockets and the pyvisa-sim files."""

from __future__ import annotations

import math
import socket
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import pyvisa

from drivers.clock import SYSTEM_CLOCK, ManualClock
from drivers.conformance.radiometer import RadiometerConformance
from drivers.errors import (
    InstrumentFault,
    InstrumentTimeout,
    MeasurementError,
    RadiometerOverflow,
    TransportError,
)
from drivers.keithley6485 import Keithley6485, Keithley6487
from sim.emulators.keithley import (
    ConstantSource,
    KeithleyEmulator,
    RadiometerModel,
    make_radiometer_emulator,
)
from sim.instruments import FILES, available, copy_to, instrument_path, visa_library


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def emulator(clock: ManualClock) -> Iterator[KeithleyEmulator]:
    with make_radiometer_emulator(port=0, clock=clock, seed=1) as emu:
        yield emu  # type: ignore[misc]


@pytest.fixture
def meter(emulator: KeithleyEmulator, clock: ManualClock) -> Iterator[Keithley6485]:
    drv = Keithley6485("pA", emulator.visa_address, clock=clock, timeout_s=0.5)
    drv.connect()
    yield drv
    drv.close()


class TestKeithley6485OnEmulator(RadiometerConformance):
    @pytest.fixture
    def instrument(self, meter: Keithley6485, emulator: KeithleyEmulator) -> Keithley6485:
        self._emulator = emulator
        return meter

    def inject_fault(self, kind: str) -> bool:
        if kind != "overflow":
            return False
        self._emulator.faults.arm("overflow")
        return True


class TestKeithley6487OnEmulator(RadiometerConformance):
    @pytest.fixture
    def instrument(self, clock: ManualClock) -> Iterator[Keithley6487]:
        with KeithleyEmulator(port=0, clock=clock, model_number="6487") as emu:
            drv = Keithley6487("pA", emu.visa_address, clock=clock, timeout_s=0.5)
            drv.connect()
            yield drv
            drv.close()


class TestKeithley6485OnPyvisaSim(RadiometerConformance):
    """Static READ? (one reading per query): the driver takes one sample per trigger."""

    @pytest.fixture(params=["GPIB0::14::INSTR", "ASRL2::INSTR", "TCPIP0::127.0.0.1::5025::SOCKET"])
    def instrument(
        self, request: pytest.FixtureRequest, tmp_path: Path
    ) -> Iterator[Keithley6485]:
        rm = pyvisa.ResourceManager(f"{copy_to('keithley6485', tmp_path)}@sim")
        drv = Keithley6485("pA", request.param, rm=rm, timeout_s=0.3, samples_per_trigger=1)
        drv.connect()
        yield drv
        drv.close()
        rm.close()


class TestKeithley6487OnPyvisaSim(RadiometerConformance):
    @pytest.fixture
    def instrument(self, tmp_path: Path) -> Iterator[Keithley6487]:
        rm = pyvisa.ResourceManager(f"{copy_to('keithley6487', tmp_path)}@sim")
        drv = Keithley6487("pA", "GPIB0::22::INSTR", rm=rm, timeout_s=0.3, samples_per_trigger=1)
        drv.connect()
        yield drv
        drv.set_voltage(-5.0)
        drv.output(True)
        drv.close()
        rm.close()


def test_packaged_files_and_helpers() -> None:
    for name in ("esp301", "keithley6485", "keithley6487"):
        assert name in available()
        assert instrument_path(name).name == FILES[name]
        assert visa_library(name) == f"{instrument_path(name)}@sim"
    with pytest.raises(KeyError, match="known"):
        instrument_path("nope")


def test_sim_overflow_resource(tmp_path: Path) -> None:
    rm = pyvisa.ResourceManager(f"{copy_to('keithley6485', tmp_path)}@sim")
    try:
        drv = Keithley6485("pA", "GPIB0::15::INSTR", rm=rm, timeout_s=0.3, samples_per_trigger=1)
        drv.connect()
        with pytest.raises(RadiometerOverflow):
            drv.read(2)
        drv.close()
    finally:
        rm.close()


def test_sim_unknown_command_queues_undefined_header(tmp_path: Path) -> None:
    rm = pyvisa.ResourceManager(f"{copy_to('keithley6485', tmp_path)}@sim")
    try:
        res = rm.open_resource("GPIB0::14::INSTR", read_termination="\n",
                               write_termination="\n", timeout=300)
        res.write("CURR:FOO 1")
        assert res.query("SYST:ERR?") == '-113,"Undefined header"'
        assert res.query("SYST:ERR?") == '0,"No error"'
        res.close()
    finally:
        rm.close()


def test_default_model_satisfies_the_protocol() -> None:
    assert isinstance(ConstantSource(), RadiometerModel)


def test_readings_follow_the_model_and_nplc_sets_time_and_noise(
    meter: Keithley6485, clock: ManualClock
) -> None:
    meter.configure(range_a=2e-7, nplc=0.1)
    t0 = clock.monotonic()
    fast = meter.read(400)
    fast_time = clock.monotonic() - t0
    meter.configure(range_a=2e-7, nplc=5.0)
    t0 = clock.monotonic()
    slow = meter.read(400)
    slow_time = clock.monotonic() - t0
    model = ConstantSource()
    truth = model.signal_a + model.dark_a + model.offset_a
    assert fast_time == pytest.approx(400 * (0.1 / 60 + 0.001))
    assert slow_time == pytest.approx(400 * (5.0 / 60 + 0.001))
    assert fast.std == pytest.approx(model.noise_rms(0.1, 2e-7), rel=0.15)
    assert slow.std == pytest.approx(model.noise_rms(5.0, 2e-7), rel=0.15)
    assert abs(slow.mean - truth) < 4 * slow.std / math.sqrt(400)


def test_zero_check_and_zero_correction(meter: Keithley6485, emulator: KeithleyEmulator) -> None:
    model = ConstantSource()
    meter.configure(range_a=2e-9, nplc=1.0)
    meter._link.write("SYST:ZCH ON")
    shunted = meter.read(50)
    assert shunted.mean == pytest.approx(model.offset_a, abs=5 * model.noise_rms(1.0, 2e-9))
    meter.zero_correct()
    meter.configure(range_a=2e-7)
    r = meter.read(50)
    noise = model.noise_rms(1.0, 2e-7)
    assert abs(r.mean - (model.signal_a + model.dark_a)) < 5 * noise


def test_overflow_on_a_small_range_then_range_up(emulator: KeithleyEmulator,
                                                 clock: ManualClock) -> None:
    drv = Keithley6485("pA", emulator.visa_address, clock=clock, timeout_s=0.5, range_a=2e-9)
    drv.connect()
    with pytest.raises(RadiometerOverflow):
        drv.read(3)
    drv.on_overflow = "range_up"
    r = drv.read(3)
    assert r.range_a == 2e-7  # 150 nA fits 200 nA, not 20 nA
    assert r.mean == pytest.approx(1.5e-7, rel=1e-3)
    drv.close()


def test_invalid_fault_is_a_measurement_error(meter: Keithley6485,
                                              emulator: KeithleyEmulator) -> None:
    emulator.faults.arm("invalid")
    with pytest.raises(MeasurementError):
        meter.read(2)


def test_out_of_range_nplc_is_an_instrument_fault_with_its_code(
    emulator: KeithleyEmulator, clock: ManualClock
) -> None:
    emulator.line_frequency = 50.0
    drv = Keithley6485("pA", emulator.visa_address, clock=clock, timeout_s=0.5)
    drv.connect()
    assert drv.line_frequency == 50.0
    with pytest.raises(InstrumentFault) as info:
        drv.configure(range_a=None, nplc=5.5)  # allowed at 60 Hz, not at 50 Hz
    assert info.value.code == -222
    drv.close()


def test_6485_has_no_voltage_source(emulator: KeithleyEmulator, meter: Keithley6485) -> None:
    meter._link.write("SOUR:VOLT 1")
    with pytest.raises(InstrumentFault) as info:
        meter._check_errors("source")
    assert info.value.code == -113


def test_6487_source_over_the_wire(clock: ManualClock) -> None:
    with KeithleyEmulator(port=0, clock=clock, model_number="6487") as emu:
        drv = Keithley6487("pA", emu.visa_address, clock=clock, timeout_s=0.5)
        assert "6487" in drv.connect().model
        drv.set_voltage(-5.0)
        drv.output(True)
        assert emu.state.source_volts == -5.0 and emu.state.source_on
        drv.safe()
        assert drv.status().state == "zero-check"  # a round trip: the writes were processed
        assert not emu.state.source_on and emu.state.zero_check
        drv.set_voltage(-30.0)  # the driver selects the 50 V range first
        assert emu.state.source_range == 50.0 and emu.state.source_volts == -30.0
        drv._link.write("SOUR:VOLT:RANG 10")
        with pytest.raises(InstrumentFault):  # a level above the source range is refused
            drv._link.write("SOUR:VOLT 30")
            drv._check_errors("level above range")
        drv.close()


def _ask(sock: socket.socket, text: bytes) -> bytes:
    sock.sendall(text)
    buf = b""
    while not buf.endswith(b"\n"):
        buf += sock.recv(4096)
    return buf[:-1]


def test_third_party_raw_socket_session(emulator: KeithleyEmulator) -> None:
    """Long and short forms, lower case, leading colon, chained paths, standard error codes."""
    with socket.create_connection(("127.0.0.1", emulator.port), timeout=2) as sock:
        idn, err = _ask(sock, b"*IDN?;:SYSTem:ERRor?\n").split(b";")
        assert idn.startswith(b"KEITHLEY INSTRUMENTS INC.,MODEL 6485,")
        assert err == b'0,"No error"'
        sock.sendall(b"*RST;:sens:curr:dc:rang:upp 2e-6;:SYST:ZCH OFF;ZCOR OFF\n")
        assert _ask(sock, b"CURRent:RANGe?;RANG:AUTO?;:syst:zch?\n") == b"2.000000E-06;0;0"
        sock.sendall(b":FORM:ELEM READ;:TRIG:COUN 3\n")
        values = _ask(sock, b"READ?\n").split(b",")
        assert len(values) == 3 and all(float(v) == pytest.approx(1.5e-7, rel=1e-3)
                                         for v in values)
        sock.sendall(b"SYST:BOGUS 1;:CURR:NPLC 99;:TRIG:COUN banana;:SYST:ZCH\n")
        errors = [_ask(sock, b"SYST:ERR?\n") for _ in range(5)]
        assert errors == [b'-113,"Undefined header"', b'-222,"Data out of range"',
                          b'-104,"Data type error"', b'-109,"Missing parameter"',
                          b'0,"No error"']
        sock.sendall(b"*CLS;:FORM:ELEM READ,UNIT,TIME,STAT;:TRIG:COUN 1\n")
        reading, stamp, status = _ask(sock, b"MEAS?\n").split(b",")
        assert reading.endswith(b"A") and float(status) == 0.0 and float(stamp) >= 0


def test_error_queue_overflows_with_350(emulator: KeithleyEmulator) -> None:
    with socket.create_connection(("127.0.0.1", emulator.port), timeout=2) as sock:
        sock.sendall(b";".join([b"NOPE"] * 12) + b"\n")
        codes = [_ask(sock, b"SYST:ERR?\n").split(b",")[0] for _ in range(11)]
    assert codes == [b"-113"] * 9 + [b"-350", b"0"]


def test_slow_reply_is_a_timeout_and_drop_is_a_transport_error() -> None:
    with KeithleyEmulator(port=0, clock=SYSTEM_CLOCK) as emu:
        drv = Keithley6485("pA", emu.visa_address, timeout_s=0.2, nplc=0.01)
        drv.connect()
        emu.faults.arm("slow_reply", delay=0.5)
        with pytest.raises(InstrumentTimeout):
            drv.identify()
        drv.close()
        drv.connect()
        emu.faults.arm("drop_connection")
        with pytest.raises(TransportError):
            drv.read(1)
        drv.close()
        drv.connect()
        assert np.isfinite(drv.read(2).mean)
        drv.close()


def test_registry_builds_both_models(tmp_path: Path) -> None:
    from drivers.registry import DriverContext, create

    for short, cls, address in (("keithley6485", Keithley6485, "GPIB0::14::INSTR"),
                                ("keithley6487", Keithley6487, "GPIB0::22::INSTR")):
        lib = f"{copy_to(short, tmp_path)}@sim"
        meter = create("radiometer", short, name="pA", address=address,
                       options={"timeout_s": 0.3, "samples_per_trigger": 1},
                       context=DriverContext(visa_library=lib))
        assert type(meter) is cls
        assert short[-4:] in meter.connect().model
        meter.close()
        pyvisa.ResourceManager(lib).close()


def test_esr_reports_the_error_classes_and_clears_on_read(emulator: KeithleyEmulator) -> None:
    with socket.create_connection(("127.0.0.1", emulator.port), timeout=2) as sock:
        assert _ask(sock, b"*ESR?\n") == b"0"
        sock.sendall(b"BOGUS:HEADER\n")
        assert _ask(sock, b"*ESR?\n") == b"32"  # CME: -113 undefined header
        assert _ask(sock, b"*ESR?\n") == b"0"  # read clears it
