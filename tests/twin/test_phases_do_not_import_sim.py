"""The phases do not know they run on a twin: nothing under sequences/ or bsdf_instrument/
imports sim/, except the places that build a simulated bench on purpose (listed)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: composition roots: the runner builds the twin for `sim` drivers; these CLI commands are
#: twin/emulator tools (validate, emulate) or resolve shipped bench names (instruments, and the
#: bench loader for `extends: csl-config1`, as `--bench` takes it: sim.resources only)
ALLOWED = {"sequences/runner.py", "bsdf_instrument/cli/cmd_validate.py",
           "bsdf_instrument/cli/cmd_emulate.py", "bsdf_instrument/cli/cmd_instruments.py",
           "bsdf_instrument/config/bench.py"}


def sim_imports(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.split(".")[0] == "sim"]
        elif (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
              and node.module.split(".")[0] == "sim"):
            found.append(node.module)
    return found


def test_no_sim_imports_outside_the_composition_roots() -> None:
    bad = {}
    for top in ("sequences", "bsdf_instrument"):
        for path in (ROOT / top).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel in ALLOWED:
                continue
            got = sim_imports(path)
            if got:
                bad[rel] = got
    assert bad == {}


def test_the_scan_sees_a_function_level_import(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("def f():\n    from sim.twin.params import TwinParams\n    import sim.twin\n")
    assert sim_imports(f) == ["sim.twin.params", "sim.twin"]
