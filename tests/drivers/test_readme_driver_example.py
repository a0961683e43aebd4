"""The README's worked driver example is real code: it imports, registers and instantiates, and
its documented test (``bsdf_instrument/docs/drivers.md``: the conformance suite on a pyvisa-sim
file) passes as written in a folder outside the checkout, against the installed package."""

from __future__ import annotations

import fnmatch
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

from drivers import registry
from drivers.conformance.radiometer import RadiometerConformance
from drivers.interfaces import Radiometer

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
DRIVERS_MD = REPO / "bsdf_instrument" / "docs" / "drivers.md"


def test_readme_pm100_example_builds_through_the_registry(tmp_path: Path, monkeypatch) -> None:
    text = README.read_text(encoding="utf-8")
    block = re.search(r"```python\n(# my_lab_drivers/pm100.py\n.*?)```", text, re.S)
    assert block, "the README lost its driver example"
    pkg = tmp_path / "my_lab_drivers"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "pm100.py").write_text(block.group(1))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        inst = registry.create("radiometer", "my_lab_drivers.pm100:PM100", name="pm",
                               address="USB0::0x1313::0x8072::P000::INSTR")
        assert isinstance(inst, Radiometer)
        assert inst.link.address.startswith("USB0")
    finally:
        sys.modules.pop("my_lab_drivers.pm100", None)
        sys.modules.pop("my_lab_drivers", None)


def _named_blocks(text: str) -> dict[str, str]:
    """The fenced blocks whose first line is ``# FILE``: FILE → the block's text."""
    blocks = re.findall(r"```[a-z]*\n# ([\w./-]+)\n(.*?)```", text, re.S)
    return {name: f"# {name}\n{body}" for name, body in blocks}


def _package_copy(site: Path) -> None:
    """This checkout's packages as ``pip install .`` lays them out, from pyproject's package list
    (``packages.find``: folders with ``__init__.py`` under ``where`` matching ``include`` and not
    ``exclude``) with their package data."""
    conf = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    find, data = conf["setuptools"]["packages"]["find"], conf["setuptools"]["package-data"]["*"]

    def matches(name: str, key: str) -> bool:
        return any(fnmatch.fnmatch(name, pat) for pat in find.get(key, []))

    def walk(folder: Path, parts: tuple[str, ...]) -> None:
        for sub in sorted(p for p in folder.iterdir() if (p / "__init__.py").is_file()):
            name = (*parts, sub.name)
            if matches(".".join(name), "include") and not matches(".".join(name), "exclude"):
                site.joinpath(*name).mkdir(parents=True, exist_ok=True)
                for f in sub.iterdir():
                    if f.is_file() and any(fnmatch.fnmatch(f.name, p) for p in ("*.py", *data)):
                        shutil.copy2(f, site.joinpath(*name, f.name))
            walk(sub, name)

    for where in find["where"]:
        walk(REPO / where, ())


def _installed_env(tmp_path: Path, cwd: Path) -> dict[str, str]:
    """The environment of a shell in the current venv outside the checkout: the installed
    package. When the venv's package is another checkout's (an editable install shared by
    several working copies), this checkout's is laid out as installed and put first."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    probe = subprocess.run([sys.executable, "-c", "import drivers; print(drivers.__file__)"],
                           cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
    installed = Path(probe.stdout.strip()).resolve().parents[1] if probe.returncode == 0 else None
    if installed is None or (installed != REPO and (installed / "pyproject.toml").is_file()):
        site = tmp_path / "site-packages"
        _package_copy(site)
        env["PYTHONPATH"] = str(site)
    return env


def test_the_documented_driver_test_passes_outside_the_checkout(tmp_path: Path) -> None:
    files = {**_named_blocks(README.read_text(encoding="utf-8")),
             **_named_blocks(DRIVERS_MD.read_text(encoding="utf-8"))}
    project = tmp_path / "my-lab-drivers"
    for name in ("my_lab_drivers/pm100.py", "pm100-sim.yaml", "test_pm100.py"):
        assert name in files, f"the docs lost {name}"
        (project / name).parent.mkdir(parents=True, exist_ok=True)
        (project / name).write_text(files[name], encoding="utf-8")
    (project / "my_lab_drivers" / "__init__.py").write_text("")
    command = re.search(r"```sh\n(python -m pytest [^\n]*)\n```", DRIVERS_MD.read_text(
        encoding="utf-8"))
    assert command, "drivers.md lost the command that runs the example"
    argv = shlex.split(command.group(1))
    done = subprocess.run([sys.executable, *argv[1:]], cwd=project,
                          env=_installed_env(tmp_path, project), capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    suite = [m for m in dir(RadiometerConformance) if m.startswith("test_")]
    # every test of the suite but the overflow (which pyvisa-sim cannot produce), and the name
    assert f"{len(suite)} passed, 1 skipped" in done.stdout, done.stdout[-3000:]
