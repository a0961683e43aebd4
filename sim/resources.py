"""Names for things the package ships: pyvisa-sim files and bench files.

Bench files are data and may not know where the package is installed, so they name shipped
resources symbolically:

* ``visa_library: "packaged:keithley6485"`` → the packaged pyvisa-sim file, as ``<path>@sim``;
* a bench path ``csl-config1`` or ``csl-config1.yaml`` that is not an existing file → the
  packaged ``sim/benches/csl-config1.yaml``.
"""

from __future__ import annotations

import importlib.resources as resources
import pathlib

from drivers.errors import ConfigurationError

PACKAGED_PREFIX = "packaged:"


def resolve_visa_library(spec: str) -> str:
    """Turn ``packaged:NAME`` into the real pyvisa-sim library spec; pass others through."""
    if not spec.startswith(PACKAGED_PREFIX):
        return spec
    from sim.instruments import FILES, visa_library

    name = spec[len(PACKAGED_PREFIX):].removesuffix("@sim").removesuffix(".yaml")
    if name not in FILES:
        raise ConfigurationError(
            f"no packaged pyvisa-sim file {name!r}", field="visa_library", value=spec,
            hint=f"known: {', '.join(sorted(FILES))}",
        )
    return visa_library(name)


def packaged_bench(name: str) -> pathlib.Path:
    """Path of a bench file shipped in ``sim/benches`` (``csl-config1`` or ``csl-config1.yaml``)."""
    fname = name if name.endswith(".yaml") else f"{name}.yaml"
    ref = resources.files("sim.benches").joinpath(fname)
    if not ref.is_file():
        shipped = sorted(p.name for p in resources.files("sim.benches").iterdir()
                         if p.name.endswith(".yaml"))
        raise ConfigurationError(
            f"no bench file {name!r} here or among the shipped ones", field="bench", value=name,
            hint=f"shipped: {', '.join(shipped)}",
        )
    with resources.as_file(ref) as path:
        return pathlib.Path(path)


def bench_path(name_or_path: str | pathlib.Path) -> pathlib.Path:
    """An existing file path, else the shipped bench of that name."""
    p = pathlib.Path(name_or_path)
    if p.is_file():
        return p
    return packaged_bench(str(name_or_path))
