"""Soak (``-m soak``, deselected by default; ``.ci/run`` runs it after the suite): full-bsdf
SIGKILLed at random store transactions of characterise, calibrate and acquire in turn (inside a
transaction, during its COMMIT or just after it), every second resume killed again, then resumed
to the end, ``RESUME_SOAK_TRIALS`` times (20). Each run ends with everything stored once
(:func:`helpers.check_complete`) and total robot moves (log.jsonl ``robot_move``) ≤ the
uninterrupted run's moves other than those of its measurements (home, park) + one move per
stored measurement (calibration tries and verifications, points) + 2 per kill.

The twin's noise streams restart with a resume, so a resumed calibration may need a try more or
less on a field than the reference run did: the bound counts the measurements this run stored,
and the figures printed compare with the reference's total as well."""

from __future__ import annotations

import os
import random
import signal
import time
from collections import Counter
from pathlib import Path

import pytest

from sequences.runner import execute, prepare_new, prepare_resume
from sequences.soak import KILL_MODES, run_child

from .helpers import (
    check_complete,
    log_events,
    measurement_moves,
    robot_moves,
    transaction_hook,
)

SEED = 3
TRIALS = int(os.environ.get("RESUME_SOAK_TRIALS", "20"))
PHASES = ("characterise", "calibrate", "acquire")
FIELDS = {"calibrate": 48, "acquire": 280}  # full-bsdf's


def _status(run_dir: Path) -> str:
    from bsdf_instrument.store import RunStore

    with RunStore.open(run_dir, read_only=True) as store:
        return store.status


@pytest.mark.soak
@pytest.mark.timeout(3600)
@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_full_bsdf_killed_in_every_phase_resumes_with_at_most_two_moves_per_kill(
        tmp_path: Path) -> None:
    start = time.monotonic()
    ref_dir = tmp_path / "reference"
    count: Counter[str] = Counter()
    with pytest.MonkeyPatch.context() as mp:
        transaction_hook(mp, count=count)
        assert execute(prepare_new("full-bsdf", None, ref_dir, seed=SEED),
                       console=None).state == "finished"
    ref_moves = robot_moves(ref_dir)
    other = ref_moves - measurement_moves(ref_dir)
    ref_s = time.monotonic() - start
    print(f"\nreference full-bsdf: {ref_moves} robot moves ({other} not for a measurement), "
          f"transactions {dict(count)}, {ref_s:.1f} s")
    rng = random.Random(2027)
    rows = []
    for k in range(TRIALS):
        t0 = time.monotonic()
        run_dir = tmp_path / f"run-{k:02d}"
        phase = PHASES[k % len(PHASES)]
        at = rng.randint(1, count[phase])
        rc = run_child(run_dir, "full-bsdf", None, SEED, {}, at, rng.choice(KILL_MODES),
                       kill_phase=phase)
        assert rc in (0, -signal.SIGKILL)
        kills = [f"{phase}@{at}"] if rc == -signal.SIGKILL else []
        if kills and k % 2 and _status(run_dir) != "finished":  # kill the resume too
            again = rng.choice(PHASES[PHASES.index(phase):])
            at2 = rng.randint(1, count[again])
            rc = run_child(run_dir, "full-bsdf", None, SEED, {}, at2, rng.choice(KILL_MODES),
                           resume=True, kill_phase=again)
            assert rc in (0, -signal.SIGKILL)
            kills += [f"{again}@{at2}"] if rc == -signal.SIGKILL else []
        if _status(run_dir) != "finished":
            assert execute(prepare_resume(run_dir), console=None).state == "finished"
        check_complete(run_dir, FIELDS)
        assert not log_events(run_dir, "step_already_stored")
        total, measured = robot_moves(run_dir), measurement_moves(run_dir)
        rows.append((k, ",".join(kills) or "-", total, measured + other,
                     total - measured - other, time.monotonic() - t0))
        assert total <= other + measured + 2 * len(kills), rows[-1]
    print(f"{'trial':>5} {'kills':<34} {'moves':>5} {'needed':>6} {'extra':>5} {'vs ref':>6} "
          f"{'s':>5}")
    for k, kills, total, needed, extra, secs in rows:
        print(f"{k:>5} {kills:<34} {total:>5} {needed:>6} {extra:>5} {total - ref_moves:>+6} "
              f"{secs:>5.1f}")
    n_kills = sum(len(r[1].split(",")) for r in rows if r[1] != "-")
    print(f"{TRIALS} trials, {n_kills} kills, extra moves max {max(r[4] for r in rows)}, "
          f"total {sum(r[4] for r in rows)}; {time.monotonic() - start:.0f} s")
    assert n_kills >= TRIALS  # every trial interrupted at least once
