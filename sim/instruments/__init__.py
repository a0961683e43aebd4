"""pyvisa-sim instrument files (spec 1.1) shipped as package data, and helpers to open them.

Open one with ``pyvisa.ResourceManager(visa_library("keithley6485"))`` or pass
``visa_library=visa_library("esp301")`` to a driver. pyvisa caches one library (and its device
state) per file path, so tests that need fresh state copy the file (:func:`copy_to`).

The files are static (pyvisa-sim cannot model time or link properties): a move is instant and
``MD?`` always answers ``1``; see each file's header for what it does and does not model.
"""

from __future__ import annotations

import contextlib
import importlib.resources as resources
import pathlib
import shutil
from collections.abc import Iterator

#: packaged files by short name
FILES: dict[str, str] = {
    "esp301": "esp301.yaml",
    "keithley6485": "keithley6485.yaml",
    "keithley6487": "keithley6487.yaml",
    "ur_dashboard": "ur_dashboard.yaml",
}

_stack = contextlib.ExitStack()


def _file_name(name: str) -> str:
    try:
        return FILES[name]
    except KeyError:
        raise KeyError(
            f"no packaged pyvisa-sim file {name!r}; known: {', '.join(sorted(FILES))}"
        ) from None


def instrument_path(name: str) -> pathlib.Path:
    """A real filesystem path of the packaged YAML ``name`` (kept valid for the process)."""
    ref = resources.files(__name__).joinpath(_file_name(name))
    return pathlib.Path(_stack.enter_context(resources.as_file(ref)))


def visa_library(name: str) -> str:
    """The pyvisa library spec ``"<path>@sim"`` for the packaged YAML ``name``."""
    return f"{instrument_path(name)}@sim"


@contextlib.contextmanager
def as_file(name: str) -> Iterator[pathlib.Path]:
    """Context-managed path of the packaged YAML (released on exit when it had to be extracted)."""
    with resources.as_file(resources.files(__name__).joinpath(_file_name(name))) as path:
        yield pathlib.Path(path)


def copy_to(name: str, directory: pathlib.Path | str) -> pathlib.Path:
    """Copy the packaged YAML into ``directory`` (a fresh pyvisa-sim library per test)."""
    target = pathlib.Path(directory) / _file_name(name)
    shutil.copyfile(instrument_path(name), target)
    return target


def available() -> list[str]:
    """Short names of the packaged files that are present."""
    root = resources.files(__name__)
    return [n for n, f in FILES.items() if root.joinpath(f).is_file()]
