"""The neighbour-error step: a leave-one-out cross-validation of the table's lookup.

The vectorised leave-one-out (one k-d tree query for every calibrated field) must equal the
plain one — a table rebuilt without each field, looked up at it — and must stay linear in
memory: the first implementation built (K, K) and (K, K, 3, 3) arrays (4,000 calibrated fields
took 5 GB), the second kept a float per pair.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import CompensationTable, distance_rate, field_keys
from bsdf_instrument.rotations import geodesic_angle
from sequences.phases.acquire import neighbour_error_rad


def plain_leave_one_out(table: CompensationTable, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Each calibrated field looked up in a table of the others (the reference)."""
    angles, dists = [], []
    keys = field_keys(table.fields)
    for k in range(len(table)):
        rest = np.arange(len(table)) != k
        others = CompensationTable(table.fields[rest], table.r_corr[rest], table.t_corr[rest])
        R, _, _ = others.lookup(table.fields[k], method=method)
        angles.append(float(geodesic_angle(R, table.r_corr[k])))
        dists.append(float(np.min(np.linalg.norm(keys[rest] - keys[k], axis=1))))
    return np.array(angles), np.array(dists)


def _fields(rng: np.random.Generator, n: int) -> np.ndarray:
    deg = np.column_stack([rng.uniform(0, 80, n), rng.uniform(-180, 180, n),
                           rng.uniform(0, 80, n), rng.uniform(-180, 180, n)])
    return np.radians(deg)


def _table(rng: np.random.Generator, n: int, duplicates: int = 0) -> CompensationTable:
    f = _fields(rng, n)
    if duplicates:
        f[-duplicates:] = f[:duplicates]  # same key twice: a zero distance, left out of the rate
    r = Rotation.from_rotvec(rng.normal(scale=2e-3, size=(n, 3))).as_matrix()
    return CompensationTable(f, r, np.zeros((n, 3)))


@pytest.mark.parametrize(("n", "duplicates", "method"), [(2, 0, "nearest"), (37, 5, "nearest"),
                                                         (37, 5, "idw"), (120, 0, "idw")])
def test_vectorised_leave_one_out_agrees_with_the_plain_one(n: int, duplicates: int,
                                                            method: str) -> None:
    rng = np.random.default_rng(n + duplicates)
    table = _table(rng, n, duplicates)
    got = table.leave_one_out(method)
    want = plain_leave_one_out(table, method)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-12, atol=1e-15)
    # a repeated key is its copy's nearest (distance 0); a field whose nearest is a repeated
    # key has two neighbours at one distance, and either is right
    assert np.all(got[1][:duplicates] == 0) and np.all(got[1][n - duplicates:] == 0)
    keys = field_keys(table.fields)
    tied = np.zeros(n, bool)
    for k in range(n):
        d = np.linalg.norm(keys - keys[k], axis=1)
        d[k] = np.inf
        tied[k] = np.sum(np.abs(d - d.min()) <= 1e-12) > 1
    np.testing.assert_allclose(got[0][~tied], want[0][~tied], rtol=1e-9, atol=1e-15)


def test_distance_rate_recovers_a_known_growth() -> None:
    """Left-out angles drawn with per-component variance 2·floor² + (r·d)²: the fit finds r,
    and charging the floor to growth (no floor given) overstates it."""
    rng = np.random.default_rng(11)
    d = rng.uniform(0.02, 0.5, 400)
    r, floor = 2e-4, 3e-5
    comps = rng.normal(size=(400, 3)) * np.sqrt(2 * floor ** 2 + (r * d) ** 2)[:, None]
    angles = np.linalg.norm(comps, axis=1)
    assert distance_rate(angles, d, floor) == pytest.approx(r, rel=0.15)
    assert distance_rate(angles, d) > 1.3 * r
    assert distance_rate(angles, np.zeros(400), floor) == 0.0


def test_neighbour_error_is_the_rate_times_the_distance_to_the_nearest_field() -> None:
    rng = np.random.default_rng(4)
    table = _table(rng, 60)
    query = np.vstack([_fields(rng, 50), table.fields[:2]])
    extra, rate = neighbour_error_rad(table, query, "idw")
    assert rate == pytest.approx(distance_rate(*table.leave_one_out("idw")))
    d = np.min(np.linalg.norm(field_keys(query)[:, None] - field_keys(table.fields)[None],
                              axis=-1), axis=1)
    np.testing.assert_allclose(extra, rate * d, rtol=1e-9, atol=1e-15)
    assert np.all(extra[-2:] == 0)


def test_all_calibrated_fields_at_one_key_give_no_rate() -> None:
    f = np.radians([[10, 0, 30, 180]] * 3)
    table = CompensationTable(f, np.stack([np.eye(3)] * 3), np.zeros((3, 3)))
    extra, rate = neighbour_error_rad(table, np.radians([[20, 0, 30, 180]]))
    assert rate == 0.0 and extra.tolist() == [0.0]


def test_the_neighbour_error_of_a_large_table_takes_little_memory() -> None:
    """1,500 calibrated fields and 5,000 queried: the first step needed ~0.9 GB (its K×K×3×3
    and fields×K×6 arrays); the cross-validation needs a few neighbours per field."""
    rng = np.random.default_rng(3)
    table = _table(rng, 1500)
    query = _fields(rng, 5000)
    tracemalloc.start()
    try:
        neighbour_error_rad(table, query)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 60e6, f"peak {peak / 1e6:.0f} MB"
