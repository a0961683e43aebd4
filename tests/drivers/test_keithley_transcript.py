"""Keithley 6485/6487 driver, tier 1: exact commands out, canned replies in (a scripted wire)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.clock import ManualClock
from drivers.errors import (
    BenchError,
    ConfigurationError,
    InstrumentFault,
    MeasurementError,
    ProtocolError,
    RadiometerOverflow,
)
from drivers.keithley6485 import Keithley6485, Keithley6487, parse_readings, range_for

IDN_85 = "KEITHLEY INSTRUMENTS INC.,MODEL 6485,4038279,C01   Jun 23 2010 12:22:00/A02  /H"
IDN_87 = "KEITHLEY INSTRUMENTS INC.,MODEL 6487,1234567,A05   Jun 25 2003 11:32:51/A02  /E"
NOERR = '0,"No error"'


class ScriptedTransport:
    """Plays a transcript: each step is (command, reply or None for a write)."""

    def __init__(self, script: list[tuple[str, str | None]]) -> None:
        self.script = list(script)
        self.timeouts: dict[str, float | None] = {}
        self.opened = False

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.opened = False

    def write(self, command: str) -> None:
        assert self.script, f"unexpected write {command!r}"
        expected, reply = self.script.pop(0)
        assert (command, None) == (expected, reply)

    def query(self, command: str, *, timeout_s: float | None = None) -> str:
        assert self.script, f"unexpected query {command!r}"
        expected, reply = self.script.pop(0)
        assert command == expected and reply is not None, (command, expected)
        self.timeouts[command] = timeout_s
        return reply

    def add(self, *steps: tuple[str, str | None]) -> None:
        self.script += steps

    def assert_done(self) -> None:
        assert self.script == [], f"not sent: {self.script}"


def connect_script(idn: str = IDN_85) -> list[tuple[str, str | None]]:
    return [
        ("*IDN?", idn), ("SYST:ERR?", NOERR), ("*RST", None),
        ("FORM:ELEM READ,UNIT,TIME,STAT", None), ("SYST:ZCH OFF", None), ("SYST:ERR?", NOERR),
        ("SYST:LFR?", "60"), ("CURR:RANG:AUTO ON", None), ("CURR:NPLC 1.00", None),
        ("SYST:ERR?", NOERR),
    ]


def connected(
    *extra: tuple[str, str | None], cls: type[Keithley6485] = Keithley6485, **options: object
) -> tuple[Keithley6485, ScriptedTransport]:
    link = ScriptedTransport(connect_script(IDN_87 if cls is Keithley6487 else IDN_85))
    meter = cls("pA", "GPIB0::14::INSTR", transport=link, clock=ManualClock(),
                **options)  # type: ignore[arg-type]
    meter.connect()
    link.assert_done()
    link.add(*extra)
    return meter, link


def reading(amps: str, t: float = 10.0, status: int = 0) -> str:
    return f"{amps}A,{t:+.6E},{float(status):+.6E}"


def test_connect_identifies_resets_and_configures() -> None:
    link = ScriptedTransport(connect_script())
    meter = Keithley6485("pA", "GPIB0::14::INSTR", transport=link)
    ident = meter.connect()
    link.assert_done()
    assert ident.vendor == "KEITHLEY INSTRUMENTS INC."
    assert (ident.model, ident.serial) == ("MODEL 6485", "4038279")
    assert ident.firmware.startswith("C01")
    assert meter.line_frequency == 60.0


def test_fixed_range_is_snapped_up_and_sent_in_scientific_notation() -> None:
    meter, link = connected(("CURR:RANG:AUTO OFF", None), ("CURR:RANG 2.0E-07", None),
                            ("CURR:NPLC 0.10", None), ("SYST:ERR?", NOERR))
    meter.configure(range_a=1.5e-7, nplc=0.1)
    assert meter.range_a == 2e-7 and meter.nplc == 0.1
    link.assert_done()


def test_configure_errors_come_from_the_queue_with_their_code() -> None:
    meter, link = connected(("CURR:RANG:AUTO ON", None), ("CURR:NPLC 6.00", None),
                            ("SYST:ERR?", '-222,"Data out of range"'), ("SYST:ERR?", NOERR))
    with pytest.raises(InstrumentFault) as info:
        meter.configure(range_a=None, nplc=6.0)
    assert info.value.code == -222
    assert '-222,"Data out of range"' in str(info.value)
    link.assert_done()


def test_configure_rejects_values_before_sending() -> None:
    meter, link = connected()
    for bad in (dict(range_a=0.5), dict(range_a=-1e-9), dict(range_a=math.nan),
                dict(nplc=0.001), dict(nplc=10.0)):
        with pytest.raises(ConfigurationError):
            meter.configure(**bad)  # type: ignore[arg-type]
    link.assert_done()


def test_zero_correct_follows_the_documented_sequence() -> None:
    meter, link = connected(
        ("SYST:ZCH ON", None), ("CURR:RANG 2.0E-09", None), ("INIT", None),
        ("SYST:ZCOR:ACQ", None), ("SYST:ZCOR ON", None), ("CURR:RANG:AUTO ON", None),
        ("SYST:ZCH OFF", None), ("SYST:ERR?", NOERR))
    meter.zero_correct()
    link.assert_done()


def test_read_n_sets_trigger_count_and_parses_all_readings() -> None:
    reply = ",".join(reading(a, 10 + i) for i, a in
                     enumerate(["+1.000000E-06", "+1.100000E-06", "+0.900000E-06"]))
    meter, link = connected(("TRIG:COUN 3", None), ("SYST:ERR?", NOERR), ("READ?", reply),
                            ("READ?", reply))
    r = meter.read(3)
    assert (r.n, r.overflow, r.range_a) == (3, False, None)
    assert r.mean == pytest.approx(1.0e-6)
    assert r.std == pytest.approx(1.0e-7)
    meter.read(3)  # the trigger count is not sent again
    assert link.timeouts["READ?"] > 3 * (1 / 60)
    link.assert_done()


def test_read_is_split_into_triggers_of_at_most_samples_per_trigger() -> None:
    one = reading("+2.000000E-09")
    meter, link = connected(("TRIG:COUN 2", None), ("SYST:ERR?", NOERR),
                            ("READ?", f"{one},{one}"), ("READ?", f"{one},{one}"),
                            ("TRIG:COUN 1", None), ("SYST:ERR?", NOERR), ("READ?", one),
                            samples_per_trigger=2)
    assert meter.read(5).n == 5
    link.assert_done()


def test_the_data_format_with_spaces_parses() -> None:
    [s] = parse_readings("+1.040564E-06A, +2.236299E+02, +1.380000E+02", 1)
    assert (s.current, s.timestamp, s.status) == (1.040564e-06, 223.6299, 138)


def test_overflow_raises_a_clear_error() -> None:
    meter, link = connected(("READ?", reading("+9.900000E+37", status=1)))
    with pytest.raises(RadiometerOverflow, match="auto-range"):
        meter.read(1)
    link.assert_done()


def test_overflow_on_a_fixed_range_steps_up_with_range_up() -> None:
    meter, link = connected(
        ("CURR:RANG:AUTO OFF", None), ("CURR:RANG 2.0E-09", None), ("SYST:ERR?", NOERR),
        ("READ?", reading("+9.900000E+37")),
        ("CURR:RANG:AUTO OFF", None), ("CURR:RANG 2.0E-08", None), ("SYST:ERR?", NOERR),
        ("READ?", reading("+5.000000E-09")), on_overflow="range_up")
    meter.configure(range_a=2e-9)
    r = meter.read(1)
    assert (r.mean, r.range_a, r.overflow) == (5e-9, 2e-8, False)
    link.assert_done()


def test_overflow_can_be_returned_as_a_flag() -> None:
    meter, link = connected(("TRIG:COUN 2", None), ("SYST:ERR?", NOERR),
                            ("READ?", reading("+9.900000E+37") + "," + reading("+1.0E-9")),
                            on_overflow="return")
    r = meter.read(2)
    assert (r.overflow, r.mean, r.n) == (True, 1e-9, 2)
    link.assert_done()


def test_invalid_data_is_a_measurement_error() -> None:
    meter, _ = connected(("READ?", reading("+9.910000E+37")))
    with pytest.raises(MeasurementError, match=r"9\.91E37"):
        meter.read(1)


def test_read_needs_a_positive_integer() -> None:
    meter, _ = connected()
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ConfigurationError):
            meter.read(bad)  # type: ignore[arg-type]


def test_wrong_model_is_refused() -> None:
    link = ScriptedTransport([("*IDN?", IDN_85)])
    with pytest.raises(ProtocolError, match="6487"):
        Keithley6487("pA", "GPIB0::14::INSTR", transport=link).connect()
    assert not link.opened


def test_6487_voltage_source_and_safe() -> None:
    meter, link = connected(
        ("SOUR:VOLT:RANG 10", None), ("SOUR:VOLT -10.0000", None), ("SYST:ERR?", NOERR),
        ("SOUR:VOLT:RANG 50", None), ("SOUR:VOLT 30.0000", None), ("SYST:ERR?", NOERR),
        ("SOUR:VOLT:RANG 500", None), ("SOUR:VOLT -500.0000", None), ("SYST:ERR?", NOERR),
        ("SOUR:VOLT:STAT ON", None), ("SYST:ERR?", NOERR),
        ("SOUR:VOLT:STAT OFF", None), ("SYST:ZCH ON", None), cls=Keithley6487)
    assert isinstance(meter, Keithley6487)
    meter.set_voltage(-10)  # the smallest range that holds the level, selected first
    meter.set_voltage(30)
    meter.set_voltage(-500)
    meter.output(True)
    meter.safe()
    with pytest.raises(ConfigurationError):
        meter.set_voltage(600)
    with pytest.raises(ConfigurationError):
        meter.set_voltage(505)  # Table 14-5: amplitude -500 to 500
    link.assert_done()


def test_status_reads_zero_check() -> None:
    meter, link = connected(("SYST:ZCH?", "0"), ("SYST:ZCH?", "garbage"))
    assert meter.status().state == "measuring"
    status = meter.status()
    assert not status.ok and "garbage" in status.detail["error"]
    link.assert_done()


def test_range_for() -> None:
    assert range_for(2e-9) == 2e-9
    assert range_for(2.05e-9) == 2e-9  # 5 % over-range still fits
    assert range_for(3e-9) == 2e-8
    assert range_for(0.021) == 0.02


class EchoLink:
    """Answers every query with one fuzzed reply."""

    def __init__(self, reply: str) -> None:
        self.reply = reply

    def open(self) -> None: ...

    def close(self) -> None: ...

    def write(self, command: str) -> None: ...

    def query(self, command: str, *, timeout_s: float | None = None) -> str:
        return self.reply


FUZZ = st.one_of(
    st.text(max_size=60),
    st.sampled_from(["nan", "NaNA,1,0", "+infA,1,0", "1e999A,1,0", "+1.0E-06A,+2.0E+02",
                     "+1.0E-06A,+2.0E+02,", "+1.0E-06,+2.0E+02,+0.0E+00", "+1.0E-06A,1,1.5",
                     "+1.0E-06A,1,70000", '0,"No error', '-113,Undefined', "60", "0",
                     "+9.9E37A,0,0", "+9.91E37A,0,0"]),
    st.from_regex(r"[0-9,.eEA+\-\" ]{0,40}", fullmatch=True),
)


@given(reply=FUZZ)
def test_malformed_replies_raise_only_our_errors(reply: str) -> None:
    for call in ("identify", "read", "configure", "zero_correct", "status", "connect"):
        meter = Keithley6485("pA", "x", transport=EchoLink(reply), clock=ManualClock(),
                             on_overflow="return")
        try:
            result = getattr(meter, call)()
        except BenchError:
            continue
        if call == "read":
            assert result.n == 1
            assert result.std >= 0 or math.isnan(result.std)
