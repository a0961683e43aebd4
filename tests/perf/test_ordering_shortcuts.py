"""The ordering's shortcuts agree with the plain computations they replace: the pose groups'
row hash with ``np.unique(axis=0)``."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bsdf_instrument import ordering
from bsdf_instrument.ordering import _row_ids


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Both label arrays put the same rows together."""
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


@settings(max_examples=60, deadline=None)
@given(arrays(np.int64, st.tuples(st.integers(1, 60), st.just(12)),
              elements=st.integers(-3, 3)),
       st.lists(st.integers(0, 59), max_size=80))
def test_row_ids_group_the_rows_np_unique_groups(keys: np.ndarray, picks: list[int]) -> None:
    keys = np.concatenate([keys, keys[[p % len(keys) for p in picks]]])  # repeated rows
    ids = _row_ids(keys)
    exact = np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)
    assert _same_partition(ids, exact)


def test_row_ids_fall_back_on_a_hash_collision(monkeypatch: pytest.MonkeyPatch) -> None:
    """With every multiplier 0 all rows hash alike: the exact unique must still separate them."""
    monkeypatch.setattr(ordering, "_ROW_MUL", np.zeros(12, dtype=np.uint64))
    keys = np.array([[1] * 12, [2] * 12, [1] * 12, [0] * 11 + [5]], dtype=np.int64)
    assert _same_partition(_row_ids(keys), np.array([0, 1, 0, 2]))
