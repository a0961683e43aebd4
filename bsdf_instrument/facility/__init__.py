"""Facility integration (the ``bluesky`` extra): event-model documents built from the run store
(:mod:`.documents`), a live sink fed as points are stored (:mod:`.publish`), a Tiled writer
(:mod:`.tiled_sink`), and ophyd-async devices (:mod:`.devices`) and bluesky plans (:mod:`.plans`)
over the bench's own instruments, guard and phase code. ``run.sqlite`` stays the source of
truth (resume reads it); the documents are derived from it. Nothing here is imported by the
core package or by ``bsdf-bench --help``: event_model, tiled, bluesky and ophyd_async are
imported where they are used (docs/facility.md, docs/facility_devices.md)."""

#: what ``pip install`` needs for this subpackage
EXTRA_HINT = "install the bluesky extra: pip install 'bsdf-instrument[bluesky]'"
