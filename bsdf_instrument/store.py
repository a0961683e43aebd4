"""The run store: one folder per run, with an SQLite database committed point by point.

Layout of a run folder (see docs/files.md)::

    bench.yaml, sequence.yaml   the files as used (verbatim); bench.resolved.json = merged bench
    metadata.json               ASTM E2387 items, written atomically (temp file + os.replace)
    run.sqlite                  runs, characterisation, calibration, points, steps, events, meta
    log.jsonl  plots/  exports/
    .reserve                    disk space freed to record the outcome on a full disk

The folder is created atomically (a hidden temporary sibling renamed into place): a kill leaves
no folder or a resumable run. ``meta.clean_close`` tells a ``run.sqlite`` copied without its WAL
from a complete one (see :meth:`RunStore.open`).

Durability: WAL journal with ``synchronous=FULL`` and one transaction per point. In WAL mode
``NORMAL`` survives a crash of the process but may lose the last commits on a power cut or OS
crash; ``FULL`` fsyncs the WAL at every commit, so a point reported stored is on disk. That costs
one fsync (~ms) per point against seconds of robot and stage motion, so we pay it.
``(phase, field_index)`` is UNIQUE: adding a point twice is a no-op that returns False, so a
resumed run never duplicates a point. The measurements of characterise and calibrate (each SMR,
detector angle, calibration try and verification) go into ``steps`` the same way, one transaction
each, UNIQUE on ``(phase, kind, key)``: a resumed phase reloads them and measures only the rest.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import glob
import hashlib
import json
import math
import operator
import os
import re
import shutil
import sqlite3
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from datetime import UTC, datetime
from pathlib import Path, PurePath
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

from bsdf_instrument.uncertainty import PointBudget
from drivers.errors import BenchError, ConfigurationError

if TYPE_CHECKING:
    from bsdf_instrument.config import BenchConfig, SequenceConfig

SCHEMA_VERSION = 5
#: versions :meth:`RunStore.open` reads (1: before the joint columns, 2: before the ``steps``
#: table, 3: before the achieved-angle columns, 4: before the points' uncertainty budget;
#: migrated when writable)
READABLE_VERSIONS = (1, 2, 3, 4, 5)
DB_NAME = "run.sqlite"
#: meta keys: the canonical content of the bench and sequence the run was created with
BENCH_CONTENT = "bench_content"
SEQUENCE_CONTENT = "sequence_content"
#: meta key: the metadata.json items that rebuild the twin (seed, time scale), as at creation
RUN_INPUTS = "run_inputs"
RUN_INPUT_KEYS = ("seed", "time_scale")
#: a stored point's angles are its field's (stored as computed: equal but for float noise)
FIELD_MATCH_RAD = 1e-9
#: a file of space held back in the run folder, freed to record the run's outcome on a full disk
RESERVE_FILE = ".reserve"
RESERVE_BYTES = 256 * 1024
STATUSES = ("created", "running", "paused", "finished", "aborted", "faulted")

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE runs (run_id TEXT PRIMARY KEY, status TEXT NOT NULL, created REAL NOT NULL,
                   updated REAL NOT NULL, bench_hash TEXT, sequence_hash TEXT);
CREATE TABLE characterisation (id INTEGER PRIMARY KEY, saved REAL NOT NULL, data TEXT NOT NULL);
CREATE TABLE calibration (id INTEGER PRIMARY KEY, saved REAL NOT NULL, table_json TEXT NOT NULL,
                          iterations_json TEXT NOT NULL);
CREATE TABLE points (id INTEGER PRIMARY KEY, phase TEXT NOT NULL, field_index INTEGER NOT NULL,
    theta_i REAL NOT NULL, phi_i REAL NOT NULL, theta_s REAL NOT NULL, phi_s REAL NOT NULL,
    beta REAL NOT NULL, s_scat REAL NOT NULL, s_scat_std REAL NOT NULL, s_src REAL NOT NULL,
    s_dark REAL NOT NULL, bsdf REAL NOT NULL, bsdf_std REAL NOT NULL, orientation_error REAL,
    true_bsdf REAL, time REAL NOT NULL, joint_1 REAL, joint_2 REAL, joint_3 REAL,
    joint_4 REAL, joint_5 REAL, joint_6 REAL, achieved_theta_i REAL, achieved_phi_i REAL,
    achieved_theta_s REAL, achieved_phi_s REAL, budget TEXT, UNIQUE (phase, field_index));
CREATE TABLE events (id INTEGER PRIMARY KEY, time REAL NOT NULL, kind TEXT NOT NULL, phase TEXT,
    field INTEGER, instrument TEXT, data TEXT NOT NULL);
CREATE TABLE steps (id INTEGER PRIMARY KEY, phase TEXT NOT NULL, kind TEXT NOT NULL,
    key TEXT NOT NULL, saved REAL NOT NULL, data TEXT NOT NULL, UNIQUE (phase, kind, key));
"""
#: the table each schema version added (a reader of an older store does not expect it)
_TABLE_SINCE = {"steps": 3}


@dataclass(frozen=True)
class PointRecord:
    """One measured point. Angles and ``beta`` in rad, signals in A, BSDF in sr⁻¹;
    ``orientation_error`` (rad) is the measured/predicted sample orientation error;
    ``true_bsdf`` is the twin's truth (None on a real bench); ``time`` in clock seconds;
    ``joints`` the arm's joint positions (6, rad) at the point as the robot reported them
    (None when the back end does not report joints); ``achieved`` the angles (θi, φi, θs, φs,
    rad) the point was measured at as a measurement at the point shows them (closed-loop fine
    control's kept S3 measurement), None where nothing was measured (the commanded angles,
    within ``orientation_error``, are then the best estimate); ``budget`` the components of
    ``bsdf_std`` (:class:`~bsdf_instrument.uncertainty.PointBudget`; None in a store written
    before they were stored, schema < 5)."""

    phase: str
    field_index: int
    theta_i: float
    phi_i: float
    theta_s: float
    phi_s: float
    beta: float
    s_scat: float
    s_scat_std: float
    s_src: float
    s_dark: float
    bsdf: float
    bsdf_std: float
    orientation_error: float | None = None
    true_bsdf: float | None = None
    time: float = 0.0
    joints: tuple[float, ...] | None = None
    achieved: tuple[float, float, float, float] | None = None
    budget: PointBudget | None = None


_POINT_COLUMNS = tuple(f.name for f in fields(PointRecord) if f.name not in ("joints",
                                                                              "achieved",
                                                                              "budget"))
JOINT_COLUMNS = tuple(f"joint_{k}" for k in range(1, 7))
ACHIEVED_COLUMNS = ("achieved_theta_i", "achieved_phi_i", "achieved_theta_s", "achieved_phi_s")
_NO_JOINTS = (None,) * 6
_NO_ACHIEVED = (None,) * 4
#: the row of a point in column order, straight from its attributes (no dict, no deep copy)
_point_row = operator.attrgetter(*_POINT_COLUMNS)
#: one SQL text, so sqlite3's statement cache reuses the prepared statement for every point
#: the point's uncertainty budget, JSON (:meth:`PointBudget.to_json`), NULL before schema 5
BUDGET_COLUMN = "budget"
_ALL_COLUMNS = _POINT_COLUMNS + JOINT_COLUMNS + ACHIEVED_COLUMNS + (BUDGET_COLUMN,)
_INSERT_POINT = (f"INSERT OR IGNORE INTO points ({', '.join(_ALL_COLUMNS)}) "
                 f"VALUES ({', '.join('?' * len(_ALL_COLUMNS))})")
_N_POINT = len(_POINT_COLUMNS)
#: the numeric columns :meth:`RunStore.point_arrays` returns by default
ARRAY_COLUMNS = ("field_index", "theta_i", "phi_i", "theta_s", "phi_s", "bsdf", "bsdf_std",
                 "true_bsdf", "orientation_error")


def _migrate(conn: sqlite3.Connection, version: int) -> None:
    """Bring a store of an older schema ``version`` to :data:`SCHEMA_VERSION` in one
    transaction (1 → 2: the points' joint columns, NULL for the points already stored; 2 → 3:
    the empty ``steps`` table of characterise's and calibrate's measurements; 3 → 4: the
    points' achieved-angle columns, NULL; 4 → 5: the points' budget column, NULL)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        if version < 2:
            for name in JOINT_COLUMNS:
                conn.execute(f"ALTER TABLE points ADD COLUMN {name} REAL")
        if version < 3:
            conn.execute(_STEPS_TABLE.replace("CREATE TABLE", "CREATE TABLE IF NOT EXISTS"))
        if version < 4:
            have = {str(r[1]) for r in conn.execute("PRAGMA table_info(points)")}
            for name in ACHIEVED_COLUMNS:
                if name not in have:
                    conn.execute(f"ALTER TABLE points ADD COLUMN {name} REAL")
        if version < 5 and BUDGET_COLUMN not in {
                str(r[1]) for r in conn.execute("PRAGMA table_info(points)")}:
            conn.execute(f"ALTER TABLE points ADD COLUMN {BUDGET_COLUMN} TEXT")
        conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise


def _point_of(row: Sequence[Any]) -> PointRecord:
    q = row[_N_POINT:_N_POINT + 6]
    a = row[_N_POINT + 6:_N_POINT + 10]
    b = row[_N_POINT + 10] if len(row) > _N_POINT + 10 else None
    return PointRecord(*row[:_N_POINT],
                       joints=None if not q or q[0] is None else tuple(float(v) for v in q),
                       achieved=None if not a or a[0] is None else (
                           float(a[0]), float(a[1]), float(a[2]), float(a[3])),
                       budget=None if b is None else PointBudget.from_json(
                           b, row[_POINT_COLUMNS.index("bsdf")]))


# --- JSON that keeps numpy arrays ----------------------------------------------------------
def _default(o: object) -> object:
    if isinstance(o, np.ndarray):
        return {"__ndarray__": o.tolist(), "dtype": str(o.dtype)}
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, PurePath):
        return str(o)
    raise TypeError(f"cannot store a {type(o).__name__} in the run store")


def _hook(d: dict[str, Any]) -> object:
    if "__ndarray__" in d and "dtype" in d and len(d) == 2:
        return np.asarray(d["__ndarray__"], dtype=d["dtype"])
    return d


def dumps(obj: object) -> str:
    """JSON for the store: numpy arrays survive a round trip (see :func:`loads`)."""
    return json.dumps(obj, default=_default)


def loads(text: str) -> Any:
    return json.loads(text, object_hook=_hook)


def _jsonable(obj: object) -> object:
    """Plain JSON (NaN → null, arrays → lists) for files read by other tools."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, PurePath):
        return str(obj)
    return obj


def _kind_of(mode: int, links: int = 1) -> str:
    for test, name in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a folder"),
                       (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device")):
        if test(mode):
            return name
    return f"a hard link ({links} names of one file)" if links > 1 else "not a regular file"


def _not_regular(path: Path, kind: str, hint: str | None = None) -> ConfigurationError:
    return ConfigurationError(
        f"{path.name} is {kind}, not a regular file: bsdf-bench writes only regular files of "
        f"its own in a run folder, never through a link", file=str(path),
        hint=hint or f"remove it (rm -r {path}) and try again; it is remade")


def require_regular(path: Path, hint: str | None = None) -> None:
    """Refuse (ConfigurationError naming ``path``) anything at ``path`` but a regular file
    (a symbolic link, folder, FIFO...); a missing file is fine."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise _not_regular(path, _kind_of(st.st_mode), hint)


def open_run_file(path: Path, *, append: bool = False) -> BinaryIO:
    """Open a file the product writes in place inside a run folder (the log, the lock's pid,
    exports, plots): ``O_NOFOLLOW`` (a symbolic link is not followed), ``O_NONBLOCK`` (a FIFO
    cannot hang the open), ``O_CLOEXEC``; anything but a regular file with one name (a link,
    a folder, a FIFO, a hard link to a file elsewhere) is refused with a ConfigurationError
    naming it. Truncated unless ``append``; unbuffered."""
    flags = (os.O_WRONLY | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
             | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)
             | (os.O_APPEND if append else 0))
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO):  # link, folder, FIFO
            require_regular(path)
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            raise _not_regular(path, _kind_of(st.st_mode, st.st_nlink))
        if not append:
            os.ftruncate(fd, 0)
        return os.fdopen(fd, "ab" if append else "wb", buffering=0)
    except BaseException:
        os.close(fd)
        raise


def write_run_file(path: Path, data: bytes) -> Path:
    """Write ``data`` to a file in a run folder (its parent made if missing), never through a
    link (:func:`open_run_file`): exports, plots, the report page."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open_run_file(path) as f:
        f.write(data)
    return path


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so a reader sees the old or the new file, never a part. The
    new file replaces whatever name is there (a link is replaced, never written through);
    anything there but a regular file is refused (:func:`require_regular`)."""
    require_regular(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def confined(root: Path, relative: str | PurePath) -> Path:
    """``root / relative``, refusing absolute paths, ``..`` and symlinks that leave ``root``."""
    rel = PurePath(relative)
    if rel.is_absolute() or ".." in rel.parts or str(relative).strip() == "":
        raise ConfigurationError("output paths inside a run folder must be relative and stay "
                                 "inside it", field="path", value=str(relative),
                                 hint="give a path such as exports/points.csv")
    out = root / rel
    real_root = root.resolve()
    if not out.resolve().is_relative_to(real_root):
        raise ConfigurationError(f"the output path leaves the run folder: it leads to "
                                 f"{out.resolve()} (a symbolic link?)", file=str(out),
                                 value=str(relative), hint="replace the link by a folder")
    return out


def canonical_json(data: object) -> str:
    """The text a bench's or sequence's ``config_hash`` is the sha256 of (its validated data)."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


_CREATING = ".creating-"


def _creating_prefix(run_dir: Path) -> str:
    """The name start of ``run_dir``'s temporary folders while it is created (hidden)."""
    return f".{run_dir.name}{_CREATING}"


def _remove_stale_creations(run_dir: Path) -> None:
    """Remove temporary folders left by a creation of ``run_dir`` killed before its rename
    (their process is gone); a creation still under way is left alone."""
    prefix = _creating_prefix(run_dir)
    for entry in run_dir.parent.glob(f"{glob.escape(prefix)}*"):
        pid_text = entry.name[len(prefix):].split("-", 1)[0]
        if not pid_text.isdigit():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            pass  # alive (another user's process)


def _fsync_dir(path: Path) -> None:
    """Make a folder's entries durable (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _cannot_create(run_dir: Path, exc: OSError | sqlite3.Error) -> ConfigurationError:
    """The one line (exit 2: choose another ``--out``) of a run folder that could not be made:
    an OS error, or the database's (SQLITE_FULL, SQLITE_IOERR on a full disk)."""
    if isinstance(exc, OSError):
        reason = exc.strerror or str(exc)
        if exc.errno == errno.EROFS:
            reason = f"{reason} (the disk is read-only)"
    else:
        reason = f"{exc} (writing {DB_NAME}; nothing was kept)"
    return ConfigurationError(f"cannot create the run folder: {reason}", file=str(run_dir),
                              field="--out", value=str(run_dir),
                              hint="choose a folder you can write to, with free space")


def _wal(db: Path) -> Path:
    return db.with_name(db.name + "-wal")


def _shm(db: Path) -> Path:
    return db.with_name(db.name + "-shm")


#: a WAL file shorter than its header holds no frame: an empty file a reader made, not a WAL
WAL_HEADER_BYTES = 32


def _wal_present(db: Path) -> bool:
    """Whether ``db`` has a write-ahead log that can hold data: a file of at least the WAL
    header. A run's live WAL never drops below it (:meth:`RunStore.mark_in_use` checkpoints with
    RESTART, never TRUNCATE), while a ``mode=ro`` reader of a copy leaves an empty one."""
    try:
        return _wal(db).stat().st_size >= WAL_HEADER_BYTES
    except OSError:
        return False


def _wal_missing(db: Path) -> ConfigurationError:
    return ConfigurationError(
        f"{_wal(db).name} is missing: the run was not closed cleanly (killed, or still running "
        f"where it was made) and its latest data is in that write-ahead log, not in {db.name}",
        file=str(db), hint=f"copy the whole run folder, with {_wal(db).name} and "
                           f"{_shm(db).name}; or resume the run where it was made; if an SQLite "
                           f"tool opened the killed run and so merged its log into {db.name}: "
                           f"bsdf-bench resume --wal-merged {db.parent}")


def last_logged_point(run_dir: Path) -> tuple[str, int] | None:
    """(phase, field) of the last ``point_stored`` record of ``run_dir/log.jsonl`` (None when
    it records none); ConfigurationError when there is no log to read."""
    path = Path(run_dir) / "log.jsonl"
    last: tuple[str, int] | None = None
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0)
                     | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigurationError(
            f"no log.jsonl to check the merged {DB_NAME} against ({exc.strerror})",
            file=str(path), hint="restore the run folder with its log.jsonl and run.sqlite-wal"
        ) from None
    with os.fdopen(fd, "rb") as f:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise _not_regular(path, _kind_of(mode))
        for line in f:
            if b'"point_stored"' not in line:
                continue
            with contextlib.suppress(ValueError, TypeError, KeyError):
                rec = json.loads(line)
                if rec.get("event") == "point_stored":
                    last = (str(rec["phase"]), int(rec["field"]))
    return last


def _check_merged(conn: sqlite3.Connection, db: Path) -> None:
    """Accept a ``run.sqlite`` marked in use whose WAL is gone only when it is intact and holds
    the last point log.jsonl records as stored: a checkpoint keeps transactions in order, so a
    file holding that point holds everything committed before it, and a copy that lost its WAL
    lacks it (ConfigurationError otherwise)."""
    rows = [str(r[0]) for r in conn.execute("PRAGMA integrity_check").fetchall()]
    if rows != ["ok"]:
        raise ConfigurationError(f"the merged run database is damaged: {rows[0]}", file=str(db),
                                 hint="restore the run folder from a copy")
    last = last_logged_point(db.parent)
    if last is not None and conn.execute(
            "SELECT 1 FROM points WHERE phase=? AND field_index=?", last).fetchone() is None:
        raise ConfigurationError(
            f"{_wal(db).name} is missing and {db.name} lacks the last point log.jsonl records "
            f"as stored ({last[0]} field {last[1]}): this is a copy that lost its write-ahead "
            f"log, not a merged one", file=str(db),
            hint=f"copy the whole run folder, with {_wal(db).name} and {_shm(db).name}")


def _mark_complete(db: Path) -> None:
    """Mark ``run.sqlite`` as holding all its data (its WAL was checkpointed into it)."""
    with contextlib.suppress(sqlite3.Error, OSError):
        conn = sqlite3.connect(db, isolation_level=None, timeout=10.0)
        try:
            conn.execute("UPDATE meta SET value='1' WHERE key='clean_close'")
        finally:
            conn.close()


def is_writable(folder: Path) -> bool:
    """Whether this process can write in ``folder``: False on read-only media (EROFS) or
    without permission (EACCES)."""
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return False
    except (OSError, AttributeError):
        pass
    return os.access(folder, os.W_OK)


def require_writable(run_dir: Path, command: str) -> None:
    """Refuse, before anything is opened, a command that writes into a read-only run folder."""
    if not is_writable(run_dir):
        raise ConfigurationError(
            f"the run folder is read-only: {command} writes its points, log and lock into it",
            file=str(run_dir), hint=f"copy the whole folder (cp -a {run_dir} NEW_DIR, with "
                                    f"run.sqlite-wal and -shm) to writable storage and "
                                    f"{command} the copy")


def _connect_read_only(db: Path) -> sqlite3.Connection:
    """A read-only connection for read-only media: ``mode=ro`` reads a WAL in place (its -shm
    must exist); with no WAL, ``immutable=1`` (nothing can change the file there)."""
    uri = db.resolve().as_uri()
    try:
        conn = sqlite3.connect(f"{uri}?mode=ro", uri=True, isolation_level=None,
                               check_same_thread=False)
        conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        return conn
    except sqlite3.OperationalError:
        if _wal(db).exists():
            raise
    return sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True, isolation_level=None,
                           check_same_thread=False)


def refuse_surrogates(data: object, path: Path) -> None:
    """Refuse decoded JSON (metadata.json) holding a lone surrogate (``"\\ud800"``): no export,
    log or store could write it; the error names the file and field."""
    from bsdf_instrument.config.yamlio import dotted, find_surrogate

    found = find_surrogate(data)
    if found is not None:
        key, text = found
        raise ConfigurationError(
            f"{text[:40]!r} holds a character that is not valid Unicode (a lone surrogate)",
            file=str(path), field=dotted(key) or None, value=text,
            hint="restore metadata.json as the run wrote it")


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")


class StoreError(BenchError):
    """The run store could not be written: ``full`` when the disk (or quota) is full."""

    def __init__(self, message: str, *, full: bool = False, hint: str | None = None) -> None:
        self.full = full
        super().__init__(message, hint=hint)


_STORE_FAILURES = ("SQLITE_FULL", "SQLITE_IOERR", "SQLITE_READONLY")


def _store_error(exc: BaseException, db: Path) -> StoreError | None:
    """The :class:`StoreError` for a write that failed for want of space or of a writable disk,
    else None (other database errors keep their own type)."""
    if not isinstance(exc, sqlite3.Error):
        return None
    name = str(getattr(exc, "sqlite_errorname", "") or "")
    full = name == "SQLITE_FULL" or "disk is full" in str(exc)
    if not full and not name.startswith(_STORE_FAILURES):
        return None
    hint = (f"free space on that disk, then `bsdf-bench resume {db.parent}`" if full else
            "check the disk; the points stored so far are kept")
    return StoreError(f"cannot write the run store {db}: {exc}", full=full, hint=hint)


def make_reserve(run_dir: Path) -> bool:
    """Hold :data:`RESERVE_BYTES` of the run folder's disk in :data:`RESERVE_FILE` (random bytes,
    so a compressing file system stores them all); False when there is no room for it."""
    path = Path(run_dir) / RESERVE_FILE
    require_regular(path)  # before is_file(), which follows a link
    try:
        if path.is_file() and path.stat().st_size >= RESERVE_BYTES:
            return True
        write_atomic(path, os.urandom(RESERVE_BYTES))
        return True
    except OSError:
        return False


TABLES = tuple(re.findall(r"CREATE TABLE (\w+)", _SCHEMA))
_STEPS_TABLE = next(stmt for stmt in _SCHEMA.split(";") if "CREATE TABLE steps" in stmt)


def _missing_tables(have: set[str], version: int = SCHEMA_VERSION) -> list[str]:
    """The tables of :data:`_SCHEMA` a store of schema ``version`` has and ``have`` lacks
    (someone dropped one)."""
    return [t for t in TABLES if t not in have and _TABLE_SINCE.get(t, 1) <= version]


class RunStore:
    """One run folder and its database. Thread-safe (one lock around the connection)."""

    def __init__(self, run_dir: Path, conn: sqlite3.Connection, run_id: str,
                 clock: Callable[[], float]):
        self.run_dir = Path(run_dir)
        self._conn = conn
        self._lock = threading.RLock()
        self._clock = clock
        self.run_id = run_id
        self.writable = True  # False: opened read-only (read-only media, see open())
        self.wal_merged = False  # True: accepted with its WAL merged by a tool (see open())
        self.schema_version = SCHEMA_VERSION  # an older one when opened read-only
        self._in_use = False
        self._closed = False
        #: the acquire phase's :class:`PointWriter` while it runs (None otherwise): a status
        #: change and a read of the points first wait for its pending commit
        self.point_writer: PointWriter | None = None

    # --- creation and opening --------------------------------------------------------------
    @classmethod
    def create(cls, run_dir: str | Path, bench: BenchConfig, sequence: SequenceConfig,
               metadata: dict[str, Any] | None = None, *,
               clock: Callable[[], float] = time.time) -> RunStore:
        """Make a new run folder (absent or empty) with its files and database, atomically:
        everything is written and synced in a temporary sibling folder which is then renamed to
        ``run_dir``, so a kill leaves either no run folder or a complete, resumable run."""
        run_dir = Path(run_dir)
        if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
            raise ConfigurationError("the run folder already exists and is not empty",
                                     file=str(run_dir), value=str(run_dir),
                                     hint="choose a new folder, or `bsdf-bench resume` it")
        meta = dict(metadata or {})
        run_id = str(meta.get("run_id") or run_dir.name)
        now = clock()
        try:
            run_dir.parent.mkdir(parents=True, exist_ok=True)
            if run_dir.exists() and run_dir.stat().st_dev != run_dir.parent.stat().st_dev:
                raise ConfigurationError(
                    "the run folder is a mount point: it cannot be created atomically",
                    file=str(run_dir), field="--out", value=str(run_dir),
                    hint=f"give a new folder inside it, e.g. {run_dir / 'run1'}")
            _remove_stale_creations(run_dir)
            tmp = run_dir.parent / f"{_creating_prefix(run_dir)}{os.getpid()}-{os.urandom(4).hex()}"
            tmp.mkdir()
        except OSError as exc:
            raise _cannot_create(run_dir, exc) from None
        try:
            cls._populate(tmp, run_dir, bench, sequence, full_metadata=build_metadata(
                bench, sequence, run_id, now) | meta, run_id=run_id, now=now, clock=clock)
            os.rename(tmp, run_dir)  # the commit point (replaces an empty run_dir)
            _fsync_dir(run_dir.parent)
        except BaseException as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(exc, OSError | sqlite3.Error):
                raise _cannot_create(run_dir, exc) from None
            raise
        conn: sqlite3.Connection | None = None
        try:
            conn = cls._connect(run_dir / DB_NAME)
            store = cls(run_dir, conn, run_id, clock)
            store.mark_in_use()
        except (OSError, sqlite3.Error) as exc:
            # the disk filled just after the rename: nothing is measured yet, so the new folder
            # is taken back and a full disk leaves nothing behind (as before the rename)
            if conn is not None:
                with contextlib.suppress(sqlite3.Error):
                    conn.close()
            shutil.rmtree(run_dir, ignore_errors=True)
            raise _cannot_create(run_dir, exc) from None
        return store

    @classmethod
    def _populate(cls, folder: Path, run_dir: Path, bench: BenchConfig, sequence: SequenceConfig,
                  *, full_metadata: dict[str, Any], run_id: str, now: float,
                  clock: Callable[[], float]) -> None:
        """Write a new run's files and database into ``folder`` (to become ``run_dir``), synced."""
        for sub in ("plots", "exports"):
            (folder / sub).mkdir()
        write_atomic(folder / "bench.yaml", bench.text.encode("utf-8"))
        write_atomic(folder / "sequence.yaml", sequence.text.encode("utf-8"))
        write_atomic(folder / "bench.resolved.json",
                     json.dumps(_jsonable({"sources": [str(p) for p in bench.sources],
                                           "config_hash": bench.config_hash,
                                           "content": bench.data}), indent=2).encode())
        write_atomic(folder / "metadata.json",
                     json.dumps(_jsonable(full_metadata), indent=2).encode())
        make_reserve(folder)
        conn = cls._connect(folder / DB_NAME)
        try:
            conn.execute("BEGIN IMMEDIATE")
            for stmt in _SCHEMA.strip().split(";"):
                if stmt.strip():
                    conn.execute(stmt)
            conn.execute("INSERT INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            conn.execute("INSERT INTO meta VALUES ('clean_close', '1')")
            # the content the hashes below are of, so a resume can name what changed in the copies
            conn.executemany("INSERT INTO meta VALUES (?, ?)",
                             [(BENCH_CONTENT, canonical_json(bench.data)),
                              (SEQUENCE_CONTENT, canonical_json(sequence.data)),
                              (RUN_INPUTS, canonical_json(_jsonable(
                                  {k: full_metadata.get(k) for k in RUN_INPUT_KEYS})))])
            conn.execute("INSERT INTO runs VALUES (?, 'created', ?, ?, ?, ?)",
                         (run_id, now, now, bench.config_hash, sequence.config_hash))
            conn.execute("INSERT INTO events (time, kind, phase, field, instrument, data) "
                         "VALUES (?, 'run_created', NULL, NULL, NULL, ?)",
                         (clock(), dumps({"run_dir": str(run_dir)})))
            conn.execute("COMMIT")
        finally:
            conn.close()  # checkpoints the WAL into run.sqlite and removes it
        for sub in ("plots", "exports", "."):
            _fsync_dir(folder / sub)

    @classmethod
    def open(cls, run_dir: str | Path, *, clock: Callable[[], float] = time.time,
             read_only: bool = False, wal_merged: bool = False) -> RunStore:
        """Open an existing run; refuses a missing database, a database whose write-ahead log
        is missing, or another schema version.

        ``wal_merged`` (``resume --wal-merged``): the operator says an SQLite tool merged the
        killed run's WAL into ``run.sqlite``; the file is then accepted when it is intact and
        holds the last point log.jsonl records (:func:`_check_merged`), and the event
        ``wal_merged_accepted`` is recorded (:attr:`wal_merged` is then True).

        ``read_only``: the caller only reads (export, report). Where the folder or the database
        cannot be written (read-only media) the database is then opened read-only — immutable
        when it has no WAL, so SQLite needs no ``-shm`` file — instead of refused;
        :attr:`writable` says which."""
        run_dir = Path(run_dir)
        db = run_dir / DB_NAME
        if not db.is_file():
            raise ConfigurationError("no run database here", file=str(db),
                                     hint="give the folder of a run made by `bsdf-bench run`")
        for name in (db, _wal(db), _shm(db)):  # SQLite would write through a link
            require_regular(name, hint="put the file itself in place of the link (cp "
                                       "--remove-destination TARGET LINK)")
        wal_missing = not _wal_present(db)  # before connecting: a connection creates one
        writable = not read_only or (is_writable(run_dir) and os.access(db, os.W_OK))
        conn: sqlite3.Connection | None = None
        try:
            conn = cls._connect(db) if writable else _connect_read_only(db)
            tables = {str(r[0]) for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type='table'").fetchall()}
            if wal_missing and "meta" not in tables:
                raise _wal_missing(db)
            row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            clean = conn.execute("SELECT value FROM meta WHERE key='clean_close'").fetchone()
            merged = wal_missing and clean is not None and clean[0] == "0"
            if merged and not (wal_merged and writable):
                raise _wal_missing(db)
            if merged:
                _check_merged(conn, db)
            run = conn.execute("SELECT run_id FROM runs").fetchone()
        except sqlite3.DatabaseError as exc:
            if conn is not None:
                conn.close()
            if not writable and _wal(db).exists() and not _shm(db).exists():
                raise ConfigurationError(
                    f"the run folder is read-only and {_shm(db).name} is missing: SQLite "
                    f"cannot read the write-ahead log {_wal(db).name} without it",
                    file=str(db), hint="copy the whole run folder to writable storage and use "
                                       "the copy") from None
            raise ConfigurationError(f"not a run database ({exc})", file=str(db),
                                     hint="the file is damaged or not from bsdf-instrument") \
                from None
        except ConfigurationError:
            if conn is not None:
                conn.close()
            raise
        version = int(row[0]) if row else None
        if version not in READABLE_VERSIONS or run is None:
            conn.close()
            newer = version is not None and version > SCHEMA_VERSION
            raise ConfigurationError(
                f"run database schema version {version}, this software reads version "
                f"{SCHEMA_VERSION}", file=str(db), field="meta.schema_version", value=version,
                hint="use a newer bsdf-instrument" if newer else
                "use the bsdf-instrument version that wrote it, or export it there")
        missing = _missing_tables(tables, int(version))  # type: ignore[arg-type]
        if missing:
            conn.close()
            raise ConfigurationError(
                f"the run database is damaged: table {', '.join(missing)} is missing",
                file=str(db), value=missing,
                hint="restore run.sqlite (with its -wal file) from a copy of the run folder")
        if version != SCHEMA_VERSION and writable and not read_only:  # a reader changes nothing
            _migrate(conn, int(version))  # type: ignore[arg-type]
            version = SCHEMA_VERSION
        store = cls(run_dir, conn, str(run[0]), clock)
        store.writable = writable
        store.schema_version = int(version)  # type: ignore[arg-type]
        if merged:
            store.record_event("wal_merged_accepted", db=str(db))
            store.wal_merged = True
        return store

    def mark_in_use(self) -> None:
        """Note in the database file itself (checkpointed) that the run is open for writing,
        until :meth:`close`: a copy of ``run.sqlite`` without its WAL is then recognised as
        one (:meth:`open` refuses it) rather than read as a run with fewer points."""
        with self._lock:
            self._conn.execute("INSERT OR REPLACE INTO meta VALUES ('clean_close', '0')")
            with contextlib.suppress(sqlite3.Error):  # RESTART keeps the WAL's header on disk
                self._conn.execute("PRAGMA wal_checkpoint(RESTART)")
            self._in_use = True

    @staticmethod
    def _connect(db: Path) -> sqlite3.Connection:
        conn = sqlite3.connect(db, isolation_level=None, check_same_thread=False, timeout=10.0)
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        except sqlite3.DatabaseError:
            conn.close()
            raise
        if str(mode).lower() != "wal":
            conn.close()
            raise ConfigurationError(f"cannot use WAL journaling here (got {mode!r})",
                                     file=str(db), hint="put the run folder on a local disk")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        return conn

    def close(self) -> None:
        """Close the database; a run marked in use is marked closed cleanly first (SQLite then
        checkpoints the WAL into run.sqlite and removes it, where the disk has room). A reader
        that was the last connection of a run left open (killed) has just had SQLite move that
        WAL into run.sqlite: it marks the file complete, so it is not taken for a copy that lost
        its WAL."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            left_open = False
            with contextlib.suppress(sqlite3.Error):
                if self._in_use:
                    self._mark_closed()
                elif self.writable:
                    row = self._conn.execute(
                        "SELECT value FROM meta WHERE key='clean_close'").fetchone()
                    left_open = row is not None and row[0] == "0"
            self._in_use = False
            self._conn.close()
            db = self.run_dir / DB_NAME
            if left_open and not _wal_present(db):
                _mark_complete(db)

    def _mark_closed(self) -> None:
        """Mark the run closed cleanly; on a full disk, free the space reserve and try again
        (else the WAL checkpointed at close leaves a file marked open and no WAL, which
        :meth:`open` would take for a copy that lost its WAL)."""
        try:
            self._conn.execute("INSERT OR REPLACE INTO meta VALUES ('clean_close', '1')")
        except sqlite3.Error:
            if not self.release_reserve():
                raise
            self._conn.execute("INSERT OR REPLACE INTO meta VALUES ('clean_close', '1')")

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # a store dropped unclosed is closed cleanly
            self.close()

    def __enter__(self) -> RunStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- paths -----------------------------------------------------------------------------
    @property
    def plots_dir(self) -> Path:
        return self.run_dir / "plots"

    @property
    def exports_dir(self) -> Path:
        return self.run_dir / "exports"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "log.jsonl"

    def path_in_run(self, relative: str | PurePath) -> Path:
        """A path inside the run folder (no absolute paths, no ``..``); parents created."""
        p = confined(self.run_dir, relative)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    # --- metadata and status ---------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """metadata.json, read with the configuration reader's cap (a regular file, 1 MiB)."""
        from bsdf_instrument.config.yamlio import read_text

        path = self.run_dir / "metadata.json"
        try:
            data = json.loads(read_text(path))
        except ValueError as exc:
            raise ConfigurationError(f"unreadable run metadata: {exc}", file=str(path)) from None
        if not isinstance(data, dict):
            raise ConfigurationError("run metadata is not a JSON object", file=str(path),
                                     value=type(data).__name__)
        refuse_surrogates(data, path)
        return data

    def update_metadata(self, **items: object) -> None:
        """Add or replace metadata items (atomic rewrite of metadata.json)."""
        with self._lock:
            meta = self.metadata | items
            write_atomic(self.run_dir / "metadata.json",
                         json.dumps(_jsonable(meta), indent=2).encode())

    @property
    def status(self) -> str:
        with self._lock:
            return str(self._conn.execute("SELECT status FROM runs").fetchone()[0])

    def set_status(self, status: str) -> None:
        """Record the run's status. On a full disk the space reserve is freed and the write
        tried once more, so a run's outcome is recorded even when its last point was not; a
        finished run gives its reserve back."""
        if status not in STATUSES:
            raise ValueError(f"unknown run status {status!r}; one of {', '.join(STATUSES)}")
        self.settle_points()  # a pause or an outcome never runs ahead of a point's commit
        try:
            self._set_status(status)
        except StoreError as exc:
            if not exc.full or not self.release_reserve():
                raise
            self._set_status(status)
        if status == "finished":  # nothing is written into a finished run: give the space back
            self.release_reserve()

    def _set_status(self, status: str) -> None:
        with self._tx() as c:
            c.execute("UPDATE runs SET status=?, updated=?", (status, self._clock()))
            self._event(c, "status", None, None, None, {"status": status})

    def recorded_hashes(self) -> tuple[str | None, str | None]:
        """(bench, sequence) config hashes recorded when the run was created."""
        with self._lock:
            row = self._conn.execute("SELECT bench_hash, sequence_hash FROM runs").fetchone()
        return row[0], row[1]

    def meta_value(self, key: str) -> str | None:
        with self._lock:
            row = self._conn.execute("SELECT value FROM meta WHERE key=?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def set_meta(self, key: str, value: str) -> None:
        with self._tx() as c:
            c.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    def release_reserve(self) -> bool:
        """Delete the run folder's space reserve (True if there was one to free)."""
        try:
            (self.run_dir / RESERVE_FILE).unlink()
        except OSError:
            return False
        return True

    # --- events ----------------------------------------------------------------------------
    def record_event(self, kind: str, phase: str | None = None, field: int | None = None,
                     instrument: str | None = None, **data: object) -> None:
        with self._tx() as c:
            self._event(c, kind, phase, field, instrument, data)

    def _event(self, c: sqlite3.Connection, kind: str, phase: str | None, field: int | None,
               instrument: str | None, data: dict[str, object]) -> None:
        c.execute("INSERT INTO events (time, kind, phase, field, instrument, data) "
                  "VALUES (?, ?, ?, ?, ?, ?)",
                  (self._clock(), kind, phase, None if field is None else int(field), instrument,
                   dumps(data)))

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        q = "SELECT time, kind, phase, field, instrument, data FROM events"
        args: tuple[object, ...] = ()
        if kind is not None:
            q, args = q + " WHERE kind=?", (kind,)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY id", args).fetchall()
        return [{"time": t, "kind": k, "phase": p, "field": f, "instrument": i, **loads(d)}
                for t, k, p, f, i, d in rows]

    # --- characterisation and calibration --------------------------------------------------
    def save_characterisation(self, data: dict[str, Any]) -> None:
        with self._tx() as c:
            c.execute("INSERT INTO characterisation (saved, data) VALUES (?, ?)",
                      (self._clock(), dumps(data)))

    def load_characterisation(self) -> dict[str, Any] | None:
        """The latest saved characterisation (numpy arrays restored), or None."""
        with self._lock:
            row = self._conn.execute(
                "SELECT data FROM characterisation ORDER BY id DESC LIMIT 1").fetchone()
        return None if row is None else loads(row[0])

    def save_calibration(self, table: dict[str, Any], iterations: list[dict[str, Any]]) -> None:
        """A compensation table (``CompensationTable.to_dict()``) and the iteration history.

        Each iteration dict should hold ``iteration`` (0 = theoretical alignment, before any
        compensation) and ``orientation_error``: (K, 3) rad per field, resolved on the S0 axes
        (report.py plots these).
        """
        with self._tx() as c:
            c.execute("INSERT INTO calibration (saved, table_json, iterations_json) "
                      "VALUES (?, ?, ?)", (self._clock(), dumps(table), dumps(iterations)))

    def load_calibration(self) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
        """The latest (table, iterations), or None."""
        with self._lock:
            row = self._conn.execute("SELECT table_json, iterations_json FROM calibration "
                                     "ORDER BY id DESC LIMIT 1").fetchone()
        return None if row is None else (loads(row[0]), loads(row[1]))

    def calibration_digest(self) -> str | None:
        """sha256 of the latest calibration as stored (table and iterations), or None: what a
        run reusing this one's table records and verifies (the table it started with)."""
        with self._lock:
            row = self._conn.execute("SELECT table_json, iterations_json FROM calibration "
                                     "ORDER BY id DESC LIMIT 1").fetchone()
        if row is None:
            return None
        return hashlib.sha256(f"{row[0]}\n{row[1]}".encode()).hexdigest()

    # --- steps of characterise and calibrate -------------------------------------------------
    def add_step(self, phase: str, kind: str, key: str, data: dict[str, Any]) -> bool:
        """Store one measurement of a phase other than acquire as it is made (an SMR, a
        detector angle, a calibration try or verification), in its own transaction, fsynced
        like a point. False when (phase, kind, key) is stored already (the first stands)."""
        with self._tx() as c:
            return c.execute("INSERT OR IGNORE INTO steps (phase, kind, key, saved, data) "
                             "VALUES (?, ?, ?, ?, ?)",
                             (phase, kind, key, self._clock(), dumps(data))).rowcount == 1

    def steps(self, phase: str, kind: str | None = None) -> dict[tuple[str, str], Any]:
        """The stored steps of ``phase`` (of one ``kind`` with it) in the order they were made:
        ``{(kind, key): data}`` (numpy arrays restored); empty for a store older than the
        table (read-only)."""
        if self.schema_version < _TABLE_SINCE["steps"]:
            return {}
        q, args = "SELECT kind, key, data FROM steps WHERE phase=?", (phase,)
        if kind is not None:
            q, args = q + " AND kind=?", (phase, kind)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY id", args).fetchall()
        return {(str(k), str(key)): loads(d) for k, key, d in rows}

    def steps_after(self, row: int = 0) -> tuple[list[tuple[str, str, str, float, Any]], int]:
        """The steps stored after database row ``row`` in the order stored, each ``(phase,
        kind, key, saved, data)`` (``saved``: the store clock's time), and the last row read
        (``row`` when there is none): a follower (the bluesky documents of a run,
        :mod:`bsdf_instrument.facility.documents`) reads each step once, as
        :meth:`points_after` reads points."""
        if self.schema_version < _TABLE_SINCE["steps"]:
            return [], int(row)
        q = "SELECT id, phase, kind, key, saved, data FROM steps WHERE id > ? ORDER BY id"
        with self._lock:
            rows = self._conn.execute(q, (int(row),)).fetchall()
        return ([(str(p), str(k), str(key), float(t), loads(d)) for _, p, k, key, t, d in rows],
                int(rows[-1][0]) if rows else int(row))

    # --- points ----------------------------------------------------------------------------
    def settle_points(self) -> None:
        """Wait until the :attr:`point_writer`'s pending commit (if any) returned and report
        the committed points (:meth:`PointWriter.wait`); raises the writer's error. Only in
        the writer's owner thread (the phase's): other threads read what is committed."""
        writer = self.point_writer
        if writer is not None and writer.owner == threading.get_ident():
            writer.wait()

    def add_point(self, point: PointRecord) -> bool:
        """Store one point in its own transaction (``BEGIN IMMEDIATE … COMMIT``, fsynced with
        ``synchronous=FULL``). False if (phase, field_index) is stored."""
        q, a, b = point.joints, point.achieved, point.budget
        row = (_point_row(point) + (_NO_JOINTS if q is None else tuple(q))
               + (_NO_ACHIEVED if a is None else tuple(a)) + (None if b is None
                                                              else b.to_json(),))
        with self._tx() as c:
            return c.execute(_INSERT_POINT, row).rowcount == 1

    def _point_columns(self) -> tuple[str, ...]:
        v = self.schema_version
        return (_ALL_COLUMNS if v >= 5 else _ALL_COLUMNS[:-1] if v >= 4
                else _POINT_COLUMNS + JOINT_COLUMNS if v >= 2 else _POINT_COLUMNS)

    def points(self, phase: str | None = "acquire") -> list[PointRecord]:
        """Points of one phase (all phases with None), in field order."""
        self.settle_points()
        cols = self._point_columns()
        q = f"SELECT {', '.join(cols)} FROM points"
        args: tuple[object, ...] = ()
        if phase is not None:
            q, args = q + " WHERE phase=?", (phase,)
        with self._lock:
            rows = self._conn.execute(q + " ORDER BY phase, field_index", args).fetchall()
        return [_point_of(r) for r in rows]

    def point(self, phase: str, field_index: int) -> PointRecord | None:
        """The point of ``phase`` stored under ``field_index``, or None."""
        q = (f"SELECT {', '.join(self._point_columns())} FROM points WHERE phase=? AND "
             "field_index=?")
        with self._lock:
            row = self._conn.execute(q, (phase, int(field_index))).fetchone()
        return None if row is None else _point_of(row)

    def points_after(self, row: int = 0) -> tuple[list[PointRecord], int]:
        """The points stored after database row ``row``, in the order they were stored, and
        the last row read (``row`` when there is none): a reader following a run
        (``bsdf-bench view``) reads each point once instead of the whole table every time."""
        self.settle_points()
        q = (f"SELECT id, {', '.join(self._point_columns())} FROM points WHERE id > ? "
             "ORDER BY id")
        with self._lock:
            rows = self._conn.execute(q, (int(row),)).fetchall()
        return [_point_of(r[1:]) for r in rows], (int(rows[-1][0]) if rows else int(row))

    def point_arrays(self, phase_prefix: str = "acquire",
                     columns: Sequence[str] = ARRAY_COLUMNS) -> dict[str, np.ndarray]:
        """The points whose phase starts with ``phase_prefix`` ("" for all) as one float
        array per column (NULL → NaN), in (phase, field) order: one SQL query into numpy, no
        :class:`PointRecord` per point, for readers of whole runs (report, compare)."""
        self.settle_points()
        bad = [c for c in columns if c not in _ALL_COLUMNS or c in ("phase", BUDGET_COLUMN)]
        if bad:
            raise ValueError(f"point_arrays: not a numeric point column: {bad[0]!r}")
        have = set(self._point_columns())
        sel = ", ".join(c if c in have else "NULL" for c in columns)
        q = (f"SELECT {sel} FROM points WHERE substr(phase, 1, ?) = ? "
             "ORDER BY phase, field_index")
        with self._lock:
            rows = self._conn.execute(q, (len(phase_prefix), phase_prefix)).fetchall()
        data = np.array(rows, dtype=float).reshape(len(rows), len(columns))
        return {c: data[:, k] for k, c in enumerate(columns)}

    def done_indices(self, phase: str, fields: np.ndarray | None = None) -> set[int]:
        """The field indices of ``phase`` already stored. With the phase's ``fields`` ((N, 4)
        rad), every stored point must carry the angles of the field it is stored under: a
        point of another field (an edited sequence or store) would stand for a field never
        measured, so it is refused (ConfigurationError naming the run, phase and field)."""
        self.settle_points()
        with self._lock:
            rows = self._conn.execute("SELECT field_index, theta_i, phi_i, theta_s, phi_s FROM "
                                      "points WHERE phase=?", (phase,)).fetchall()
        if fields is not None:
            self._match_fields(phase, np.asarray(fields, float), rows)
        return {int(r[0]) for r in rows}

    def _match_fields(self, phase: str, fields: np.ndarray, rows: list[Any]) -> None:
        if not rows:
            return
        stored = np.asarray(rows, float)
        index = stored[:, 0].astype(np.int64)
        where = {"file": str(self.run_dir / DB_NAME), "hint": "the run's store and sequence "
                 "disagree: restore them as they were, or start a new run"}
        outside = np.flatnonzero((index < 0) | (index >= len(fields)))
        if outside.size:
            i = int(index[outside[0]])
            raise ConfigurationError(f"a point is stored for field {i} of phase {phase}, "
                                     f"which has {len(fields)} fields",
                                     field=f"points.{phase}[{i}]", value=i, **where)
        off = np.abs(stored[:, 1:] - fields[index]) > FIELD_MATCH_RAD
        bad = np.flatnonzero(off.any(axis=1))
        if bad.size:
            k = int(bad[0])
            i = int(index[k])
            was = np.round(np.degrees(stored[k, 1:]), 6).tolist()
            raise ConfigurationError(
                f"the point stored for field {i} of phase {phase} has [θi, φi, θs, φs] = {was} "
                f"deg, the field is {np.round(np.degrees(fields[i]), 6).tolist()} deg "
                f"({bad.size} such points)", field=f"points.{phase}[{i}]", value=was, **where)

    def integrity_check(self) -> list[str]:
        """``PRAGMA integrity_check`` rows: ``["ok"]`` when the database is intact."""
        with self._lock:
            return [str(r[0]) for r in self._conn.execute("PRAGMA integrity_check").fetchall()]

    # --- transactions ----------------------------------------------------------------------
    def _tx(self) -> _Transaction:
        return _Transaction(self)


class _Transaction:
    def __init__(self, store: RunStore):
        self.store = store

    def __enter__(self) -> sqlite3.Connection:
        self.store._lock.acquire()
        try:
            self.store._conn.execute("BEGIN IMMEDIATE")
        except BaseException:
            self.store._lock.release()
            raise
        return self.store._conn

    def __exit__(self, exc_type: object, exc: BaseException | None, tb: object) -> None:
        conn = self.store._conn
        try:
            if exc is not None:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                failure = _store_error(exc, self.store.run_dir / DB_NAME)
                if failure is not None:
                    raise failure from exc
                return
            try:
                conn.execute("COMMIT")
            except sqlite3.Error as commit_exc:
                # SQLite may already have rolled back (SQLITE_FULL, IOERR); if not, do it, so the
                # connection can still record the run's outcome
                if conn.in_transaction:
                    with contextlib.suppress(sqlite3.Error):
                        conn.execute("ROLLBACK")
                failure = _store_error(commit_exc, self.store.run_dir / DB_NAME)
                if failure is not None:
                    raise failure from commit_exc
                raise
        finally:
            self.store._lock.release()


#: what the caller does with a point once its commit returned: (point, inserted, tag)
PointReport = Callable[[PointRecord, bool, Any], None]


class PointWriter:
    """Commits points in a thread of its own while the caller computes what comes before its
    next motion command (issue 15), at most one point at a time.

    Each point is still its own ``BEGIN IMMEDIATE … COMMIT`` with ``synchronous=FULL``
    (:meth:`RunStore.add_point`, through the store's lock), run in the context variables of
    its :meth:`submit` (the log's phase and field). The caller (the owner: the thread that
    made the writer) calls :meth:`wait` before every motion command, at the phase's end and
    on its way out: it returns once no commit is pending and reports each committed point
    with ``report(point, inserted, tag)`` in that point's context — so no motion starts while
    a point is uncommitted, and a point is reported stored only after its commit returned. A
    failed commit (disk full: :class:`StoreError`) or anything raised in the thread is raised
    by the next :meth:`wait` (after the points committed before it are reported), once;
    nothing is swallowed. While the phase runs, the store holds the writer
    (:attr:`RunStore.point_writer`): a status change (a pause) and a read of the points wait
    for it too. :meth:`close` stops the thread."""

    def __init__(self, store: RunStore, report: PointReport) -> None:
        self._store = store
        self._report = report
        self.owner = threading.get_ident()
        self._cond = threading.Condition(threading.Lock())
        self._pending: tuple[contextvars.Context, PointRecord, Any] | None = None
        self._taken = False  # the pending point's commit has begun (in the thread or here)
        self._done: list[tuple[contextvars.Context, PointRecord, bool, Any]] = []
        self._error: BaseException | None = None
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="point-writer", daemon=True)
        self._thread.start()

    @property
    def pending(self) -> bool:
        """Whether a point is queued or committing."""
        with self._cond:
            return self._pending is not None

    def _run(self) -> None:
        cond = self._cond
        while True:
            with cond:
                while (self._pending is None or self._taken) and not self._closing:
                    cond.wait()
                if self._pending is None or self._taken:
                    return
                self._taken = True
            self._commit()

    def _commit(self) -> None:
        """Commit the pending point (taken by this thread); in the thread that took it."""
        cond = self._cond
        assert self._pending is not None
        context, point, tag = self._pending
        try:
            # looked up per point: tests and the benchmark wrap the store's add_point
            inserted = context.run(self._store.add_point, point)
        except BaseException as exc:  # raised in the owner's thread
            with cond:
                self._error, self._pending, self._taken = exc, None, False
                cond.notify_all()
            return
        with cond:
            self._done.append((context, point, bool(inserted), tag))
            self._pending, self._taken = None, False
            cond.notify_all()

    def submit(self, point: PointRecord, tag: Any = None) -> None:
        """Queue ``point`` for its commit (after :meth:`wait` for the one before, if any)."""
        if self.pending or self._done or self._error is not None:
            self.wait()
        with self._cond:
            if self._closing:
                raise RuntimeError("the point writer is closed")
            self._pending = (contextvars.copy_context(), point, tag)
            self._cond.notify_all()

    def committed(self) -> list[tuple[contextvars.Context, PointRecord, bool, Any]]:
        """Block until no commit is pending; the committed points not yet handed out (the
        part of :meth:`wait` that waits on the disk), and the writer's error, raised. A
        commit the thread has not begun yet is made here, in the caller's thread: where the
        caller held the GIL since the submit (pure computation, e.g. the zero-latency twin),
        handing it to the thread would only add two thread switches."""
        with self._cond:
            steal = self._pending is not None and not self._taken
            self._taken = self._taken or steal
        if steal:  # the thread has not begun it (it never got the GIL): commit it here
            self._commit()
        with self._cond:
            while self._pending is not None and self._error is None:
                self._cond.wait()
            done, self._done = self._done, []
            error, self._error = self._error, None
        if error is not None:
            self._hand_out(done)
            raise error
        return done

    def wait(self) -> None:
        """Block until no commit is pending, then report the committed points in order."""
        self._hand_out(self.committed())

    def _hand_out(self, done: list[tuple[contextvars.Context, PointRecord, bool, Any]]) -> None:
        for context, point, inserted, tag in done:
            context.run(self._report, point, inserted, tag)

    def close(self) -> None:
        """Stop the thread once what is queued is committed (its report is dropped: call
        :meth:`wait` first); idempotent."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread is not threading.current_thread():
            self._thread.join()


LOCK_FILE = ".lock"


class RunLock:
    """An exclusive lock on a run folder for as long as one process drives the run.

    Two processes on one run would move the same instruments and mix their points (the store
    keeps whichever came first). The lock is a ``flock`` on the run folder itself (its directory
    inode), not on a file in it: deleting or replacing ``.lock`` frees nothing, and renaming the
    folder keeps it locked. ``flock`` locks belong to the open file description and are
    independent of the POSIX record locks SQLite takes on ``run.sqlite`` (Linux, BSD, macOS;
    closing this descriptor cannot drop SQLite's locks, as closing an fd of ``run.sqlite``
    would). The kernel releases it when the process dies, so a killed run can be resumed at
    once. ``.lock`` only carries the holder's pid for the refusal message (written when the
    folder is writable); on Linux the pid is read from ``/proc/locks``, so the message names the
    holder even when ``.lock`` was deleted. POSIX only: where ``fcntl`` is missing no lock is
    taken.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return
        fd = os.open(self.run_dir, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _lock_holder(fd, self.path)
            os.close(fd)
            raise ConfigurationError(
                f"another bsdf-bench process (pid {holder}) is driving this run",
                file=str(self.run_dir), value=f"pid {holder}",
                hint="wait for it to end, or stop it (Ctrl-C aborts it through safing); two "
                     "processes would move the same instruments",
            ) from None
        self._fd = fd
        try:
            with contextlib.suppress(OSError), open_run_file(self.path) as pid:
                pid.write(f"{os.getpid()}\n".encode("ascii"))  # for the message only
        except ConfigurationError:  # a link or a folder in its place: never written through
            self.release()
            raise

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the descriptor drops the flock

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter exit os may already be gone
            self.release()


def _lock_holder(fd: int, pid_file: Path) -> str:
    """The pid holding the flock on ``fd``'s inode: ``/proc/locks`` (Linux), else the pid
    file, else "?"."""
    st = os.fstat(fd)
    inode = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    with contextlib.suppress(OSError, ValueError), \
            open("/proc/locks", encoding="ascii", errors="replace") as f:
        for line in f:  # "1: FLOCK  ADVISORY  WRITE 5620 fe:00:2147408 0 EOF"
            parts = line.split()
            if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == inode \
                    and int(parts[4]) > 0:
                return parts[4]
    with contextlib.suppress(OSError):
        text = pid_file.read_bytes()[:64].decode("ascii", "replace").strip()
        if text:
            return text
    return "?"


def build_metadata(bench: BenchConfig, sequence: SequenceConfig, run_id: str,
                   start: float) -> dict[str, Any]:
    """The ASTM E2387 items a run records, from the bench and sequence."""
    from bsdf_instrument import __version__

    o = bench.optics
    return {
        "run_id": run_id,
        "start_time": _iso(start),
        "software": {"name": "bsdf-instrument", "version": __version__},
        "sample": dict(sequence.sample),
        "operator": sequence.operator,
        "bench": {"name": bench.name, "file": str(Path(bench.path).resolve()),
                  "config_hash": bench.config_hash},
        "sequence": {"name": sequence.name, "file": str(Path(sequence.path).resolve()),
                     "config_hash": sequence.config_hash},
        "wavelength_m": o.wavelength_m if o else None,
        "bandwidth_m": o.bandwidth_m if o else None,
        "incident_polarisation": o.incident_polarisation if o else None,
        "detected_polarisation": o.detected_polarisation if o else None,
        "omega_det_sr": o.omega_det_sr if o else None,
        "pinhole_diameter_m": o.pinhole_diameter_m if o else None,
        "focal_length_m": o.focal_length_m if o else None,
        "spot_diameter_m": o.spot_diameter_m if o else None,
        "omega_det_u_rel": o.omega_det_u_rel if o else None,
        "detector_linearity_u_rel": o.detector_linearity_u_rel if o else None,
        "source_drift_rel_per_h": o.source_drift_rel_per_h if o else None,
        "quantity": "BRDF = S_scat / (S_src · Ω_det · cos θi), sr^-1 (paper eq. 1)",
        "angles": "θi, φi, θs, φs in the sample frame S3 (normal +Z, the orientation mark on "
                  "+X; φ from +Y towards −X, eq. 11: V = (−sin θ sin φ, sin θ cos φ, cos θ)); "
                  "stored in rad, exported in deg",
        "scale": "absolute (S_src measured through the same detector at β = 0)",
    }
