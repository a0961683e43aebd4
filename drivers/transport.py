"""One pyvisa resource per instrument, with explicit terminations, timeouts and error mapping.

Every driver talks to its wire through a :class:`VisaTransport`. It owns the resource (never the
ResourceManager: that belongs to the caller, since closing one closes them all), serialises access
with a lock, limits reply sizes, and turns every ``VisaIOError`` / ``OSError`` into a
:class:`~drivers.errors.TransportError` (or :class:`~drivers.errors.InstrumentTimeout`) that names
the instrument and its address.

The same driver code runs against real hardware (``@py`` or NI-VISA), the packaged pyvisa-sim files
(``<file>@sim``) and the loopback emulators (``TCPIP0::127.0.0.1::<port>::SOCKET``).
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
from collections.abc import Iterator
from typing import Any, Protocol

import pyvisa
import pyvisa.constants
from pyvisa.errors import VisaIOError

from drivers.errors import InstrumentTimeout, ProtocolError, TransportError

DEFAULT_MAX_REPLY_BYTES = 64 * 1024

_NUMBER_RE = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


class TextLink(Protocol):
    """What a text-protocol driver needs from its wire: a VisaTransport, or a scripted fake."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def write(self, command: str) -> None: ...

    def read(self) -> str: ...

    def query(self, command: str, *, timeout_s: float | None = None) -> str: ...


def parse_number(reply: str) -> float:
    """A finite decimal number from an instrument reply, else ValueError.

    Stricter than ``float()``: no 'nan', 'inf', hex, underscores or empty strings, which an
    instrument never sends and a corrupted reply might.
    """
    text = reply.strip()
    if not _NUMBER_RE.match(text):
        raise ValueError(f"not a number: {reply!r}")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"not finite: {reply!r}")
    return value

_rm_lock = threading.Lock()
_default_rms: dict[str, pyvisa.ResourceManager] = {}


def resource_manager(visa_library: str = "@py") -> pyvisa.ResourceManager:
    """A process-wide ResourceManager per VISA library spec (``@py``, ``file.yaml@sim``, ...).

    pyvisa caches one RM per library anyway; this makes the sharing explicit so no driver closes
    an RM another driver still uses.
    """
    with _rm_lock:
        rm = _default_rms.get(visa_library)
        if rm is None:
            rm = pyvisa.ResourceManager(visa_library)
            _default_rms[visa_library] = rm
        return rm


class VisaTransport:
    """A text or binary link to one instrument through pyvisa.

    ``read_termination`` None means a binary link: use :meth:`write_raw` / :meth:`read_exact`.
    """

    def __init__(
        self,
        name: str,
        address: str,
        *,
        rm: pyvisa.ResourceManager | None = None,
        visa_library: str = "@py",
        read_termination: str | None = "\n",
        write_termination: str = "\n",
        timeout_s: float = 2.0,
        open_timeout_s: float = 2.0,
        encoding: str = "ascii",
        max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES,
        serial: dict[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.address = address
        self._rm = rm
        self._visa_library = visa_library
        self.read_termination = read_termination
        self.write_termination = write_termination
        self.timeout_s = timeout_s
        self.open_timeout_s = open_timeout_s
        self.encoding = encoding
        self.max_reply_bytes = max_reply_bytes
        self.serial = dict(serial or {})
        self.lock = threading.RLock()
        self._res: Any = None

    # -- lifecycle --------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._res is not None

    def open(self) -> None:
        """Open the resource. pyvisa-py (0.8) may return from ``open_resource`` on a TCP port
        that refuses the connection; the refusal then comes with the first write or read (as a
        TransportError naming ConnectionRefusedError) — which is why every driver identifies
        itself right after opening, inside ``connect()``."""
        with self.lock, self._mapped("open"):
            if self._res is not None:
                return
            rm = self._rm or resource_manager(self._visa_library)
            res = rm.open_resource(
                self.address, open_timeout=int(self.open_timeout_s * 1000)
            )
            res.timeout = int(self.timeout_s * 1000)
            res.encoding = self.encoding
            res.write_termination = self.write_termination
            res.read_termination = self.read_termination
            for key, value in self.serial.items():
                setattr(res, key, value)
            self._res = res

    def close(self) -> None:
        with self.lock:
            res, self._res = self._res, None
            if res is not None:
                with contextlib.suppress(Exception):
                    res.close()

    def reopen(self) -> None:
        """Close and open again (after a dropped connection)."""
        self.close()
        self.open()

    # -- text -------------------------------------------------------------------------------
    def write(self, command: str) -> None:
        with self.lock, self._mapped(f"write {command!r}"):
            self._require().write(command)

    def read(self) -> str:
        with self.lock, self._mapped("read"):
            reply = self._require().read()
            self._check_size(reply)
            return reply

    def query(self, command: str, *, timeout_s: float | None = None) -> str:
        """Write ``command`` and read one reply line (terminator stripped)."""
        with self.lock, self._mapped(f"query {command!r}"), self._timeout(timeout_s):
            res = self._require()
            res.write(command)
            reply = res.read()
            self._check_size(reply)
            return reply

    # -- binary -----------------------------------------------------------------------------
    def write_raw(self, data: bytes) -> None:
        with self.lock, self._mapped("write_raw"):
            self._require().write_raw(data)

    def read_exact(self, count: int, *, timeout_s: float | None = None) -> bytes:
        """Read exactly ``count`` bytes (binary framing)."""
        if count < 0 or count > self.max_reply_bytes:
            raise ProtocolError(
                f"refusing to read {count} bytes (limit {self.max_reply_bytes})",
                instrument=self.name,
                address=self.address,
            )
        with self.lock, self._mapped(f"read {count} bytes"), self._timeout(timeout_s):
            data = bytes(self._require().read_bytes(count)) if count else b""
            if len(data) != count:
                raise ProtocolError(
                    f"short read: {len(data)} of {count} bytes",
                    instrument=self.name,
                    address=self.address,
                )
            return data

    # -- helpers ----------------------------------------------------------------------------
    def _require(self) -> Any:
        if self._res is None:
            raise TransportError(
                "not connected", instrument=self.name, address=self.address,
                hint="call connect() first",
            )
        return self._res

    def _check_size(self, reply: str) -> None:
        if len(reply) > self.max_reply_bytes:
            raise ProtocolError(
                f"reply of {len(reply)} characters exceeds the {self.max_reply_bytes} limit",
                instrument=self.name,
                address=self.address,
            )

    @contextlib.contextmanager
    def _timeout(self, timeout_s: float | None) -> Iterator[None]:
        if timeout_s is None or self._res is None:
            yield
            return
        old = self._res.timeout
        self._res.timeout = int(timeout_s * 1000)
        try:
            yield
        finally:
            if self._res is not None:
                self._res.timeout = old

    @contextlib.contextmanager
    def _mapped(self, what: str) -> Iterator[None]:
        """Turn transport exceptions into ours, naming instrument, address and operation."""
        try:
            yield
        except VisaIOError as exc:
            if exc.error_code == pyvisa.constants.StatusCode.error_timeout:
                raise InstrumentTimeout(
                    f"no reply to {what} within {self.timeout_s:g} s",
                    instrument=self.name,
                    address=self.address,
                    hint="check the cable/connection and that the instrument is powered",
                ) from exc
            raise TransportError(
                f"VISA error during {what}: {exc.description}",
                instrument=self.name,
                address=self.address,
            ) from exc
        except UnicodeDecodeError as exc:
            raise ProtocolError(
                f"undecodable reply during {what}", instrument=self.name, address=self.address
            ) from exc
        except (OSError, ValueError) as exc:
            # OSError: refused, reset, broken pipe (pyvisa-py raises them raw); ValueError:
            # pyvisa-sim or pyvisa on a malformed resource name.
            raise TransportError(
                f"{type(exc).__name__} during {what}: {exc}",
                instrument=self.name,
                address=self.address,
                hint="check the address and that the instrument or emulator is running",
            ) from exc
