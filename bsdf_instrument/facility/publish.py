"""``bsdf-bench run --publish SPEC``: the run's event-model documents sent to document
consumers while it runs (docs/facility.md, Live).

The publisher is one more observer of the run (:attr:`RunContext.observers`): the phases tell
it when a point or a step is committed (``point_stored``, ``step_stored``), the runner when the
run starts and ends, and it reads what is new from the store with the same
:class:`~bsdf_instrument.facility.documents.RunDocuments` the export uses. No second
acquisition path: the documents are the store's rows. A sink that fails (a Tiled server gone)
is logged and dropped; the run goes on, and ``bsdf-bench export`` can send the documents later.

SPEC: ``jsonl`` (RUN_DIR/documents.jsonl), ``jsonl:PATH`` (one ``[name, doc]`` per line,
flushed per document so a consumer can follow it), ``tiled:URI`` (a Tiled server;
``TILED_API_KEY`` holds the key).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from drivers.errors import ConfigurationError

Sink = Callable[[str, Mapping[str, Any]], None]
#: the file ``--publish jsonl`` writes in the run folder
DEFAULT_JSONL = "documents.jsonl"
SCHEMES = ("jsonl", "tiled")


class JsonlSink:
    """Documents appended to a file as ``[name, doc]`` lines; the file must not exist yet."""

    def __init__(self, path: Path | None) -> None:
        self.path = None if path is None else Path(path)  # None: the run folder's, at attach
        self._f: IO[str] | None = None

    def __call__(self, name: str, doc: Mapping[str, Any]) -> None:
        from bsdf_instrument.facility.documents import jsonl_line

        if self._f is None:
            if self.path is None:
                raise RuntimeError("JsonlSink: no path (attach() gives the run folder's)")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "x", encoding="utf-8")  # noqa: SIM115 (kept open)
        self._f.write(jsonl_line(name, doc))
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _needs_extra(what: str, spec: str) -> ConfigurationError:
    from bsdf_instrument.facility import EXTRA_HINT

    return ConfigurationError(f"--publish {what} needs the bluesky extra, which is not "
                              "installed", field="--publish", value=spec, hint=EXTRA_HINT)


def parse_spec(spec: str) -> tuple[str, str]:
    """(scheme, target) of one ``--publish`` value, refused with a one-line error."""
    scheme, _, target = spec.partition(":")
    if scheme not in SCHEMES or (scheme == "tiled" and not target):
        raise ConfigurationError(f"unknown --publish target {spec!r}", field="--publish",
                                 value=spec,
                                 hint="jsonl, jsonl:PATH or tiled:URI (e.g. tiled:http://"
                                      "tiled.lab:8000, key in TILED_API_KEY)")
    try:
        import event_model  # noqa: F401
    except ImportError:
        raise _needs_extra(scheme, spec) from None
    if scheme == "tiled":
        try:
            import tiled.client  # noqa: F401
        except ImportError:
            raise _needs_extra(scheme, spec) from None
    return scheme, target


def open_sink(spec: str) -> Sink:
    """The sink of one spec, before the run folder is made (a Tiled server is connected to
    now, so a wrong URI or key is refused before anything is created or moves)."""
    scheme, target = parse_spec(spec)
    if scheme == "jsonl":
        if not target:
            return JsonlSink(None)
        path = Path(target)
        if path.exists():
            raise ConfigurationError("the --publish file exists already", file=str(path),
                                     field="--publish", value=spec,
                                     hint="give a new file (documents are never appended "
                                          "to another run's)")
        return JsonlSink(path)
    from bsdf_instrument.facility.tiled_sink import TiledSink

    try:
        return TiledSink.from_uri(target)
    except Exception as exc:
        raise ConfigurationError(f"cannot connect to the Tiled server: {exc}",
                                 field="--publish", value=spec,
                                 hint="check the URI and the API key (TILED_API_KEY)") from None


class Publisher:
    """An observer of one run sending its documents to ``sinks`` as the store records them."""

    def __init__(self, store: Any, sinks: Sequence[Sink], log: Any = None) -> None:
        from bsdf_instrument.facility.documents import RunDocuments

        self.docs = RunDocuments(store)
        self.sinks = list(sinks)
        self.log = log
        self.started = False
        self.sent = 0

    def __call__(self, event: str, data: Mapping[str, Any]) -> None:
        if event in ("run_started", "run_resumed") and not self.started:
            self.started = True
            self._send([self.docs.start(), *self.docs.new()])  # a resume: what is stored first
        elif not self.started:
            return
        elif event in ("point_stored", "step_stored"):
            self._send(self.docs.new())
        elif event == "run_ended":
            self.finish()

    def finish(self) -> None:
        """Send what is left and the stop document (once), then close the sinks."""
        if self.started and not self.docs.stopped:
            stop = self.docs.stop()
            self._send(self.docs.new() + ([] if stop is None else [stop]))
        self.close()

    def close(self) -> None:
        for sink in self.sinks:
            close = getattr(sink, "close", None)
            if callable(close):
                close()

    def _send(self, documents: list[tuple[str, dict[str, Any]]]) -> None:
        for name, doc in documents:
            for sink in list(self.sinks):
                try:
                    sink(name, doc)
                except Exception as exc:  # run.sqlite has it; export sends it later
                    self.sinks.remove(sink)
                    if self.log is not None:
                        self.log.error("publish_failed", sink=type(sink).__name__,
                                       document=name, error=str(exc),
                                       hint="the run goes on; `bsdf-bench export RUN --format "
                                            "bluesky-jsonl` makes its documents later")
            self.sent += 1


def open_sinks(specs: Sequence[str]) -> list[Sink]:
    return [open_sink(s) for s in specs]


def attach(prepared: Any, sinks: Sequence[Sink]) -> Publisher:
    """Add a publisher to ``sinks`` to the prepared run's observers (``jsonl`` without a path
    writes RUN_DIR/documents.jsonl)."""
    from sequences import logs

    for sink in sinks:
        if isinstance(sink, JsonlSink) and sink.path is None:
            sink.path = Path(prepared.run_dir) / DEFAULT_JSONL
    pub = Publisher(prepared.store, sinks, logs.get_logger("bsdf_instrument.facility"))
    prepared.sequencer.context.observers.append(pub)
    return pub
