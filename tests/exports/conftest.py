"""Run stores filled with synthetic points of a known BSDF."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.store import PointRecord, RunStore

FIX = Path(__file__).parents[1] / "config" / "fixtures"


def _clock() -> Callable[[], float]:
    it = itertools.count()
    return lambda: 1_800_000_000.0 + next(it)


@pytest.fixture
def new_store(tmp_path: Path):  # type: ignore[no-untyped-def]
    stores: list[RunStore] = []

    def make(name: str = "run") -> RunStore:
        s = RunStore.create(tmp_path / name, load_bench(FIX / "bench.yaml"),
                            load_sequence(FIX / "sequence.yaml"), {}, clock=_clock())
        stores.append(s)
        return s

    yield make
    for s in stores:
        s.close()


def fill(store: RunStore, fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
         theta_i_deg: list[float], theta_s_deg: np.ndarray, phi_s_deg: np.ndarray,
         phi_i_deg: float = 0.0, rel_std: float = 0.01, truth: bool = True) -> int:
    """Add one point per (θi, θs, φs) with BSDF fn(θi, θs, φs − φi) (rad); returns the count."""
    k = 0
    for ti in theta_i_deg:
        for ts in theta_s_deg:
            for ps in phi_s_deg:
                t_i, t_s = np.radians(ti), np.radians(ts)
                p_i, p_s = np.radians(phi_i_deg), np.radians(ps)
                f = float(fn(np.asarray(t_i), np.asarray(t_s), np.asarray(p_s - p_i)))
                store.add_point(PointRecord(
                    "acquire", k, float(t_i), float(p_i), float(t_s), float(p_s), 0.5,
                    f * 1e-6 * np.cos(t_i) * 1e-3, 1e-12, 1e-6, 1e-13, f, rel_std * f,
                    3e-6, f if truth else None, float(k)))
                k += 1
    return k
