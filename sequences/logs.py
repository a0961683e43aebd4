"""Structured logging of a run: JSON lines to ``<run_dir>/log.jsonl`` and a human console.

Every record, ours (structlog) or foreign (stdlib: pyvisa, transitions, drivers), goes through one
pre-chain and comes out in both outputs. Each JSON line carries the same keys: ``timestamp`` (ISO,
UTC), ``level``, ``event``, ``run_id``, ``phase``, ``field`` and ``instrument`` (null when they do
not apply), plus the event's own data.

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
import logging
import sys
import threading
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import structlog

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


def _pre_chain() -> list[Any]:
    return [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.stdlib.ExtraAdder(),
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        _standard_keys,
    ]


def configure() -> None:
    """Configure structlog once per process (stdlib integration; idempotent)."""
    global _configured
    with _config_lock:
        if _configured:
            return
        structlog.configure(
            processors=[
                structlog.stdlib.filter_by_level,
                *_pre_chain(),
                structlog.stdlib.PositionalArgumentsFormatter(),
                structlog.processors.StackInfoRenderer(),
                structlog.processors.UnicodeDecoder(),
                structlog.stdlib.ProcessorFormatter.wrap_for_formatter,  # must be last
            ],
            logger_factory=structlog.stdlib.LoggerFactory(),
            wrapper_class=structlog.stdlib.BoundLogger,
            cache_logger_on_first_use=True,
        )
        for name in _QUIET_LOGGERS:
            logging.getLogger(name).setLevel(logging.WARNING)
        _configured = True


def get_logger(name: str = "sequences") -> Any:
    """A structlog logger (configure() is called first so the chain is not frozen too early)."""
    configure()
    return structlog.stdlib.get_logger(name)


def _json_handler(path: Path) -> logging.Handler:
    handler = logging.FileHandler(path, encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=_pre_chain(),
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.dict_tracebacks,  # JSON chain only (crashes ConsoleRenderer)
                structlog.processors.JSONRenderer(default=json_default),
            ],
        )
    )
    return handler


def _console_handler(stream: IO[str], level: int) -> logging.Handler:
    handler = logging.StreamHandler(stream)
    handler.setLevel(level)
    isatty = getattr(stream, "isatty", None)
    colors = bool(isatty and isatty())
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=_pre_chain(),
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                _drop_empty_standard_keys,
                structlog.dev.ConsoleRenderer(colors=colors),
            ],
        )
    )
    return handler


def _drop_empty_standard_keys(
    _logger: object, _name: str, event_dict: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """The console shows only the keys that say something (no ``field=None`` noise)."""
    for key in (*STANDARD_KEYS, "logger"):
        if event_dict.get(key) is None:
            event_dict.pop(key, None)
    event_dict.pop("run_id", None)
    return event_dict


@contextlib.contextmanager
def run_logging(
    run_dir: Path,
    run_id: str,
    *,
    console: IO[str] | None = sys.stderr,
    console_level: int = logging.WARNING,
) -> Iterator[Path]:
    """Log to ``run_dir/log.jsonl`` (appending, so a resumed run continues the same file).

    Everything goes to the file; the console gets warnings and errors only (a person watches
    the progress bars and the closing summary; ``grep`` the JSON lines for the rest).

    The handlers are added to the root logger for the duration of the block and removed (and the
    file closed) afterwards; ``run_id`` is bound in the context meanwhile.
    """
    global _active_run_id
    configure()
    path = Path(run_dir) / LOG_FILE
    root = logging.getLogger()
    handlers = [_json_handler(path)]
    if console is not None:
        handlers.append(_console_handler(console, console_level))
    old_level = root.level
    previous_run = _active_run_id
    for h in handlers:
        root.addHandler(h)
    root.setLevel(logging.DEBUG)
    _active_run_id = run_id
    try:
        with structlog.contextvars.bound_contextvars(run_id=run_id):
            yield path
    finally:
        _active_run_id = previous_run
        root.setLevel(old_level)
        for h in handlers:
            root.removeHandler(h)
            h.close()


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
