"""A run's event-model documents written into a Tiled server, in the layout of bluesky's
TiledWriter (docs/facility.md, Tiled): a ``BlueskyRun`` container keyed by the start uid with
``start`` and ``stop`` in its metadata; per stream a ``BlueskyEventStream``/``composite``
container whose metadata is the descriptor (``data_keys`` with units, shape, source) and whose
table ``internal`` holds ``seq_num``, ``time`` and one column per data key, so a Tiled client
reads ``client[uid]["acquire"]["bsdf"].read()`` as an array.

Our own small writer on the public Tiled client API (``create_container``,
``create_appendable_table``, ``append_partition``, ``update_metadata``) rather than
bluesky-tiled-plugins, which the extra would otherwise have to pull in; N-d array keys are
stored flattened (the descriptor keeps their shape)."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

#: columns of the event table that are not data keys
RESERVED = ("seq_num", "time")


def _column(dtype: str, shape: list[int]) -> tuple[Any, Callable[[Any], Any]]:
    """(pyarrow type, value converter) of one data key."""
    import pyarrow as pa

    if dtype == "integer":
        return pa.int64(), lambda v: None if v is None else int(v)
    if dtype == "number":
        return pa.float64(), lambda v: None if v is None else float(v)
    if dtype == "boolean":
        return pa.bool_(), lambda v: None if v is None else bool(v)
    if dtype == "array":
        def flat(v: Any) -> Any:
            if v is None:
                return None
            a = np.asarray(v, dtype=float).ravel()
            return [None if not np.isfinite(x) else float(x) for x in a]
        return pa.list_(pa.float64()), flat
    return pa.string(), lambda v: v if v is None or isinstance(v, str) else json.dumps(v)


class _Table:
    def __init__(self, node: Any, schema: Any, convert: dict[str, Callable[[Any], Any]]):
        self.node = node
        self.schema = schema
        self.convert = convert
        self.rows: list[dict[str, Any]] = []

    def flush(self) -> None:
        import pyarrow as pa

        if self.rows:
            self.node.append_partition(0, pa.Table.from_pylist(self.rows, schema=self.schema))
            self.rows = []


class TiledSink:
    """A ``(name, doc)`` consumer writing one run into Tiled under ``client`` (a Tiled
    container client). ``batch_size`` events per stream are sent at once (1: live, each point
    readable as soon as it is stored; the rest is sent at stop)."""

    def __init__(self, client: Any, *, batch_size: int = 1) -> None:
        self.client = client
        self.batch_size = max(1, int(batch_size))
        self.run: Any = None
        self._tables: dict[str, _Table] = {}

    @classmethod
    def from_uri(cls, uri: str, *, batch_size: int = 1) -> TiledSink:
        """Connect to a Tiled server; the API key comes from ``TILED_API_KEY`` (Tiled's own
        variable) or the URI's ``?api_key=``."""
        from tiled.client import from_uri

        return cls(from_uri(uri), batch_size=batch_size)

    def __call__(self, name: str, doc: Mapping[str, Any]) -> None:
        handler = getattr(self, f"_{name}", None)
        if handler is None:
            raise ValueError(f"the Tiled sink takes start, descriptor, event, stop; got {name!r}")
        handler(doc)

    def _start(self, doc: Mapping[str, Any]) -> None:
        from tiled.structures.core import Spec

        self.run = self.client.create_container(
            key=doc["uid"], metadata={"start": dict(doc)}, specs=[Spec("BlueskyRun", "3.0")])

    def _descriptor(self, doc: Mapping[str, Any]) -> None:
        import pyarrow as pa
        from tiled.structures.core import Spec

        data_keys = doc["data_keys"]
        clash = [k for k in data_keys if k in RESERVED]
        if clash:
            raise ValueError(f"stream {doc.get('name')!r}: data key {clash[0]!r} is a column "
                             "Tiled reserves (seq_num, time)")
        meta = {k: v for k, v in doc.items() if k not in ("name", "object_keys", "run_start")}
        stream = self.run.create_container(
            key=doc["name"], metadata=meta,
            specs=[Spec("BlueskyEventStream", "3.0"), Spec("composite")])
        fields = [pa.field("seq_num", pa.int64()), pa.field("time", pa.float64())]
        convert: dict[str, Callable[[Any], Any]] = {}
        for key, dk in data_keys.items():
            typ, conv = _column(str(dk.get("dtype")), list(dk.get("shape") or []))
            fields.append(pa.field(key, typ))
            convert[key] = conv
        schema = pa.schema(fields)
        node = stream.create_appendable_table(schema, key="internal")
        self._tables[doc["uid"]] = _Table(node, schema, convert)

    def _event(self, doc: Mapping[str, Any]) -> None:
        table = self._tables[doc["descriptor"]]
        row = {"seq_num": int(doc["seq_num"]), "time": float(doc["time"])}
        row.update({k: conv(doc["data"].get(k)) for k, conv in table.convert.items()})
        table.rows.append(row)
        if len(table.rows) >= self.batch_size:
            table.flush()

    def _stop(self, doc: Mapping[str, Any]) -> None:
        self.flush()
        self.run.update_metadata({"stop": dict(doc)})

    def flush(self) -> None:
        for table in self._tables.values():
            table.flush()


def write_documents(client: Any, documents: Iterable[tuple[str, Mapping[str, Any]]],
                    *, batch_size: int = 10_000) -> Any:
    """Write a whole run's documents (a past run: batched); returns its run container."""
    sink = TiledSink(client, batch_size=batch_size)
    for name, doc in documents:
        sink(name, doc)
    sink.flush()
    return sink.run
