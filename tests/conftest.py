"""Shared fixtures: hypothesis profile, quiet third-party loggers."""

from __future__ import annotations

import logging

from hypothesis import settings

settings.register_profile("ci", deadline=None, max_examples=60, derandomize=True)
settings.load_profile("ci")

logging.getLogger("pyvisa").setLevel(logging.WARNING)
logging.getLogger("transitions").setLevel(logging.WARNING)
