"""A fresh run store built from the config test fixtures, with an injected clock."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.store import RunStore

FIX = Path(__file__).parents[1] / "config" / "fixtures"


class FakeClock:
    def __init__(self, start: float = 1_800_000_000.0, step: float = 0.5):
        self._it = itertools.count()
        self.start, self.step = start, step

    def __call__(self) -> float:
        return self.start + self.step * next(self._it)


@pytest.fixture
def configs():  # type: ignore[no-untyped-def]
    return load_bench(FIX / "bench.yaml"), load_sequence(FIX / "sequence.yaml")


@pytest.fixture
def store(tmp_path: Path, configs):  # type: ignore[no-untyped-def]
    bench, seq = configs
    s = RunStore.create(tmp_path / "run-001", bench, seq, {"note": "test"}, clock=FakeClock())
    yield s
    s.close()
