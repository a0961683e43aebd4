"""UR Dashboard server client (TCP 29999, ASCII, one line per command and per reply).

Replies [V: UR Client Library ``dashboard_client_implementation_g5.cpp``; refusal texts from
public clients]: the server greets with ``Connected: Universal Robots Dashboard Server``;
``PolyscopeVersion`` → ``URSoftware <version> (<date>)``; ``get serial number`` → the serial
(``20…`` on e-Series); ``robotmode`` → ``Robotmode: <MODE>``; ``safetymode`` →
``Safetymode: <MODE>``; ``safetystatus`` → ``Safetystatus: <MODE>``; ``power on`` → ``Powering
on``; ``brake release`` → ``Brake releasing``; ``unlock protective stop`` → ``Protective stop
releasing``; ``close safety popup`` → ``closing safety popup``; ``stop`` → ``Stopped``.

A reply that is well-formed text but not the expected one (``Not in remote control``, ``Cannot
unlock protective stop until 5s after occurrence...``) is the controller refusing: it raises
:class:`~drivers.errors.InstrumentFault` with the reply as ``code``. Unprintable, empty or
oversized replies raise :class:`~drivers.errors.ProtocolError`.
"""

from __future__ import annotations

import re
from enum import IntEnum

from drivers.errors import InstrumentFault, ProtocolError
from drivers.transport import TextLink

BANNER = "Connected: Universal Robots Dashboard Server"
MAX_REPLY_CHARS = 512


class RobotMode(IntEnum):
    """``robot_mode`` (RTDE) and Dashboard ``robotmode`` names [V: ur/datatypes.h]."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """``safety_mode`` (RTDE) and Dashboard ``safetymode``/``safetystatus`` [V: ur/datatypes.h]."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


#: safety modes in which the arm may move
MOVABLE_SAFETY_MODES = frozenset({SafetyMode.NORMAL, SafetyMode.REDUCED})


def safety_mode_name(value: int) -> str:
    try:
        return SafetyMode(value).name
    except ValueError:
        return f"SAFETY_MODE_{value}"


def robot_mode_name(value: int) -> str:
    try:
        return RobotMode(value).name
    except ValueError:
        return f"ROBOT_MODE_{value}"


_VERSION = re.compile(r"^URSoftware\s+(?P<version>\d+(?:\.\d+)*)(?:\s.*)?$")
_SERIAL = re.compile(r"^(?P<serial>\d{6,})$")
_MODE = re.compile(r"^(?P<key>Robotmode|Safetymode|Safetystatus):\s*(?P<mode>[A-Z_0-9]+)$")


class DashboardClient:
    """Commands of the Dashboard server, each checked against its documented reply."""

    def __init__(self, link: TextLink, *, name: str = "ur-dashboard", address: str = "") -> None:
        self.link = link
        self.name = name
        self.address = address

    # -- framing ----------------------------------------------------------------------------
    def _clean(self, reply: str, command: str) -> str:
        text = reply.strip("\r\n")
        if len(text) > MAX_REPLY_CHARS:
            raise ProtocolError(
                f"reply to {command!r} is {len(text)} characters (limit {MAX_REPLY_CHARS})",
                instrument=self.name, address=self.address,
            )
        if not text or not text.isprintable():
            raise ProtocolError(
                f"empty or unprintable reply {reply[:60]!r} to {command!r}",
                instrument=self.name, address=self.address,
                hint="the Dashboard server answers one text line per command",
            )
        return text

    def query(self, command: str) -> str:
        return self._clean(self.link.query(command), command)

    def read_banner(self) -> str:
        """Read and check the greeting line sent on connect."""
        text = self._clean(self.link.read(), "<connect>")
        if text != BANNER:
            raise ProtocolError(
                f"expected the banner {BANNER!r}, got {text!r}",
                instrument=self.name, address=self.address,
                hint="is this a UR Dashboard server (port 29999)?",
            )
        return text

    def _expect(self, command: str, expected: str) -> str:
        text = self.query(command)
        if text != expected:
            raise InstrumentFault(
                f"{command!r} refused: {text!r} (expected {expected!r})",
                code=text, instrument=self.name, address=self.address,
                hint="check the teach pendant (remote control mode, popups, safety state)",
            )
        return text

    # -- identify ---------------------------------------------------------------------------
    def polyscope_version(self) -> str:
        """The software version number, e.g. ``5.11.1.108318``."""
        text = self.query("PolyscopeVersion")
        m = _VERSION.match(text)
        if not m:
            raise ProtocolError(
                f"PolyscopeVersion reply {text!r} is not 'URSoftware <version> ...'",
                instrument=self.name, address=self.address,
            )
        return m.group("version")

    def serial_number(self) -> str:
        text = self.query("get serial number")
        m = _SERIAL.match(text)
        if not m:
            raise ProtocolError(
                f"serial-number reply {text!r} is not a digit string",
                instrument=self.name, address=self.address,
            )
        return m.group("serial")

    # -- state ------------------------------------------------------------------------------
    def _mode(self, command: str, key: str) -> str:
        text = self.query(command)
        m = _MODE.match(text)
        if not m or m.group("key") != key:
            raise ProtocolError(
                f"{command!r} reply {text!r} is not '{key}: <MODE>'",
                instrument=self.name, address=self.address,
            )
        return m.group("mode")

    def robot_mode(self) -> RobotMode:
        mode = self._mode("robotmode", "Robotmode")
        try:
            return RobotMode[mode]
        except KeyError as exc:
            raise ProtocolError(
                f"unknown robot mode {mode!r}", instrument=self.name, address=self.address
            ) from exc

    def safety_mode(self) -> str:
        return self._mode("safetymode", "Safetymode")

    def safety_status(self) -> str:
        """The e-Series (>= 5.4) safety status name, e.g. ``NORMAL``, ``PROTECTIVE_STOP``."""
        return self._mode("safetystatus", "Safetystatus")

    def is_in_remote_control(self) -> bool | None:
        """``is in remote control`` (PolyScope >= 5.6): True or False; None when the controller
        does not know the command (older software answers ``could not understand``)."""
        text = self.query("is in remote control").strip()
        if text.lower() in ("true", "false"):
            return text.lower() == "true"
        if text.lower().startswith("could not understand"):
            return None
        raise ProtocolError(
            f"'is in remote control' reply {text!r} is not 'true' or 'false'",
            instrument=self.name, address=self.address,
        )

    # -- actions ----------------------------------------------------------------------------
    def power_on(self) -> None:
        self._expect("power on", "Powering on")

    def brake_release(self) -> None:
        self._expect("brake release", "Brake releasing")

    def unlock_protective_stop(self) -> None:
        self._expect("unlock protective stop", "Protective stop releasing")

    def close_safety_popup(self) -> None:
        self._expect("close safety popup", "closing safety popup")

    def stop(self) -> None:
        self._expect("stop", "Stopped")
