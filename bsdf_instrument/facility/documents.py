"""A run as event-model documents, built from its run store: one start, one descriptor per
stream, one event per stored point or step, one stop (docs/facility.md, Documents).

:class:`RunDocuments` follows a store: :meth:`RunDocuments.new` returns the documents of the
rows stored since its last call (:meth:`RunStore.points_after`, :meth:`RunStore.steps_after`).
The export of a past run (``bsdf-bench export --format bluesky-jsonl``) calls it once over the
whole store; the live sink (``run --publish``) calls it each time the run stores a point or a
step. Both therefore make the same documents, with the same uids (UUID5 from the run's id and
start time), and a run exported twice gives the same file.

Streams: an acquire phase's points are the stream named after the phase (``acquire``,
``acquire-2``); the measurements of characterise and calibrate are ``<phase>_<kind>``
(``characterise_smr``, ``characterise_detector``, ``calibrate_try``, ``calibrate_verify``),
their nested fields flattened with ``_``. Composed through ``event_model.compose_run``, which
validates each document against event-model's schemas.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bsdf_instrument.store import PointRecord, RunStore

Document = tuple[str, dict[str, Any]]

#: step kinds that are plans, not measurements (acquire's visiting order)
SKIPPED_STEP_KINDS = frozenset({"order"})
#: run status → (stop ``exit_status``, default reason); a status not here has no stop yet
EXIT_STATUS = {
    "finished": ("success", ""),
    "aborted": ("abort", "aborted"),
    "faulted": ("fail", "faulted"),
    "paused": ("abort", "paused for an operator: `bsdf-bench resume` continues it"),
}
_NAMESPACE = uuid.UUID("6f1c3a52-3c1e-5b8e-9d7a-0b5d1f0e2a41")
_BAD_KEY = re.compile(r"[./]")
#: unit of a step field by the end of its name (the code's own naming: ``error_arcsec``...)
_SUFFIX_UNITS = (("_arcsec", "arcsec"), ("_rad", "rad"), ("_deg", "deg"), ("_m", "m"),
                 ("_s", "s"), ("_A", "A"))


@dataclass(frozen=True)
class PointKey:
    """One data key of the points stream: a :class:`PointRecord` attribute and its description."""

    name: str
    dtype: str
    units: str | None
    source: str
    shape: tuple[int, ...] = ()


_ANGLE = "sequence (commanded, sample frame S3)"
POINT_KEYS = (
    PointKey("field_index", "integer", None, "sequence (index in the phase's grid)"),
    PointKey("theta_i", "number", "rad", _ANGLE),
    PointKey("phi_i", "number", "rad", _ANGLE),
    PointKey("theta_s", "number", "rad", _ANGLE),
    PointKey("phi_s", "number", "rad", _ANGLE),
    PointKey("beta", "number", "rad", "stage"),
    PointKey("s_scat", "number", "A", "radiometer (dark subtracted)"),
    PointKey("s_scat_std", "number", "A", "radiometer"),
    PointKey("s_src", "number", "A", "radiometer (source reference at beta = 0)"),
    PointKey("s_dark", "number", "A", "radiometer (dark)"),
    PointKey("bsdf", "number", "1/sr", "computed: S_scat / (S_src Omega_det cos theta_i)"),
    PointKey("bsdf_std", "number", "1/sr", "computed (error budget)"),
    PointKey("orientation_error", "number", "rad", "calibration / fine control (estimate)"),
    PointKey("true_bsdf", "number", "1/sr", "twin (ground truth; null on a real bench)"),
    PointKey("joints", "array", "rad", "robot (joint positions at the point)", (6,)),
    PointKey("achieved", "array", "rad", "tracker (theta_i, phi_i, theta_s, phi_s measured at "
             "the point; null where not measured)", (4,)),
)


def _require_event_model() -> Any:
    try:
        import event_model
    except ImportError:
        from bsdf_instrument.facility import EXTRA_HINT
        from drivers.errors import ConfigurationError

        raise ConfigurationError("bluesky documents need event-model, which is not installed",
                                 field="--format", hint=EXTRA_HINT) from None
    return event_model


def _plain(v: Any) -> Any:
    """JSON-ready: arrays as lists, non-finite floats as null (strict JSON, no NaN)."""
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.generic):
        return _plain(v.item())
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _safe_key(key: str) -> str:
    """A key event-model accepts (no ``.`` or ``/``)."""
    return _BAD_KEY.sub("_", key)


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A step's nested fields as one flat mapping (``row_error_s0_rad``); values JSON-ready.
    A None leaf is left out (an absent part, e.g. a kept try's ``next``): the event gives it
    null where its stream has the key."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        name = _safe_key(f"{prefix}{k}")
        if v is None:
            continue
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "_"))
        else:
            out[name] = _plain(v)
    return out


def _data_key(name: str, value: Any, source: str) -> dict[str, Any]:
    """The DataKey of a step field, from its value and name."""
    shape: list[int] = []
    if isinstance(value, bool):
        dtype = "boolean"
    elif isinstance(value, int):
        dtype = "integer"
    elif isinstance(value, str):
        dtype = "string"
    elif isinstance(value, list):
        dtype, shape = "array", list(np.shape(np.asarray(value, dtype=object)))
    else:
        dtype = "number"
    units = "m" if name == "xyz" or name.endswith("_xyz") else next(
        (u for suffix, u in _SUFFIX_UNITS if name.endswith(suffix)), None)
    return {"dtype": dtype, "shape": shape, "units": units, "source": source}


def _point_data(p: PointRecord) -> dict[str, Any]:
    return {k.name: _plain(getattr(p, k.name)) for k in POINT_KEYS}


def point_data_keys() -> dict[str, dict[str, Any]]:
    return {k.name: {"dtype": k.dtype, "shape": list(k.shape), "units": k.units,
                     "source": k.source} for k in POINT_KEYS}


def _epoch(iso: object, fallback: float) -> float:
    if isinstance(iso, str):
        try:
            return _dt.datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()
        except ValueError:
            pass
    return fallback


class _Stream:
    """One descriptor and its event factory."""

    def __init__(self, name: str, keys: frozenset[str], compose_event: Any) -> None:
        self.name = name
        self.keys = keys
        self.compose_event = compose_event


class RunDocuments:
    """The documents of one run, made from its store as it is read (see the module docstring)."""

    def __init__(self, store: RunStore) -> None:
        self._em = _require_event_model()
        self.store = store
        meta = store.metadata
        created = store.events("run_created")
        self.time = _epoch(meta.get("start_time"), created[0]["time"] if created else 0.0)
        self.uid = str(uuid.uuid5(_NAMESPACE, f"{store.run_id}|{meta.get('start_time')}"))
        self._meta = meta
        self._bundle: Any = None
        self._streams: dict[str, list[_Stream]] = {}
        self._counts: dict[str, int] = {}
        self._point_row = 0
        self._step_row = 0
        self.stopped = False

    def _uid(self, what: str) -> str:
        return str(uuid.uuid5(uuid.UUID(self.uid), what))

    # --- start -------------------------------------------------------------------------------
    def start(self) -> Document:
        """The start document: the run's metadata (metadata.json: sample, operator, bench,
        sequence, optics...), the store's run id as ``sequencer_run_id``."""
        md = {_safe_key(str(k)): _plain(v) for k, v in self._meta.items()
              if k not in ("uid", "time")}
        md["sequencer_run_id"] = self.store.run_id
        md["run_folder"] = str(self.store.run_dir)
        self._bundle = self._em.compose_run(uid=self.uid, time=self.time, metadata=md)
        return "start", dict(self._bundle.start_doc)

    # --- events ------------------------------------------------------------------------------
    def new(self) -> list[Document]:
        """The descriptors and events of the points and steps stored since the last call, in
        the order their phases ran."""
        if self._bundle is None:
            raise RuntimeError("start() first")
        steps, self._step_row = self.store.steps_after(self._step_row)
        points, self._point_row = self.store.points_after(self._point_row)
        rows: list[tuple[str, int, Any]] = [(s[0], 0, s) for s in steps
                                            if s[1] not in SKIPPED_STEP_KINDS]
        rows += [(p.phase, 1, p) for p in points]
        if len({r[0] for r in rows}) > 1:  # several phases at once (an export): in run order
            order = {e["phase"]: k for k, e in enumerate(self.store.events("phase_started"))
                     if e["phase"] is not None}
            rank = {ph: order.get(ph, len(order)) for ph in {r[0] for r in rows}}
            rows.sort(key=lambda r: rank[r[0]])  # stable: storage order within a phase
        out: list[Document] = []
        for _, is_point, row in rows:
            out += self._point(row) if is_point else self._step(*row)
        return out

    def _stream(self, base: str, data_keys: Mapping[str, Any], time: float,
                hints: Mapping[str, Any] | None, out: list[Document]) -> _Stream:
        """The stream ``base`` (or a numbered sibling) whose keys cover ``data_keys``; a new
        descriptor (appended to ``out``) when none does."""
        keys = frozenset(data_keys)
        family = self._streams.setdefault(base, [])
        for s in family:
            if keys <= s.keys:
                return s
        name = base if not family else f"{base}_{len(family) + 1}"
        desc = self._bundle.compose_descriptor(
            name=name, data_keys=dict(data_keys), time=time, uid=self._uid(f"descriptor/{name}"),
            hints=dict(hints or {}))
        out.append(("descriptor", dict(desc.descriptor_doc)))
        s = _Stream(name, keys, desc.compose_event)
        family.append(s)
        return s

    def _event(self, s: _Stream, data: dict[str, Any], t: float) -> Document:
        full = {k: data.get(k) for k in sorted(s.keys)}
        seq = self._counts[s.name] = self._counts.get(s.name, 0) + 1
        ev = s.compose_event(data=full, timestamps=dict.fromkeys(full, t), time=t,
                             uid=self._uid(f"event/{s.name}/{seq}"))
        return "event", dict(ev)

    def _point(self, p: PointRecord) -> list[Document]:
        out: list[Document] = []
        s = self._stream(p.phase, point_data_keys(), p.time,
                         {"radiometer": {"fields": ["bsdf"]}}, out)
        out.append(self._event(s, _point_data(p), p.time))
        return out

    def _step(self, phase: str, kind: str, key: str, saved: float, data: Any) -> list[Document]:
        out: list[Document] = []
        flat = {"key": key, **flatten(data if isinstance(data, Mapping) else {"value": data})}
        source = f"{phase} {kind} (run.sqlite steps)"
        dks = {k: _data_key(k, v, source) for k, v in flat.items()}
        dks["key"]["source"] = f"{phase} {kind}: the step's key"
        s = self._stream(_safe_key(f"{phase}_{kind}"), dks, saved, None, out)
        out.append(self._event(s, flat, saved))
        return out

    # --- stop --------------------------------------------------------------------------------
    def stop(self) -> Document | None:
        """The stop document from the run's recorded outcome (:data:`EXIT_STATUS`); None while
        the store says the run is created or running (still going, or killed: resume it)."""
        status = self.store.status
        if status not in EXIT_STATUS or self.stopped:
            return None
        exit_status, reason = EXIT_STATUS[status]
        ended = self.store.events("run_ended")
        if ended:
            last = ended[-1]
            reason = str(last.get("error") or last.get("reason") or reason)
        marks = self.store.events("status")
        t = marks[-1]["time"] if marks else self.time
        self.stopped = True
        doc = self._bundle.compose_stop(exit_status=exit_status, reason=reason, time=t,
                                        uid=self._uid("stop"))
        return "stop", dict(doc)


def run_documents(store: RunStore) -> list[Document]:
    """Every document of a stored run, in order (no stop while it is created or running)."""
    docs = RunDocuments(store)
    out = [docs.start(), *docs.new()]
    stop = docs.stop()
    return out if stop is None else [*out, stop]


# --- validation and JSON lines ---------------------------------------------------------------
def validate(documents: Iterable[Document]) -> int:
    """Check each document against event-model's own schema (``schema_validators``); raises
    ``jsonschema.ValidationError`` on the first bad one. Returns how many were checked."""
    em = _require_event_model()
    n = 0
    for name, doc in documents:
        em.schema_validators[em.DocumentNames[name]].validate(doc)
        n += 1
    return n


def jsonl_line(name: str, doc: Mapping[str, Any]) -> str:
    """One line of a JSON-lines document file: ``[name, doc]`` (suitcase-jsonl's form), strict
    JSON (no NaN)."""
    return json.dumps([name, doc], allow_nan=False, ensure_ascii=False) + "\n"


def to_jsonl(documents: Iterable[Document]) -> str:
    return "".join(jsonl_line(n, d) for n, d in documents)


def read_jsonl(path: str | Path) -> Iterator[Document]:
    """The documents of a JSON-lines file, ``[name, doc]`` or ``{"name":..., "doc":...}`` per
    line (bluesky-tiled-plugins' backup form)."""
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            item = json.loads(line)
            if isinstance(item, Mapping):
                item = [item.get("name"), item.get("doc")]
            if (not isinstance(item, Sequence) or len(item) != 2 or not isinstance(item[0], str)
                    or not isinstance(item[1], Mapping)):
                raise ValueError(f"{path}:{n}: not a [name, doc] document line")
            yield item[0], dict(item[1])
