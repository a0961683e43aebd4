"""Newport ESP301 motion controller driving the detector's rotary axis (role: RotationStage).

Wire protocol (ASCII; commands end with CR, replies with CR LF — ESP300-series manual 3-7; sources:
``bsdf_instrument/docs/drivers_esp301_keithley.md``).
``{axis}{MNEMONIC}{param}`` with two-letter mnemonics, ``?`` for queries. The driver sends

============  ==========================  =================================================
operation     bytes (axis 1)              reply
============  ==========================  =================================================
identify      ``VE?``                     firmware string, e.g. ``ESP301 Version 3.0.1 6/1/99`` [U]
units         ``1SN7``                    none (7 = degrees; radians only at our boundary)
enable        ``1MO``                     none
home          ``1OR<mode>``               none; then ``1MD?`` until ``1``
move          ``1PA<deg:.4f>``            none; then ``1MD?`` until ``1``
position      ``1TP?``                    degrees (``1TP`` without ``?`` also occurs in drivers)
motion done   ``1MD?``                    ``1`` done, ``0`` moving
stop / abort  ``1ST`` / ``1AB``           none
errors        ``TB?``                     ``<code>, <timestamp>, <message>``; code 0 = none
============  ==========================  =================================================

``TB?`` is read after every command; a non-zero code raises: axis errors are ``axis*100 + nn``
(03 following error → :class:`MotionError`, 04–07 hardware/software limits →
:class:`LimitViolation`, others → :class:`InstrumentFault`), general errors (< 100) →
:class:`InstrumentFault`. Every raised error carries ``.code``.

Serial (ASRL) resources get ``baud_rate`` (bench file ``options.baud_rate``, default 19200), 8N1,
RTS/CTS; a serial-over-TCP converter is a ``TCPIP0::host::port::SOCKET`` address with the same
framing.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass
from typing import Any

from pyvisa import constants as visa_constants

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import (
    BenchError,
    ConfigurationError,
    InstrumentError,
    InstrumentFault,
    LimitViolation,
    MotionError,
    MotionTimeout,
    ProtocolError,
)
from drivers.interfaces import Identity, InstrumentStatus, RotationStage
from drivers.registry import DriverFactoryMixin
from drivers.transport import TextLink, VisaTransport, parse_number

WRITE_TERMINATION = "\r"
READ_TERMINATION = "\r\n"  # "responses ... are always terminated by a carriage return/line feed"
UNITS_DEGREES = 7
DEFAULT_BAUD = 19200
#: baud rates of the ESP301's RS-232 port and USB virtual COM port [U: the manual's list]
BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 921600)
#: serial settings of the ESP301 RS-232 port (LabVIEW driver: 19200-8N1, RTS/CTS)
SERIAL_SETTINGS: dict[str, Any] = {
    "baud_rate": DEFAULT_BAUD,
    "data_bits": 8,
    "parity": visa_constants.Parity.none,
    "stop_bits": visa_constants.StopBits.one,
    "flow_control": visa_constants.ControlFlow.rts_cts,
}
#: axis error suffixes (code % 100) that mean a limit was hit or would be crossed
LIMIT_ERRORS = {4: "+ hardware limit", 5: "- hardware limit", 6: "+ software limit",
                7: "- software limit"}
FOLLOWING_ERROR = 3
MAX_ERROR_READS = 32

_TB_RE = re.compile(r"^\s*(\d+)\s*,\s*([^,]*?)\s*,\s*(.*?)\s*$")

@dataclass(frozen=True)
class ControllerError:
    """One entry of the ESP301 error buffer (``TB?``)."""

    code: int
    timestamp: str
    message: str

    @property
    def axis(self) -> int | None:
        return self.code // 100 if self.code >= 100 else None

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


def parse_error_reply(reply: str) -> ControllerError:
    """Parse ``TB?``'s ``code, timestamp, message``; ProtocolError-free callers get ValueError."""
    m = _TB_RE.match(reply)
    if not m:
        raise ValueError(f"not a TB? reply: {reply!r}")
    return ControllerError(int(m.group(1)), m.group(2), m.group(3))


class ESP301Stage(DriverFactoryMixin, RotationStage):
    """One rotary axis of a Newport ESP301, angles in radians at the interface.

    ``limits_rad`` (lo, hi) are checked before sending and written to the controller's software
    limits (``SL``/``SR``); ``velocity_deg_s`` / ``acceleration_deg_s2`` are sent at connect when
    given. ``baud_rate`` is the serial speed of ``ASRL`` addresses (the controller's setting).
    ``transport`` replaces the VISA wire (tests).
    """

    def __init__(
        self,
        name: str,
        address: str,
        *,
        axis: int = 1,
        visa_library: str = "@py",
        rm: Any = None,
        clock: Clock = SYSTEM_CLOCK,
        timeout_s: float = 2.0,
        move_timeout_s: float = 120.0,
        home_timeout_s: float = 180.0,
        poll_interval_s: float = 0.05,
        home_mode: int = 1,
        tolerance_rad: float = math.radians(0.01),
        limits_rad: tuple[float, float] | None = None,
        velocity_deg_s: float | None = None,
        acceleration_deg_s2: float | None = None,
        enable_on_connect: bool = True,
        baud_rate: int = DEFAULT_BAUD,
        transport: TextLink | None = None,
    ) -> None:
        super().__init__(name, address)
        if isinstance(baud_rate, bool) or baud_rate not in BAUD_RATES:
            raise ConfigurationError(
                f"ESP301 baud_rate must be one of {', '.join(map(str, BAUD_RATES))}, "
                f"got {baud_rate!r}", field="baud_rate", value=baud_rate,
            )
        if not 1 <= int(axis) <= 3:
            raise ConfigurationError(
                f"ESP301 axis must be 1, 2 or 3, got {axis!r}", field="axis", value=axis
            )
        if limits_rad is not None:
            lo, hi = (float(v) for v in limits_rad)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ConfigurationError(
                    f"limits_rad must be finite (lo, hi) with lo < hi, got {limits_rad!r}",
                    field="limits_rad", value=limits_rad,
                )
            limits_rad = (lo, hi)
        if home_mode not in range(7):
            raise ConfigurationError(
                f"ESP301 home_mode must be 0..6, got {home_mode!r}", field="home_mode",
                value=home_mode,
            )
        self.axis = int(axis)
        self.clock = clock
        self.move_timeout_s = move_timeout_s
        self.home_timeout_s = home_timeout_s
        self.poll_interval_s = poll_interval_s
        self.home_mode = home_mode
        self.tolerance_rad = tolerance_rad
        self.limits_rad = limits_rad
        self.velocity_deg_s = velocity_deg_s
        self.acceleration_deg_s2 = acceleration_deg_s2
        self.enable_on_connect = enable_on_connect
        self._link: TextLink = transport or VisaTransport(
            name,
            address,
            rm=rm,
            visa_library=visa_library,
            read_termination=READ_TERMINATION,
            write_termination=WRITE_TERMINATION,
            timeout_s=timeout_s,
            serial=({**SERIAL_SETTINGS, "baud_rate": int(baud_rate)}
                    if address.upper().startswith("ASRL") else None),
        )
        self._target_rad: float | None = None

    # -- lifecycle --------------------------------------------------------------------------
    def _connect(self) -> None:
        self._link.open()

    def _close(self) -> None:
        self._link.close()

    def _setup(self) -> None:
        """Clear stale errors, set degrees, limits, speed and enable the axis."""
        self.errors()  # stale entries from before we connected are not ours
        self._command(f"{self.axis}SN{UNITS_DEGREES}")
        if self.limits_rad is not None:
            lo, hi = (math.degrees(v) for v in self.limits_rad)
            self._command(f"{self.axis}SL{lo:.4f}")
            self._command(f"{self.axis}SR{hi:.4f}")
        if self.velocity_deg_s is not None:
            vel = self._positive(self.velocity_deg_s, "velocity_deg_s")
            self._command(f"{self.axis}VA{vel:.4f}")
        if self.acceleration_deg_s2 is not None:
            acc = self._positive(self.acceleration_deg_s2, "acceleration_deg_s2")
            self._command(f"{self.axis}AC{acc:.4f}")
            self._command(f"{self.axis}AG{acc:.4f}")
        if self.enable_on_connect:
            self._command(f"{self.axis}MO")

    def identify(self) -> Identity:
        with self.lock:
            reply = self._link.query("VE?").strip()
        # e.g. "ESP301 Version 3.0.1 6/1/99" [U: layout from one public simulator]
        if not reply or not reply.isprintable() or "ESP" not in reply.upper():
            raise ProtocolError(
                f"VE? answered {reply[:80]!r}, not an ESP controller version string",
                instrument=self.name, address=self.address,
                hint="check that the address points to the ESP301 and the baud rate is 19200",
            )
        model, _, firmware = reply.partition(" ")
        return Identity(vendor="Newport", model=model, firmware=firmware.strip())

    def status(self) -> InstrumentStatus:
        try:
            moving = self.is_moving()
            pos = self.position()
        except BenchError as exc:
            return InstrumentStatus(ok=False, state="unreachable", detail={"error": str(exc)})
        return InstrumentStatus(
            ok=True, state="moving" if moving else "idle",
            detail={"position_rad": pos, "axis": self.axis},
        )

    # -- motion -----------------------------------------------------------------------------
    def home(self) -> None:
        """Run the home search (``OR``) and wait until the axis is done."""
        with self.lock:
            self._command(f"{self.axis}OR{self.home_mode}")
            self._wait_done(self.home_timeout_s, what="home search")
            self._target_rad = None

    def move_to(self, angle: float, *, wait: bool = True, timeout: float | None = None) -> float:
        angle = float(angle)
        if not math.isfinite(angle):
            raise LimitViolation(
                f"refusing to move to a non-finite angle {angle!r} rad; nothing was moved",
                instrument=self.name, address=self.address,
            )
        if self.limits_rad is not None and not self.limits_rad[0] <= angle <= self.limits_rad[1]:
            lo, hi = self.limits_rad
            raise LimitViolation(
                f"angle {angle:.6f} rad is outside the limits [{lo:.6f}, {hi:.6f}] rad; "
                "nothing was moved",
                instrument=self.name, address=self.address,
                hint="change limits_rad in the bench file if the stage really allows it",
            )
        with self.lock:
            self._command(f"{self.axis}PA{math.degrees(angle):.4f}")
            self._target_rad = angle
            if not wait:
                return angle
            return self.wait(timeout)

    def position(self) -> float:
        with self.lock:
            return math.radians(self._query_number(f"{self.axis}TP?"))

    def is_moving(self) -> bool:
        with self.lock:
            reply = self._link.query(f"{self.axis}MD?").strip()
        if reply not in ("0", "1"):
            raise ProtocolError(
                f"{self.axis}MD? answered {reply[:80]!r}, expected 0 or 1",
                instrument=self.name, address=self.address,
            )
        return reply == "0"

    def wait(self, timeout: float | None = None) -> float:
        """``MD?`` until the axis is done; the settled position, refused (MotionError) when it
        is off the last target by more than ``tolerance_rad`` (a stopped or stalled move)."""
        with self.lock:
            pos = self._wait_done(timeout or self.move_timeout_s, what="move")
            angle = self._target_rad
            if angle is not None and abs(pos - angle) > self.tolerance_rad:
                raise MotionError(
                    f"axis {self.axis} settled at {pos:.6f} rad, {pos - angle:+.2e} rad from the "
                    f"target {angle:.6f} rad (tolerance {self.tolerance_rad:.1e})",
                    instrument=self.name, address=self.address,
                    hint="the move was stopped or the stage stalls; check it and home again",
                )
            return pos

    def stop(self) -> None:
        """Decelerated stop (``ST``)."""
        with self.lock:
            self._target_rad = None  # a stopped move has no target to settle on
            self._command(f"{self.axis}ST")

    def abort(self) -> None:
        """Immediate abort (``AB``): no deceleration, use only when stopping is not enough."""
        with self.lock:
            self._target_rad = None
            self._command(f"{self.axis}AB")

    def errors(self) -> list[str]:
        """Read the error buffer until it reports code 0; return the entries as text."""
        found: list[str] = []
        with self.lock:
            for _ in range(MAX_ERROR_READS):
                entry = self._read_error()
                if entry.code == 0:
                    return found
                found.append(str(entry))
        raise ProtocolError(
            f"error buffer still not empty after {MAX_ERROR_READS} reads",
            instrument=self.name, address=self.address,
        )

    # -- helpers ----------------------------------------------------------------------------
    def _wait_done(self, timeout: float, *, what: str) -> float:
        deadline = self.clock.monotonic() + timeout
        while self.is_moving():
            if self.clock.monotonic() > deadline:
                self._stop_quietly()
                raise MotionTimeout(
                    f"{what} of axis {self.axis} not done after {timeout:g} s; stopped it",
                    instrument=self.name, address=self.address,
                    hint="check the stage for a blockage, or raise move_timeout_s",
                )
            self.clock.sleep(self.poll_interval_s)
        self._check_errors()
        return self.position()

    def _stop_quietly(self) -> None:
        with contextlib.suppress(BenchError):
            self._link.write(f"{self.axis}ST")

    def _command(self, command: str) -> None:
        """Send a command without reply, then read ``TB?`` and raise on an error."""
        self._link.write(command)
        self._check_errors(after=command)

    def _check_errors(self, after: str | None = None) -> None:
        entry = self._read_error()
        if entry.code != 0:
            raise self._error_for(entry, after)

    def _read_error(self) -> ControllerError:
        reply = self._link.query("TB?")
        try:
            return parse_error_reply(reply)
        except ValueError:
            raise ProtocolError(
                f"TB? answered {reply[:80]!r}, expected 'code, timestamp, message'",
                instrument=self.name, address=self.address,
            ) from None

    def _query_number(self, command: str) -> float:
        reply = self._link.query(command)
        try:
            return parse_number(reply)
        except ValueError:
            raise ProtocolError(
                f"{command} answered {reply[:80]!r}, expected a finite number",
                instrument=self.name, address=self.address,
            ) from None

    def _error_for(self, entry: ControllerError, after: str | None) -> InstrumentError:
        ctx = f" after {after!r}" if after else ""
        text = f"controller error {entry.code} ({entry.message}){ctx}"
        kw: dict[str, Any] = {"instrument": self.name, "address": self.address}
        exc: InstrumentError
        nn = entry.code % 100
        if entry.axis is not None and nn == FOLLOWING_ERROR:
            exc = MotionError(text + "; the axis stopped", hint="check the stage for a blockage, "
                              "then enable (MO) and home it again", **kw)
        elif entry.axis is not None and nn in LIMIT_ERRORS:
            exc = LimitViolation(text + f"; {LIMIT_ERRORS[nn]}", hint="move back inside the "
                                 "limits; check limits_rad and the stage's switches", **kw)
        else:
            exc = InstrumentFault(text, code=entry.code, **kw)
        exc.code = entry.code  # type: ignore[attr-defined]
        return exc

    def _positive(self, value: float, field: str) -> float:
        v = float(value)
        if not (math.isfinite(v) and v > 0):
            raise ConfigurationError(
                f"{field} must be > 0, got {value!r}", field=field, value=value
            )
        return v
