"""A module imported at its first use, for names a module needs only inside functions that some
commands never call.

``logs = lazy.module("sequences.logs")`` in :mod:`sequences.phases.common` lets the preflight
(``run --dry-run``, ``sequence check``) import the phases' planning and ordering code without
the run's logging (structlog, which pulls rich, asyncio, ...: a fifth of a second at start-up),
while ``logs.bound(...)`` in a phase works as before. The import happens on the first attribute
read, through :func:`importlib.import_module` (the import lock makes it safe from any thread);
attribute writes go to the real module, so a test's ``monkeypatch`` sees the same object.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class LazyModule:
    """Stands for the module ``name`` and imports it on the first attribute read."""

    __slots__ = ("_module", "_name")

    def __init__(self, name: str) -> None:
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_module", None)

    def _load(self) -> ModuleType:
        mod = self._module
        if mod is None:
            mod = importlib.import_module(self._name)
            object.__setattr__(self, "_module", mod)
        return mod

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._load(), attr)

    def __setattr__(self, attr: str, value: Any) -> None:
        setattr(self._load(), attr, value)

    def __delattr__(self, attr: str) -> None:
        delattr(self._load(), attr)

    def __repr__(self) -> str:
        state = "imported" if self._module is not None else "not imported yet"
        return f"<lazy module {self._name!r} ({state})>"


def module(name: str) -> Any:
    """A stand-in for ``import name`` that imports it on first use (typed ``Any``: put the real
    import under ``if TYPE_CHECKING:`` for the type checker)."""
    return LazyModule(name)
