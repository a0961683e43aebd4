"""Helpers of the facility tests: connected devices, a plan's documents."""

from __future__ import annotations

from typing import Any


def connected(session: Any) -> Any:
    """The session's devices, connected on the RunEngine's loop."""
    from bluesky.run_engine import call_in_bluesky_event_loop

    from bsdf_instrument.facility.devices import make_devices

    devices = make_devices(session)
    call_in_bluesky_event_loop(devices.connect())
    return devices


def documents(RE: Any, plan: Any) -> tuple[Any, list[tuple[str, dict[str, Any]]]]:
    """Run ``plan``; (the RunEngine's result, the (name, doc) pairs it emitted)."""
    docs: list[tuple[str, dict[str, Any]]] = []
    token = RE.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        result = RE(plan)
    finally:
        RE.unsubscribe(token)
    return result, docs
