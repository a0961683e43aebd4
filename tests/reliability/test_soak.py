"""``bsdf-bench soak``: random faults on the twin, nothing lost or duplicated, every fault
recovered or ended in a safe, resumable state."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from drivers.errors import ConfigurationError
from sequences.soak import DEFAULT_RATES, parse_rates, soak

SOAK_RUNS = int(os.environ.get("SOAK_RUNS", "20"))
KEYS = ("runs", "faults_injected", "faults_recovered", "points_expected", "points_stored",
        "points_lost", "duplicates")


def _assert_sound(d: dict, runs: int) -> None:
    assert d["runs"] == runs
    assert d["points_lost"] == 0 and d["duplicates"] == 0 and d["integrity_ok"]
    assert d["faults_unaccounted"] == {} and d["not_resumable"] == []
    for kind, n in d["faults_injected"].items():
        assert d["faults_recovered"].get(kind, 0) + d["faults_ended_safe"].get(kind, 0) == n
    if not d["unfinished"]:
        assert d["points_stored"] == d["points_expected"]


def test_cli_soak_json_has_the_figures(cli, tmp_path: Path) -> None:
    rc, out, err = cli("soak", "--runs", "3", "--seed", "4", "--json", "--fault-rate",
                       "beam_break=0.1", "--fault-rate", "sigkill=0.5", "--out", tmp_path)
    d = json.loads(out)
    assert rc == 0, err
    assert set(KEYS) <= set(d)
    _assert_sound(d, 3)
    assert d["points_expected"] == 48 and d["faults_injected"]["beam_break"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run-000", "run-001", "run-002"]


#: rates at which each kind of fault occurs in a few demo runs (~270 instrument calls each)
#: every run is started as a child that kills itself at a random transaction: at these fault
#: rates a child often pauses for an operator (exit 3) before its kill point is reached, and
#: with a coin per run 6 runs could end without one kill. A protective stop per robot move at
#: 0.05: 6 runs make ~225 moves, so no stop at all has a chance of 1e-5 (at 0.02 it was 1 %,
#: and seed 1 drew it once the moves' calls changed)
FEW_RUNS_RATES = {"beam_break": 0.03, "protective_stop": 0.05, "overflow": 0.05, "drop": 0.005,
                  "slow": 0.01, "sigkill": 1.0}


def test_soak_few_runs_every_fault_kind(tmp_path: Path, warm) -> None:
    """The figures of :func:`test_soak_twenty_runs_every_fault_kind` on 6 runs at higher rates
    (the SIGKILLed children forked warm): every kind injected, nothing lost or duplicated."""
    result = soak(6, rates=FEW_RUNS_RATES, seed=1, workdir=tmp_path, launch=warm.soak_child)
    d = result.to_dict()
    _assert_sound(d, 6)
    assert result.ok and d["runs_completed"] == 6
    assert d["points_stored"] == d["points_expected"] == 16 * 6
    kinds = {"beam_break", "protective_stop", "overflow", "connection", "timeout", "sigkill"}
    assert kinds <= set(d["faults_injected"]), d["faults_injected"]


@pytest.mark.soak
def test_soak_twenty_runs_every_fault_kind(tmp_path: Path, warm) -> None:
    """The long soak at the default rates (``-m soak``); the SIGKILLed children forked warm
    (the CLI test above SIGKILLs a child started as ``bsdf-bench soak`` starts it)."""
    result = soak(SOAK_RUNS, seed=1, workdir=tmp_path, launch=warm.soak_child)
    d = result.to_dict()
    _assert_sound(d, SOAK_RUNS)
    assert result.ok and d["runs_completed"] == SOAK_RUNS
    assert d["points_stored"] == d["points_expected"] == 16 * SOAK_RUNS
    kinds = {"beam_break", "protective_stop", "overflow", "connection", "timeout", "sigkill"}
    assert kinds <= set(d["faults_injected"]), d["faults_injected"]
    assert d["elapsed_s"] < 120


def test_rates_are_checked() -> None:
    assert parse_rates(["drop=0.5"])["drop"] == 0.5
    assert parse_rates([]) == DEFAULT_RATES
    for bad in ("meteor=0.1", "drop", "drop=2", "drop=x"):
        with pytest.raises(ConfigurationError, match="--fault-rate"):
            parse_rates([bad])
