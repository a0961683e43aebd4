"""Keithley 6485 picoammeter and 6487 picoammeter/voltage source over SCPI (role: Radiometer).

The driver sends short-form SCPI headers, one per message, LF-terminated (GPIB; RS-232 is
selectable on the instrument, set it to LF). After every configuration command it reads the SCPI
error queue (``SYST:ERR?`` → ``<code>,"<message>"``, ``0,"No error"``) and raises
:class:`InstrumentFault` with the first non-zero code.

- identify: ``*IDN?`` → ``KEITHLEY INSTRUMENTS INC.,MODEL 6485,<serial>,<firmware>``
- connect: ``*RST``, ``FORM:ELEM READ,UNIT,TIME,STAT``, ``SYST:ZCH OFF``, ``SYST:LFR?`` → ``60``
- range: ``CURR:RANG:AUTO OFF`` + ``CURR:RANG 2.0E-09``, or ``CURR:RANG:AUTO ON``
- integration: ``CURR:NPLC 1.00``
- zero correct: ``SYST:ZCH ON``, ``CURR:RANG 2.0E-09``, ``INIT``, ``SYST:ZCOR:ACQ``,
  ``SYST:ZCOR ON``, the range restored, ``SYST:ZCH OFF``
- read n: ``TRIG:COUN <n>`` (when it changes), ``READ?`` →
  ``+1.040564E-06A,+2.236299E+02,+1.380000E+02`` per reading (current, seconds, status word)

Readings of ``+9.9E37`` are overflows (:class:`RadiometerOverflow`, or one range up with
``on_overflow="range_up"``); ``+9.91E37`` is the instrument's NaN (:class:`MeasurementError`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import (
    BenchError,
    ConfigurationError,
    InstrumentFault,
    MeasurementError,
    ProtocolError,
    RadiometerOverflow,
)
from drivers.interfaces import Identity, InstrumentStatus, Radiometer, RadiometerReading
from drivers.registry import DriverFactoryMixin
from drivers.transport import TextLink, VisaTransport, parse_number

#: the eight current ranges of the 6485/6487, amperes (2 nA ... 20 mA)
RANGES_A: tuple[float, ...] = (2e-9, 2e-8, 2e-7, 2e-6, 2e-5, 2e-4, 2e-3, 2e-2)
OVERFLOW = 9.9e37
INVALID = 9.91e37
NPLC_MIN, NPLC_MAX = 0.01, 6.0  # 6 at 60 Hz, 5 at 50 Hz (the instrument checks the latter)
MAX_TRIGGER_COUNT = 2500
MAX_ERROR_READS = 16
OverflowPolicy = Literal["raise", "range_up", "return"]

_ERR_RE = re.compile(r'^\s*([+-]?\d+)\s*,\s*"(.*)"\s*$')

@dataclass(frozen=True)
class Sample:
    """One reading of the ``READ,UNIT,TIME,STAT`` format: amperes, instrument seconds, status."""

    current: float
    timestamp: float
    status: int

    @property
    def overflow(self) -> bool:
        return abs(self.current) >= OVERFLOW and abs(self.current) < INVALID * 0.9995

    @property
    def invalid(self) -> bool:
        return abs(self.current) >= INVALID * 0.9995


def parse_readings(reply: str, expected: int) -> list[Sample]:
    """Split a ``READ?`` reply into samples; ValueError unless exactly ``expected`` are there."""
    fields = reply.strip().split(",")
    if len(fields) != 3 * expected:
        raise ValueError(f"{len(fields)} fields for {expected} readings of 3 elements")
    samples = []
    for i in range(expected):
        reading, stamp, stat = fields[3 * i : 3 * i + 3]
        reading = reading.strip()
        if not reading.endswith("A"):
            raise ValueError(f"reading {reading!r} has no unit suffix A")
        status = parse_number(stat)
        if status != int(status) or not 0 <= status < 65536:
            raise ValueError(f"status {stat!r} is not a 16-bit word")
        samples.append(Sample(parse_number(reading[:-1]), parse_number(stamp), int(status)))
    return samples


def parse_error(reply: str) -> tuple[int, str]:
    """``-113,"Undefined header"`` → (-113, 'Undefined header'); ValueError otherwise."""
    m = _ERR_RE.match(reply)
    if not m:
        raise ValueError(f"not a SYST:ERR? reply: {reply!r}")
    return int(m.group(1)), m.group(2)


def range_for(current_a: float) -> float:
    """The smallest standard range holding ``current_a`` (5 % over-range); else ValueError."""
    if not (math.isfinite(current_a) and 0 < current_a <= RANGES_A[-1] * 1.05):
        raise ValueError(f"no range holds {current_a!r} A")
    return next(r for r in RANGES_A if current_a <= r * 1.05)


class Keithley6485(DriverFactoryMixin, Radiometer):
    """Keithley 6485 picoammeter; currents in amperes.

    ``samples_per_trigger`` caps ``TRIG:COUN`` per ``READ?`` (a long reply of 2500 readings is
    ~110 kB, beyond the transport's reply limit); ``read(n)`` takes as many triggers as needed.
    ``on_overflow``: "raise" (:class:`RadiometerOverflow`), "range_up" (fixed range only: step up
    and read again, raise at 20 mA) or "return" (a reading with ``overflow=True``).
    """

    MODELS: ClassVar[tuple[str, ...]] = ("6485", "6487")

    def __init__(
        self,
        name: str,
        address: str,
        *,
        visa_library: str = "@py",
        rm: Any = None,
        clock: Clock = SYSTEM_CLOCK,
        timeout_s: float = 3.0,
        read_termination: str = "\n",
        write_termination: str = "\n",
        reset_on_connect: bool = True,
        range_a: float | None = None,
        nplc: float = 1.0,
        samples_per_trigger: int = 500,
        on_overflow: OverflowPolicy = "raise",
        transport: TextLink | None = None,
    ) -> None:
        super().__init__(name, address)
        if on_overflow not in ("raise", "range_up", "return"):
            raise ConfigurationError(
                f"on_overflow must be raise, range_up or return, got {on_overflow!r}",
                field="on_overflow", value=on_overflow,
            )
        if not 1 <= int(samples_per_trigger) <= MAX_TRIGGER_COUNT:
            raise ConfigurationError(
                f"samples_per_trigger must be 1..{MAX_TRIGGER_COUNT}, got {samples_per_trigger!r}",
                field="samples_per_trigger", value=samples_per_trigger,
            )
        self.clock = clock
        self.timeout_s = timeout_s
        self.reset_on_connect = reset_on_connect
        self.samples_per_trigger = int(samples_per_trigger)
        self.on_overflow: OverflowPolicy = on_overflow
        self._initial = (range_a, nplc)
        self._link: TextLink = transport or VisaTransport(
            name,
            address,
            rm=rm,
            visa_library=visa_library,
            read_termination=read_termination,
            write_termination=write_termination,
            timeout_s=timeout_s,
        )
        self.range_a: float | None = None  # None = auto-range
        self.nplc = float(nplc)
        self.line_frequency = 60.0
        self._trigger_count: int | None = None

    # -- lifecycle --------------------------------------------------------------------------
    def _connect(self) -> None:
        self._link.open()

    def _close(self) -> None:
        self._link.close()

    def _setup(self) -> None:
        """Reset to a known state and apply the initial range and NPLC."""
        self._drain_errors()  # stale entries are not ours
        if self.reset_on_connect:
            self._link.write("*RST")
        self._trigger_count = 1 if self.reset_on_connect else None
        self._link.write("FORM:ELEM READ,UNIT,TIME,STAT")
        self._link.write("SYST:ZCH OFF")
        self._check_errors("reset")
        self.line_frequency = self._query_line_frequency()
        range_a, nplc = self._initial
        self.configure(range_a=range_a, nplc=nplc)

    def identify(self) -> Identity:
        with self.lock:
            reply = self._link.query("*IDN?").strip()
        parts = [p.strip() for p in reply.split(",")]
        model = parts[1] if len(parts) >= 2 else ""
        if len(parts) < 4 or "KEITHLEY" not in parts[0].upper() or not any(
            m in model for m in self.MODELS
        ):
            raise ProtocolError(
                f"*IDN? answered {reply[:100]!r}; expected a Keithley "
                f"{' or '.join(self.MODELS)}",
                instrument=self.name, address=self.address,
                hint="check the address and the driver name in the bench file",
            )
        return Identity(vendor=parts[0], model=model, serial=parts[2], firmware=parts[3])

    def status(self) -> InstrumentStatus:
        try:
            zch = self._query_bool("SYST:ZCH?")
        except BenchError as exc:
            return InstrumentStatus(ok=False, state="unreachable", detail={"error": str(exc)})
        return InstrumentStatus(
            ok=True, state="zero-check" if zch else "measuring",
            detail={"range_a": self.range_a, "nplc": self.nplc},
        )

    def safe(self) -> None:
        """Zero check on: the input is shunted, which protects it while nothing is measured."""
        try:
            with self.lock:
                self._link.write("SYST:ZCH ON")
        except BenchError:
            pass

    # -- configuration ----------------------------------------------------------------------
    def configure(self, *, range_a: float | None = None, nplc: float | None = None) -> None:
        """Fixed range (snapped up to a standard range) or auto-range (None); NPLC if given."""
        if range_a is not None:
            try:
                snapped = range_for(float(range_a))
            except ValueError:
                raise ConfigurationError(
                    f"range {range_a!r} A is outside the 2 nA ... 20 mA ranges",
                    field="range_a", value=range_a,
                ) from None
        if nplc is not None and not (
            math.isfinite(float(nplc)) and NPLC_MIN <= float(nplc) <= NPLC_MAX
        ):
            raise ConfigurationError(
                f"nplc {nplc!r} is outside {NPLC_MIN} ... {NPLC_MAX} line cycles",
                field="nplc", value=nplc,
            )
        with self.lock:
            if range_a is None:
                self._link.write("CURR:RANG:AUTO ON")
            else:
                self._write_range(snapped)
            if nplc is not None:
                self._link.write(f"CURR:NPLC {float(nplc):.2f}")
            self._check_errors("configure")
            self.range_a = None if range_a is None else snapped
            if nplc is not None:
                self.nplc = float(nplc)

    def zero_correct(self) -> None:
        """The documented procedure: zero check, lowest range, acquire, correct, restore."""
        with self.lock:
            self._link.write("SYST:ZCH ON")
            self._link.write(f"CURR:RANG {RANGES_A[0]:.1E}")
            self._set_trigger_count(1)
            self._link.write("INIT")
            self._link.write("SYST:ZCOR:ACQ")
            self._link.write("SYST:ZCOR ON")
            if self.range_a is None:
                self._link.write("CURR:RANG:AUTO ON")
            else:
                self._write_range(self.range_a)
            self._link.write("SYST:ZCH OFF")
            self._check_errors("zero correction")

    # -- measurement ------------------------------------------------------------------------
    def read(self, n: int = 1) -> RadiometerReading:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ConfigurationError(f"read needs n >= 1 samples, got {n!r}", field="n", value=n)
        with self.lock:
            while True:
                t0 = self.clock.time()
                samples = self._take(int(n))
                if any(s.invalid for s in samples):
                    raise MeasurementError(
                        "the instrument returned invalid data (+9.91E37, its NaN)",
                        instrument=self.name, address=self.address,
                        hint="check the input connection and zero correction",
                    )
                overflow = any(s.overflow for s in samples)
                if not overflow:
                    break
                if (
                    self.on_overflow == "range_up"
                    and self.range_a is not None
                    and self.range_a < RANGES_A[-1]
                ):
                    self.configure(range_a=RANGES_A[RANGES_A.index(self.range_a) + 1])
                    continue
                if self.on_overflow != "return":
                    where = "auto-range" if self.range_a is None else f"{self.range_a:.0e} A range"
                    raise RadiometerOverflow(
                        f"reading overflowed the {where} (+9.9E37)",
                        instrument=self.name, address=self.address,
                        hint="use a higher range or auto-range, or reduce the light",
                    )
                break
        good = np.array([s.current for s in samples if not s.overflow], dtype=float)
        mean = float(good.mean()) if good.size else math.nan
        std = float(good.std(ddof=1)) if good.size > 1 else (0.0 if good.size else math.nan)
        return RadiometerReading(
            mean=mean, std=std, n=len(samples), overflow=overflow, time=t0, range_a=self.range_a
        )

    def _take(self, n: int) -> list[Sample]:
        samples: list[Sample] = []
        while len(samples) < n:
            count = min(self.samples_per_trigger, n - len(samples))
            self._set_trigger_count(count)
            # integration plus ~3 ms conversion overhead per reading, twice for margin
            per = self.nplc / self.line_frequency + 0.003
            timeout = self.timeout_s + 2.0 * count * per
            reply = self._link.query("READ?", timeout_s=timeout)
            try:
                samples += parse_readings(reply, count)
            except ValueError as exc:
                raise ProtocolError(
                    f"READ? reply {reply[:80]!r} is not {count} readings of "
                    f"'<current>A,<time>,<status>': {exc}",
                    instrument=self.name, address=self.address,
                ) from None
        return samples

    # -- helpers ----------------------------------------------------------------------------
    def _write_range(self, range_a: float) -> None:
        self._link.write("CURR:RANG:AUTO OFF")
        self._link.write(f"CURR:RANG {range_a:.1E}")

    def _set_trigger_count(self, count: int) -> None:
        if count != self._trigger_count:
            self._link.write(f"TRIG:COUN {count:d}")
            self._check_errors("trigger count")
            self._trigger_count = count

    def _query_line_frequency(self) -> float:
        reply = self._link.query("SYST:LFR?")
        try:
            value = parse_number(reply)
        except ValueError:
            value = -1.0
        if value not in (50.0, 60.0):
            raise ProtocolError(
                f"SYST:LFR? answered {reply[:40]!r}, expected 50 or 60",
                instrument=self.name, address=self.address,
            )
        return value

    def _query_bool(self, command: str) -> bool:
        reply = self._link.query(command).strip()
        if reply.upper() in ("1", "ON"):
            return True
        if reply.upper() in ("0", "OFF"):
            return False
        raise ProtocolError(
            f"{command} answered {reply[:40]!r}, expected 0 or 1",
            instrument=self.name, address=self.address,
        )

    def _read_error(self) -> tuple[int, str]:
        reply = self._link.query("SYST:ERR?")
        try:
            return parse_error(reply)
        except ValueError:
            raise ProtocolError(
                f"SYST:ERR? answered {reply[:80]!r}, expected <code>,\"<message>\"",
                instrument=self.name, address=self.address,
            ) from None

    def _drain_errors(self) -> list[tuple[int, str]]:
        found = []
        for _ in range(MAX_ERROR_READS):
            code, message = self._read_error()
            if code == 0:
                return found
            found.append((code, message))
        raise ProtocolError(
            f"error queue still not empty after {MAX_ERROR_READS} reads",
            instrument=self.name, address=self.address,
        )

    def _check_errors(self, what: str) -> None:
        found = self._drain_errors()
        if found:
            listed = "; ".join(f'{c},"{m}"' for c, m in found)
            raise InstrumentFault(
                f"the instrument reported {listed} during {what}",
                code=found[0][0], instrument=self.name, address=self.address,
                hint="the command or a value was not accepted; see the SCPI error code",
            )


class Keithley6487(Keithley6485):
    """Keithley 6487: the 6485 plus a ±500 V voltage source (for biasing a photodiode)."""

    MODELS: ClassVar[tuple[str, ...]] = ("6487",)
    #: ``SOUR:VOLT`` amplitude bound and source ranges (Reference Manual, Table 14-5); the level
    #: "cannot be set above voltage source range", and ``*RST`` leaves the 10 V range
    MAX_VOLTS = 500.0
    SOURCE_RANGES: ClassVar[tuple[float, ...]] = (10.0, 50.0, 500.0)

    def set_voltage(self, volts: float) -> None:
        """Source level in volts: the smallest source range that holds it (``SOUR:VOLT:RANG``),
        then the level (``SOUR:VOLT``); the output state is unchanged. The 50 V and 500 V ranges
        always need the interlock closed (the instrument then refuses to operate otherwise)."""
        v = float(volts)
        if not (math.isfinite(v) and abs(v) <= self.MAX_VOLTS):
            raise ConfigurationError(
                f"voltage {volts!r} V is outside ±{self.MAX_VOLTS:g} V", field="volts", value=volts
            )
        source_range = next(r for r in self.SOURCE_RANGES if abs(v) <= r)
        with self.lock:
            self._link.write(f"SOUR:VOLT:RANG {source_range:g}")
            self._link.write(f"SOUR:VOLT {v:.4f}")
            self._check_errors("voltage level")

    def output(self, on: bool) -> None:
        """Switch the voltage source output (``SOUR:VOLT:STAT ON|OFF``)."""
        with self.lock:
            self._link.write(f"SOUR:VOLT:STAT {'ON' if on else 'OFF'}")
            self._check_errors("voltage output")

    def safe(self) -> None:
        try:
            with self.lock:
                self._link.write("SOUR:VOLT:STAT OFF")
        except BenchError:
            pass
        super().safe()
