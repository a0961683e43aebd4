"""Start the four protocol emulators together (``bsdf-bench emulate`` and tests).

Each emulator module exposes ``make_<role>_emulator(host=, port=, clock=, model=)``; this module
only knows their names and the vendors' default ports. ``models`` (role → device model) lets the
bench twin stand behind the emulators for rehearsal (see ``sim.twin.rehearsal``).
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import ConfigurationError
from sim.emulators.base import LOOPBACK

#: role -> (module, factory, vendor default port)
EMULATORS: dict[str, tuple[str, str, int]] = {
    "tracker": ("sim.emulators.emscon", "make_tracker_emulator", 700),
    "robot": ("sim.emulators.ur", "make_robot_emulator", 29999),
    "stage": ("sim.emulators.esp301", "make_stage_emulator", 5001),
    "radiometer": ("sim.emulators.keithley", "make_radiometer_emulator", 5025),
}


def parse_ports(items: list[str] | None) -> dict[str, int]:
    """``["robot=0", "tracker=7000"]`` → {role: port}; errors name the item."""
    ports: dict[str, int] = {}
    for item in items or []:
        role, sep, value = item.partition("=")
        if not sep or role not in EMULATORS:
            raise ConfigurationError(
                f"expected ROLE=PORT with ROLE in {', '.join(EMULATORS)}", field="--port",
                value=item,
            )
        try:
            port = int(value)
        except ValueError:
            raise ConfigurationError("port is not an integer", field="--port", value=item) from None
        if not 0 <= port <= 65535:
            raise ConfigurationError("port must be in 0..65535", field="--port", value=item)
        ports[role] = port
    return ports


@dataclass
class EmulatorSet:
    """Running emulators by role, with their VISA addresses."""

    servers: dict[str, Any] = field(default_factory=dict)

    @property
    def addresses(self) -> dict[str, str]:
        return {role: srv.visa_address for role, srv in self.servers.items()}

    def stop(self) -> None:
        for srv in self.servers.values():
            with contextlib.suppress(Exception):
                srv.stop()


def start_emulators(
    *,
    host: str = LOOPBACK,
    ports: Mapping[str, int] | None = None,
    roles: tuple[str, ...] = tuple(EMULATORS),
    clock: Clock = SYSTEM_CLOCK,
    models: Mapping[str, Any] | None = None,
) -> EmulatorSet:
    """Start the emulators of ``roles``; on any failure stop the ones already started."""
    ports = dict(ports or {})
    models = dict(models or {})
    started = EmulatorSet()
    try:
        for role in roles:
            module, factory, default = EMULATORS[role]
            make = getattr(importlib.import_module(module), factory)
            srv = make(host=host, port=ports.get(role, default), clock=clock,
                       model=models.get(role))
            srv.start()
            started.servers[role] = srv
    except OSError as exc:
        started.stop()
        raise ConfigurationError(
            f"cannot listen for the {role} emulator: {exc}", field="--port",
            value=f"{role}={ports.get(role, EMULATORS[role][2])}",
            hint="pick another port, or 0 for a free one (vendor ports below 1024 need root)",
        ) from exc
    except BaseException:
        started.stop()
        raise
    return started


@contextlib.contextmanager
def running_emulators(**kwargs: Any) -> Iterator[EmulatorSet]:
    emus = start_emulators(**kwargs)
    try:
        yield emus
    finally:
        emus.stop()
