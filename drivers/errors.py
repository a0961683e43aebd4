"""The project's exception tree, rooted in :class:`BenchError`.

Every failure that reaches a user is one of these, with a message that says what happened, where
(instrument and address, or file, line and field) and what to do. Raw transport exceptions
(``pyvisa.errors.VisaIOError``, ``OSError``, ``socket.timeout``) never escape a driver.
"""

from __future__ import annotations


class BenchError(Exception):
    """Base of every error the bench reports.

    ``hint`` is the operator's next step; it is appended to the message.
    """

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        self.message = message
        self.hint = hint
        super().__init__(f"{message} ({hint})" if hint else message)


# --- configuration --------------------------------------------------------------------------
class ConfigurationError(BenchError):
    """A bench file, sequence file or command-line value is invalid.

    ``file``, ``line`` and ``field`` locate the problem where known; ``value`` is what was given.
    """

    def __init__(
        self,
        message: str,
        *,
        file: str | None = None,
        line: int | None = None,
        field: str | None = None,
        value: object = None,
        hint: str | None = None,
    ) -> None:
        self.file = file
        self.line = line
        self.field = field
        self.value = value
        where = ""
        if file is not None:
            where = f"{file}:{line}: " if line is not None else f"{file}: "
        if field is not None:
            where += f"{field}: "
        super().__init__(where + message, hint=hint)


# --- instruments and transports -------------------------------------------------------------
class InstrumentError(BenchError):
    """Something went wrong talking to, or inside, one instrument."""

    def __init__(
        self,
        message: str,
        *,
        instrument: str | None = None,
        address: str | None = None,
        hint: str | None = None,
    ) -> None:
        self.instrument = instrument
        self.address = address
        prefix = ""
        if instrument is not None:
            prefix = f"{instrument}"
            if address:
                prefix += f" at {address}"
            prefix += ": "
        super().__init__(prefix + message, hint=hint)


class TransportError(InstrumentError):
    """The connection failed: refused, dropped, broken pipe, VISA I/O error."""


class InstrumentTimeout(TransportError):
    """The instrument did not answer within its timeout."""


class ProtocolError(InstrumentError):
    """A reply was malformed, truncated, oversized, NaN or otherwise not what the protocol says."""


class InstrumentFault(InstrumentError):
    """The instrument reported an error of its own (an error-queue entry, a status code)."""

    def __init__(self, message: str, *, code: int | str | None = None, **kwargs: object) -> None:
        self.code = code
        super().__init__(message, **kwargs)  # type: ignore[arg-type]


# --- motion and safety ----------------------------------------------------------------------
class MotionError(InstrumentError):
    """A commanded motion did not complete as asked."""


class MotionTimeout(MotionError):
    """A motion did not settle within its timeout."""


class SafetyError(MotionError):
    """A safety function stopped motion or refused it."""


class ProtectiveStop(SafetyError):
    """The robot controller is in a protective (or emergency) stop; needs an operator action."""


class LimitViolation(SafetyError):
    """A commanded pose or angle is outside the configured limits; nothing was moved."""


# --- measurement ----------------------------------------------------------------------------
class MeasurementError(InstrumentError):
    """A measurement could not be taken or is not valid."""


class BeamBroken(MeasurementError):
    """The laser tracker lost the beam to the reflector during or before a measurement."""


class RadiometerOverflow(MeasurementError):
    """The radiometer reading overflowed its range (Keithley +9.9E37)."""


# --- calibration ----------------------------------------------------------------------------
class CalibrationError(BenchError):
    """A calibration or compensation table is missing, stale, mismatched or did not converge."""
