"""A run for the bluesky ecosystem (the ``bluesky`` extra): event-model documents built from the
run store (:mod:`.documents`), a live sink fed as points are stored (:mod:`.publish`) and a
Tiled writer (:mod:`.tiled_sink`). ``run.sqlite`` stays the source of truth (resume reads it);
the documents are derived from it. Nothing here is imported by the core package or by
``bsdf-bench --help``: event_model and tiled are imported where they are used
(docs/facility.md)."""

#: what ``pip install`` needs for this subpackage
EXTRA_HINT = "install the bluesky extra: pip install 'bsdf-instrument[bluesky]'"
