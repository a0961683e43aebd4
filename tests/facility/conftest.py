"""Fixtures of the facility tests (the ``bluesky`` extra; each test module skips without it)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def RE():  # type: ignore[no-untyped-def]
    from bluesky import RunEngine

    engine = RunEngine({}, call_returns_result=True)
    yield engine
    if engine.state != "idle":
        engine.halt()
