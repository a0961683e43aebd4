"""Find a driver class from a bench file's ``driver:`` value and build it.

Trust boundary: code is loaded only from (1) the built-in short names below, (2) distributions that
registered a name under the entry-point group ``bsdf_instrument.drivers``, or (3) an explicit
``package.module:Class`` path written in the bench file. Nothing else in a bench or sequence file is
ever imported or evaluated.

Every driver class is built the same way::

    cls.from_config(name=..., address=..., options={...}, context=DriverContext(...))

``from_config`` has a default implementation on :class:`DriverFactoryMixin`; drivers with special
needs (the twin's ``sim`` drivers need the twin) override it.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.clock import SYSTEM_CLOCK, Clock
from drivers.errors import ConfigurationError
from drivers.interfaces import ROLES, Instrument

ENTRY_POINT_GROUP = "bsdf_instrument.drivers"

#: short name -> {role: "module:Class"}; a name can serve several roles (``sim``).
BUILTIN: dict[str, dict[str, str]] = {
    "leica-emscon": {"tracker": "drivers.leica_emscon.driver:EmsconTracker"},
    "ur": {"robot": "drivers.universal_robots.driver:URRobot"},
    "esp301": {"stage": "drivers.esp301:ESP301Stage"},
    "keithley6485": {"radiometer": "drivers.keithley6485:Keithley6485"},
    "keithley6487": {"radiometer": "drivers.keithley6485:Keithley6487"},
    "sim": {
        "tracker": "sim.twin.backends:SimTracker",
        "robot": "sim.twin.backends:SimRobot",
        "stage": "sim.twin.backends:SimStage",
        "radiometer": "sim.twin.backends:SimRadiometer",
    },
}


@dataclass
class DriverContext:
    """What a driver may need from the application besides its own config.

    ``visa_library`` selects the pyvisa back end (``@py``, ``/path/file.yaml@sim``); ``twin`` is
    the bench twin for ``sim`` drivers; ``clock`` is injected everywhere. ``visa_resolver`` turns
    symbolic library names of bench files (``packaged:keithley6485``) into real specs; it is
    applied to the context's library and to an instrument's ``options.visa_library``.
    """

    visa_library: str = "@py"
    resource_manager: Any = None
    twin: Any = None
    clock: Clock = SYSTEM_CLOCK
    visa_resolver: Callable[[str], str] | None = None
    extras: dict[str, Any] = field(default_factory=dict)

    def resolve(self, spec: str) -> str:
        return self.visa_resolver(spec) if self.visa_resolver else spec


def _load(path: str, *, what: str) -> type:
    module_name, sep, attr = path.partition(":")
    if not sep or not module_name or not attr:
        names = sorted(known_names())
        close = difflib.get_close_matches(what, names, n=1)
        raise ConfigurationError(
            f"driver {what!r} is neither a registered name nor a 'package.module:Class' path",
            field="driver",
            value=what,
            hint=(f"did you mean {close[0]!r}? " if close else "")
            + f"known names: {', '.join(names)}",
        )
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigurationError(
            f"cannot import module {module_name!r} for driver {what!r}: {exc}",
            field="driver",
            value=what,
        ) from exc
    try:
        obj = getattr(module, attr)
    except AttributeError as exc:
        raise ConfigurationError(
            f"module {module_name!r} has no class {attr!r}", field="driver", value=what
        ) from exc
    if not isinstance(obj, type):
        raise ConfigurationError(f"{path!r} is not a class", field="driver", value=what)
    return obj


def _entry_point_names() -> dict[str, str]:
    from importlib.metadata import entry_points  # here: a built-in driver needs no metadata

    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def known_names() -> set[str]:
    return set(BUILTIN) | set(_entry_point_names())


def resolve(driver: str, role: str) -> type[Instrument]:
    """The class for ``driver`` (short name or ``module:Class``) in ``role``."""
    if role not in ROLES:
        raise ConfigurationError(
            f"unknown instrument role {role!r}", field="role", value=role,
            hint=f"roles are {', '.join(ROLES)}",
        )
    if driver in BUILTIN:
        paths = BUILTIN[driver]
        if role not in paths:
            raise ConfigurationError(
                f"driver {driver!r} has no {role} back end",
                field="driver",
                value=driver,
                hint=f"it serves: {', '.join(paths)}",
            )
        cls = _load(paths[role], what=driver)
    else:
        eps = _entry_point_names()
        cls = _load(eps.get(driver, driver), what=driver)
    base = ROLES[role]
    if not issubclass(cls, base):
        raise ConfigurationError(
            f"{cls.__module__}.{cls.__qualname__} is not a {base.__name__}",
            field="driver",
            value=driver,
        )
    return cls


def create(
    role: str,
    driver: str,
    *,
    name: str,
    address: str,
    options: Mapping[str, Any] | None = None,
    context: DriverContext | None = None,
) -> Instrument:
    """Build (not connect) the instrument a bench file describes."""
    cls = resolve(driver, role)
    ctx = context or DriverContext()
    opts = dict(options or {})
    if "visa_library" in opts:
        opts["visa_library"] = ctx.resolve(str(opts["visa_library"]))
    if ctx.visa_resolver is not None:
        ctx = DriverContext(**{**ctx.__dict__, "visa_library": ctx.resolve(ctx.visa_library)})
    factory = getattr(cls, "from_config", None)
    if factory is None:
        raise ConfigurationError(
            f"{cls.__qualname__} has no from_config()", field="driver", value=driver
        )
    try:
        return factory(name=name, address=address, options=opts, context=ctx)
    except TypeError as exc:
        raise ConfigurationError(
            f"bad options for driver {driver!r}: {exc}", field="options", value=opts
        ) from exc


class DriverFactoryMixin:
    """Default ``from_config``: ``cls(name, address, **options, visa_library=..., clock=...)``.

    Drivers whose ``__init__`` takes ``visa_library``/``resource_manager``/``clock`` keywords get
    them from the context.
    """

    @classmethod
    def from_config(
        cls,
        *,
        name: str,
        address: str,
        options: dict[str, Any],
        context: DriverContext,
    ) -> Any:
        kwargs = dict(options)
        kwargs.setdefault("visa_library", context.visa_library)
        if context.resource_manager is not None:
            kwargs.setdefault("rm", context.resource_manager)
        kwargs.setdefault("clock", context.clock)
        return cls(name, address, **kwargs)
