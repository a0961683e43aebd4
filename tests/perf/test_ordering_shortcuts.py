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


@pytest.mark.parametrize("with_start", [False, True])
def test_route_time_from_given_joints_is_the_route_time(with_start: bool) -> None:
    """The ordering solves the IK of the fields once for both of its route times: the same
    figure, to the bit, as route_time solving it itself (orders that wind wrist 3 to its limit
    included)."""
    from bsdf_instrument.alignment import field_alpha
    from bsdf_instrument.config import load_bench
    from bsdf_instrument.dryrun import nominal_characterisation
    from bsdf_instrument.ordering import route_time
    from bsdf_instrument.planning import plan_fields
    from bsdf_instrument.timing import BenchTimeModel, arm_joints
    from sequences.preflight import park_pose
    from sim.resources import packaged_bench

    bench = load_bench(packaged_bench("csl-config1"))
    char = nominal_characterisation(bench.geometry)
    model = BenchTimeModel(arm=bench.arm)
    m = np.meshgrid([0.0, 30.0, 60.0], [0.0], [15.0, 45.0, 75.0], np.arange(0, 360, 10.0),
                    indexing="ij")
    f = np.radians(np.stack([x.reshape(-1) for x in m], axis=-1))
    al, a = field_alpha(*f.T), char.alpha_table.alpha
    plan = plan_fields(char, f[(al > a.min() + 1e-3) & (al < a.max() - 1e-3)])
    park = park_pose(bench)
    start = (park.rotation, park.origin, 0.0) if with_start else None
    q = arm_joints(model, plan.flange_rotation_s1, plan.flange_translation_s1)
    if start is not None:
        q = np.concatenate([arm_joints(model, start[0], start[1])[None], q])
    rng = np.random.default_rng(5)
    orders = [np.arange(len(plan)), np.arange(len(plan))[::-1],
              *(rng.permutation(len(plan)) for _ in range(6))]
    for order in orders:
        assert route_time(plan, order, model, start, joints=q) == route_time(plan, order, model,
                                                                              start)
