"""Facility integration (the ``bluesky`` extra): event-model documents, Tiled, ophyd-async devices
and bluesky plans over the bench's own instruments, guard and phase code."""
