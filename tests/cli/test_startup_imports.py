"""What the command line imports at start-up (issue 15: commands that need no scipy start fast).

Import sets, not times: ``--help`` imports neither numpy nor scipy, and ``run demo --dry-run``
imports no scipy (rotations through bsdf_instrument.so3, small neighbour sets by brute force)
and no matplotlib. Each check runs in a fresh interpreter. Timings are printed by
``tests/benchmarks/bench_startup.py``.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]

_PROBE = """\
import contextlib, io, json, sys
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    from bsdf_instrument.cli.main import main
    try:
        rc = main(json.loads(sys.argv[1]))
    except SystemExit as exc:
        rc = exc.code
print(json.dumps({"rc": rc, "modules": sorted(sys.modules)}))
"""


def _imported(args: list[str]) -> tuple[object, set[str]]:
    done = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, check=True)
    out = json.loads(done.stdout.strip().splitlines()[-1])
    return out["rc"], set(out["modules"])


def _top(mods: set[str]) -> set[str]:
    return {m.split(".")[0] for m in mods}


def test_help_imports_no_numpy_or_scipy():
    rc, mods = _imported(["--help"])
    assert rc == 0
    assert not {"numpy", "scipy", "matplotlib"} & _top(mods)
    # the bluesky extra (docs/facility.md) is imported by the commands that use it only
    assert not {"event_model", "bluesky", "tiled", "ophyd_async"} & _top(mods)


def test_dry_run_imports_no_scipy_or_matplotlib():
    rc, mods = _imported(["run", "demo", "--dry-run"])
    assert rc == 0
    assert "numpy" in mods and "bsdf_instrument.ordering" in mods  # it did plan and order
    assert not {"scipy", "matplotlib"} & _top(mods), sorted(
        m for m in mods if m.split(".")[0] in ("scipy", "matplotlib"))[:10]
