"""Structured logging of a run: JSON lines to ``<run_dir>/log.jsonl`` and a human console.

Our records (structlog) are rendered and written by the last processor of their chain, with no
stdlib round trip; foreign records (stdlib: pyvisa, transitions, drivers) come in through one root
handler and get the same keys. Both go to the same outputs: the JSON file (everything) and the
console (warnings and errors; with ``console_level=logging.INFO``, ``--verbose``, the info events
too: connections, state changes, the source reference), one line per event in human units without
logger names (:func:`console_line`). Each JSON line carries the same keys: ``timestamp`` (ISO, UTC),
``level``, ``event``, ``run_id``, ``phase``, ``field`` and ``instrument`` (null when they do not
apply), plus the event's own data.

Context (run id, phase, field, instrument) travels in :mod:`contextvars`, which do not propagate to
new threads (Python 3.11); :func:`start_thread` runs a target in a copy of the caller's context,
and records from threads that never saw the context still get the active run's id from
:func:`_standard_keys`. numpy values, paths, datetimes and sets are made JSON-safe by
:func:`json_default` rather than rendered with ``repr``.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime as _dt
import enum
import errno
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import structlog

from bsdf_instrument.store import open_run_file

LOG_FILE = "log.jsonl"
STANDARD_KEYS = ("run_id", "phase", "field", "instrument")
_QUIET_LOGGERS = ("pyvisa", "pyvisa_py", "pyvisa_sim", "transitions", "matplotlib", "PIL")

_active_run_id: str | None = None
_configured = False
_config_lock = threading.Lock()


def json_default(obj: object) -> object:
    """JSON fallback for the types a bench logs: numpy scalars/arrays, paths, datetimes, enums."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
        return obj.isoformat()
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    if isinstance(obj, BaseException):
        return f"{type(obj).__name__}: {obj}"
    return repr(obj)


def _standard_keys(
    _logger: object, _name: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """Give every record the standard keys; fall back to the active run id for foreign threads."""
    if event_dict.get("run_id") is None and _active_run_id is not None:
        event_dict["run_id"] = _active_run_id
    for key in STANDARD_KEYS:
        event_dict.setdefault(key, None)
    return event_dict


_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "warn": logging.WARNING, "error": logging.ERROR, "exception": logging.ERROR,
           "critical": logging.CRITICAL, "fatal": logging.CRITICAL}
_STAMP_SECOND: tuple[int, str] = (-1, "")  # the last whole second formatted, and its text


def _timestamp(_logger: object, _name: str, event_dict: MutableMapping[str, Any]
               ) -> MutableMapping[str, Any]:
    """``timestamp``: UTC ISO 8601 with microseconds and ``Z``, as structlog's
    ``TimeStamper(fmt="iso", utc=True)`` writes it (no fraction when it is zero), with the
    date and time of day formatted once per second (~5 µs against ~30 µs a record)."""
    global _STAMP_SECOND
    ns = time.time_ns()
    sec, us = divmod(ns // 1000, 1_000_000)
    last, text = _STAMP_SECOND
    if sec != last:
        text = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(sec))
        _STAMP_SECOND = (sec, text)
    event_dict["timestamp"] = f"{text}.{us:06d}Z" if us else f"{text}Z"
    return event_dict


class _Output:
    """One destination of a run's records: a stream, the lowest level it takes, its renderer.

    Each record is rendered from its own copy of the event dict (renderers pop keys) and written
    and flushed under the output's lock, so lines from several threads never interleave and a
    crash loses at most the line being written. Writing never raises: a log that cannot be
    written must not stop the run, nor the safing of the instruments (a console that is gone,
    SIGHUP or a closed pipe, is dropped).
    """

    __slots__ = ("_lock", "_render", "_stream", "level")

    def __init__(self, stream: IO[str] | None, level: int,
                 render: Callable[[MutableMapping[str, Any]], str]) -> None:
        self._stream = stream  # None: sys.stderr at the time of writing
        self.level = level
        self._render = render
        self._lock = threading.Lock()

    def write(self, event_dict: MutableMapping[str, Any], level: int = logging.INFO) -> None:
        try:
            line = self._render(dict(event_dict))
            if not line:
                return
            stream = self._stream if self._stream is not None else sys.stderr
            with self._lock:
                stream.write(line + "\n")
                stream.flush()
        except Exception:  # nowhere left to report it
            pass


class _FileOutput:
    """The run's JSON-lines file, written line by line (unbuffered, appending).

    When a write fails (disk full, I/O error, quota) the file is cut back to its last whole line,
    one notice goes to stderr, and from then on the records this file would have taken go to
    ``fallback`` (warnings and errors on stderr) instead: the run goes on and a person still sees
    what matters. The file is not tried again (a disk with a little room left would otherwise take
    every other line)."""

    __slots__ = ("_fallback", "_file", "_lock", "_path", "_size", "failed", "level")

    def __init__(self, file: Any, path: Path, fallback: _Output | None) -> None:
        self._file = file
        self._path = path
        self._fallback = fallback
        self.level = logging.DEBUG
        self._lock = threading.Lock()
        self.failed: OSError | None = None
        try:
            self._size = os.fstat(file.fileno()).st_size
        except (OSError, AttributeError, ValueError):
            self._size = None

    def write(self, event_dict: MutableMapping[str, Any], level: int = logging.INFO) -> None:
        with self._lock:
            if self.failed is None:
                try:
                    data = (_render_json(dict(event_dict)) + "\n").encode("utf-8")
                    self._write_all(data)
                    return
                except OSError as exc:
                    self._fail(exc)
                except Exception:  # a record that cannot be rendered is dropped
                    return
        if self._fallback is not None and level >= self._fallback.level:
            self._fallback.write(event_dict, level)

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = self._file.write(view)
            if n is None or n <= 0:
                raise OSError(errno.EIO, "short write to the log file")
            view = view[n:]
        if self._size is not None:
            self._size += len(data)

    def _fail(self, exc: OSError) -> None:
        """Cut the file back to its last whole line; say once, on stderr, where the log goes."""
        self.failed = exc
        if self._size is not None:
            with contextlib.suppress(Exception):
                os.ftruncate(self._file.fileno(), self._size)
        where = ("its warnings and errors continue on stderr" if self._fallback is not None
                 else "its warnings and errors are on the console")
        with contextlib.suppress(Exception):
            sys.stderr.write(f"bsdf-bench: cannot write the run log {self._path} "
                             f"({exc.strerror or exc}); {where}\n")
            sys.stderr.flush()


_outputs: tuple[_Output | _FileOutput, ...] = ()  # the active run's (replaced, not mutated)


def _emit(level: int, event_dict: MutableMapping[str, Any]) -> None:
    for out in _outputs or (_FALLBACK,):
        if level >= out.level:
            out.write(event_dict, level)


def _dispatch(
    _logger: object, method: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """Last processor of our chain: write the record to the outputs, then drop it (there is no
    stdlib round trip for our own records: that costs a LogRecord, a handler and a formatter)."""
    _emit(_LEVELS.get(method, logging.INFO), event_dict)
    raise structlog.DropEvent


def _add_logger_name(
    logger: object, _name: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    event_dict.setdefault("logger", getattr(logger, "name", None))
    return event_dict


class _NamedLogger:
    """What our structlog loggers wrap: only a name (``_dispatch`` does the writing)."""

    __slots__ = ("name",)

    def __init__(self, name: str = "sequences", *_args: object) -> None:
        self.name = name


def _render_json(event_dict: MutableMapping[str, Any]) -> str:
    return str(_JSON_RENDERER(None, "", structlog.processors.dict_tracebacks(None, "",
                                                                               event_dict)))


_JSON_RENDERER = structlog.processors.JSONRenderer(default=json_default)


#: events the console does not repeat (the closing summary prints them in full)
_CONSOLE_SKIP = frozenset({"summary"})
_EXTRA_SKIP = frozenset({"timestamp", "level", "event", "logger", "run_id", "message", "hint",
                         "exc_info", "exception"})
#: SI prefixes of a current in A and a length in m on the console
_PREFIXES = ((1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n"), (1e-12, "p"), (1e-15, "f"))


def _scaled(value: float, unit: str) -> str:
    for factor, prefix in _PREFIXES:
        if abs(value) >= factor or factor == _PREFIXES[-1][0]:
            return f"{value / factor:.4g} {prefix}{unit}"
    return f"{value:.4g} {unit}"  # pragma: no cover


_UNITS: tuple[tuple[str, Callable[[float], str]], ...] = (
    ("_arcsec", lambda x: f"{x:.1f}″"), ("_deg", lambda x: f"{x:.4g}°"),
    ("_rad", lambda x: f"{x * 206264.80624709636:.1f}″"), ("_um", lambda x: f"{x:.3g} µm"),
    ("_a", lambda x: _scaled(x, "A")), ("_m", lambda x: _scaled(x, "m")),
    ("_s", lambda x: f"{x:.3g} s"))


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool)


def _text(value: Any, fmt: Callable[[float], str] | None) -> str:
    if _is_num(value):
        if fmt is not None:
            return fmt(float(value))
        return str(value) if isinstance(value, int | np.integer) else f"{float(value):.4g}"
    if isinstance(value, list | tuple) and value and all(_is_num(v) for v in value):
        return "[" + ", ".join(_text(v, fmt) for v in value) + "]"
    if isinstance(value, dict) and value and all(_is_num(v) for v in value.values()):
        return "{" + ", ".join(f"{k} {_text(v, fmt)}" for k, v in value.items()) + "}"
    text = str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def human_value(key: str, value: Any) -> tuple[str, str]:
    """(label, text) of one event item for a person: the unit suffix of the key becomes the
    unit of the number (``error_arcsec=16.70128`` → ``error 16.7″``, ``s_src_a=1e-4`` →
    ``s_src 100 µA``; also each number of a list or mapping), other floats with 4 significant
    digits."""
    for suffix, fmt in _UNITS:
        if key.endswith(suffix):
            return key[: -len(suffix)], _text(value, fmt)
    return key, _text(value, None)


def console_line(event_dict: MutableMapping[str, Any]) -> str:
    """One line per event for a person (no logger name, no ISO timestamp, human units):
    ``warning [calibrate, field 3] calibration tolerance not reached: error 16.7″, ...``."""
    level = str(event_dict.get("level", "info"))
    where = ", ".join(f"{k} {event_dict[k]}" if k == "field" else str(event_dict[k])
                      for k in ("phase", "field", "instrument") if event_dict.get(k) is not None)
    event = str(event_dict.get("event", ""))
    head = event_dict.get("message") or event.replace("_", " ")
    items = ", ".join(" ".join(human_value(k, v)).replace("_", " ")
                      for k, v in event_dict.items()
                      if k not in _EXTRA_SKIP and k not in STANDARD_KEYS and v is not None)
    text = f"{level if level != 'info' else ''} {f'[{where}] ' if where else ''}{head}".strip()
    if items:
        text += f": {items}"
    if event_dict.get("hint"):
        text += f" ({event_dict['hint']})"
    if event_dict.get("exception"):
        text += f" | {str(event_dict['exception']).strip().splitlines()[-1]}"
    return " ".join(text.split())  # one line, whatever the values held


def _console_renderer(colors: bool) -> Callable[[MutableMapping[str, Any]], str]:
    """The console's renderer (:func:`console_line`; ``colors`` is accepted for the call sites
    and unused: one plain line reads the same on a terminal and in a captured log)."""
    del colors

    def render(event_dict: MutableMapping[str, Any]) -> str:
        if event_dict.get("event") in _CONSOLE_SKIP:
            return ""
        return console_line(event_dict)
    return render


#: outside a run, warnings and errors still reach a person, on stderr
_FALLBACK = _Output(None, logging.WARNING, _console_renderer(colors=False))

# the attributes every stdlib LogRecord has: anything else on a record came from ``extra=``
_RECORD_ATTRS = frozenset(logging.makeLogRecord({}).__dict__) | {"message", "asctime"}


class _ForeignHandler(logging.Handler):
    """Records of other libraries (pyvisa, transitions, drivers using stdlib logging) into the
    same outputs, with the same keys as ours."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            event_dict: dict[str, Any] = {"event": record.getMessage()}
            for key, value in record.__dict__.items():
                if key not in _RECORD_ATTRS:
                    event_dict[key] = value
            if record.exc_info:
                event_dict["exc_info"] = record.exc_info
            structlog.contextvars.merge_contextvars(None, "", event_dict)
            event_dict["level"] = record.levelname.lower()
            event_dict["logger"] = record.name
            event_dict["timestamp"] = _dt.datetime.fromtimestamp(
                record.created, tz=_dt.UTC).isoformat().replace("+00:00", "Z")
            _emit(record.levelno, _standard_keys(None, "", event_dict))
        except Exception:
            self.handleError(record)


def configure() -> None:
    """Configure structlog once per process (idempotent)."""
    global _configured
    with _config_lock:
        if _configured:
            return
        structlog.configure(
            processors=[
                structlog.contextvars.merge_contextvars,
                structlog.processors.add_log_level,
                _add_logger_name,
                _timestamp,
                _standard_keys,
                _dispatch,  # must be last
            ],
            logger_factory=_NamedLogger,
            wrapper_class=structlog.make_filtering_bound_logger(logging.DEBUG),
            cache_logger_on_first_use=True,
        )
        for name in _QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        _configured = True


def get_logger(name: str = "sequences") -> Any:
    """A structlog logger (configure() is called first so the chain is not frozen too early)."""
    configure()
    return structlog.get_logger(name)


@contextlib.contextmanager
def run_logging(
    run_dir: Path,
    run_id: str,
    *,
    console: IO[str] | None = sys.stderr,
    console_level: int = logging.WARNING,
) -> Iterator[Path]:
    """Log to ``run_dir/log.jsonl`` (appending, so a resumed run continues the same file;
    anything there but a regular file of its own is refused: :func:`store.open_run_file`).

    Everything goes to the file; the console gets the events from ``console_level`` on (default
    warnings and errors: a person watches the progress bars and the closing summary;
    ``logging.INFO`` adds connections, state changes and the reference readings), one line each. If
    the file cannot be written (disk full) it keeps its whole lines, one notice goes to stderr and
    the warnings and errors go on to stderr (:class:`_FileOutput`); nothing here raises.

    The outputs (and a root handler for the stdlib records of other libraries) are active for
    the duration of the block and closed afterwards; ``run_id`` is bound in the context
    meanwhile.
    """
    global _active_run_id, _outputs
    configure()
    path = Path(run_dir) / LOG_FILE
    # never through a link, a FIFO or a folder in its place: refused, naming the file
    with open_run_file(path, append=True) as log_file:
        outputs: list[_Output | _FileOutput] = []
        console_out = None
        if console is not None:
            isatty = getattr(console, "isatty", None)
            console_out = _Output(console, console_level,
                                  _console_renderer(colors=bool(isatty and isatty())))
        # when the file fails: warnings and errors to stderr, unless the console shows them there
        shown = console is sys.stderr and console_level <= logging.WARNING
        fallback = None if shown else _Output(None, logging.WARNING,
                                              _console_renderer(colors=False))
        outputs.append(_FileOutput(log_file, path, fallback))
        if console_out is not None:
            outputs.append(console_out)
        root = logging.getLogger()
        handler = _ForeignHandler(logging.DEBUG)
        old_level, previous_run, previous_outputs = root.level, _active_run_id, _outputs
        root.addHandler(handler)
        root.setLevel(logging.DEBUG)
        _active_run_id, _outputs = run_id, tuple(outputs)
        try:
            with structlog.contextvars.bound_contextvars(run_id=run_id):
                yield path
        finally:
            _active_run_id, _outputs = previous_run, previous_outputs
            root.setLevel(old_level)
            root.removeHandler(handler)
            handler.close()


class bound:  # lower case: used like a function, ``with logs.bound(field=3): ...``
    """Bind ``phase=``, ``field=``, ``instrument=`` ... for the duration of a block.

    Each key's previous value (or its absence) is restored on exit by resetting the context
    variable's token — one ``ContextVar.set`` and one ``reset`` per key, which the acquire loop
    does four times per point."""

    __slots__ = ("_context", "_tokens")

    def __init__(self, **context: Any) -> None:
        self._context = context
        self._tokens: Any = None

    def __enter__(self) -> None:
        self._tokens = structlog.contextvars.bind_contextvars(**self._context)

    def __exit__(self, *exc: object) -> None:
        structlog.contextvars.reset_contextvars(**self._tokens)


def start_thread(
    target: Callable[..., object], *args: object, name: str | None = None, daemon: bool = True
) -> threading.Thread:
    """Start a thread that runs ``target`` in a copy of the caller's context (run id, phase...)."""
    ctx = contextvars.copy_context()
    thread = threading.Thread(target=ctx.run, args=(target, *args), name=name, daemon=daemon)
    thread.start()
    return thread
