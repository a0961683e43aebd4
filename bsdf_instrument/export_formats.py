"""The export formats `bsdf-bench export` writes (a small module: the CLI's argument parser and
the run summary's hint read it without importing the writers)."""

#: every ``--format`` value, points formats first
FORMATS = ("csv", "zemax", "abg", "lbnl-xml", "bluesky-jsonl", "tiled")
#: formats holding the whole run (every phase, start to stop), not one acquire phase's points
RUN_FORMATS = ("bluesky-jsonl", "tiled")
