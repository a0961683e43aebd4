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


#: what a run needs and the dry run does not: the run's logging (structlog, and rich through
#: it), the state machine, the run store (SQLite) and the twin's physics (the sim drivers are
#: resolved, not built)
RUN_ONLY = ("structlog", "rich", "transitions", "sqlite3", "bsdf_instrument.store",
            "sequences.logs", "sim.twin.physics", "importlib.metadata")


def test_dry_run_imports_none_of_the_run_machinery():
    rc, mods = _imported(["run", "demo", "--dry-run"])
    assert rc == 0
    assert "sequences.phases.acquire" in mods  # it ordered through the acquire phase's code
    assert "sequences.machine" in mods  # and walked the phases (phase_refs)
    assert not set(RUN_ONLY) & mods, sorted(set(RUN_ONLY) & mods)
    assert not {"event_model", "bluesky", "tiled", "bokeh"} & _top(mods)


def test_sequence_check_imports_none_of_the_run_machinery():
    rc, mods = _imported(["sequence", "check", "demo"])
    assert rc == 0
    assert not set(RUN_ONLY) & mods, sorted(set(RUN_ONLY) & mods)
