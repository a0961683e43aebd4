"""SIGKILL at random store transactions — inside a transaction (before its COMMIT), during the
COMMIT, just after it — of a run and of its resume, many times: the resumed runs lose and
duplicate nothing and ``PRAGMA integrity_check`` stays ``ok``. The killed processes are forked
by a warm interpreter (:mod:`.warm`), which saves each the project's imports."""

from __future__ import annotations

import os
import random
import signal
from pathlib import Path

import pytest

from bsdf_instrument.store import RunStore
from sequences.runner import execute, prepare_resume
from sequences.soak import KILL_MODES, _logged_points, run_child

from .helpers import db_points

DEMO_FIELDS = 16
#: kills per test run; KILL_RUNS=100 for a longer campaign
KILLS = int(os.environ.get("KILL_RUNS", "8"))


def _status(run_dir: Path) -> str:
    with RunStore.open(run_dir) as store:
        return store.status


def _check_run(run_dir: Path, finished: bool) -> None:
    with RunStore.open(run_dir) as store:
        assert store.integrity_check() == ["ok"]
        stored = {(p.phase, p.field_index) for p in store.points(phase=None)}
        status = store.status
    rows, distinct = db_points(run_dir)
    assert rows == distinct  # no duplicate
    logged = _logged_points(run_dir)
    assert set(logged) <= stored  # every point reported stored is stored
    assert all(n == 1 for n in logged.values())  # and was measured once
    if finished:
        assert status == "finished" and rows == DEMO_FIELDS


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
@pytest.mark.slow
def test_killed_anywhere_then_resumed_loses_and_duplicates_nothing(tmp_path: Path, warm) -> None:
    rng = random.Random(2026)
    killed = {m: 0 for m in KILL_MODES}
    for k in range(KILLS):
        run_dir = tmp_path / f"run-{k}"
        mode = KILL_MODES[k % len(KILL_MODES)]
        rc = run_child(run_dir, "demo", None, 100 + k, {}, rng.randint(2, 88), mode,
                       launch=warm.soak_child)
        assert rc in (0, -signal.SIGKILL)
        killed[mode] += rc == -signal.SIGKILL
        _check_run(run_dir, finished=rc == 0)
        if rc == 0 or _status(run_dir) == "finished":  # killed just after its last commit
            continue
        if k % 2:  # kill the resume too, at another instant
            rc2 = run_child(run_dir, "demo", None, 100 + k, {}, rng.randint(2, 80),
                            rng.choice(KILL_MODES), resume=True, launch=warm.soak_child)
            assert rc2 in (0, -signal.SIGKILL)
            _check_run(run_dir, finished=rc2 == 0)
        if _status(run_dir) != "finished":
            assert execute(prepare_resume(run_dir), console=None).state == "finished"
        _check_run(run_dir, finished=True)
    assert all(n > 0 for n in killed.values()), killed  # every mode was exercised
