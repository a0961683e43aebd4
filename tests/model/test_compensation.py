"""The calibration table: nearest-neighbour lookup (the paper) and SO(3) interpolation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import CompensationTable, field_keys
from bsdf_instrument.rotations import axis_angle_matrix, geodesic_angle, is_rotation


def _table(rng: np.random.Generator, k: int = 12) -> CompensationTable:
    fields = np.column_stack([
        rng.uniform(0, 1.3, k), rng.uniform(-math.pi, math.pi, k),
        rng.uniform(0, 1.3, k), rng.uniform(-math.pi, math.pi, k),
    ])
    r = Rotation.from_rotvec(rng.normal(scale=2e-3, size=(k, 3))).as_matrix()
    t = rng.normal(scale=1e-4, size=(k, 3))
    return CompensationTable(fields, r, t, {"robot": "sim", "iterations": 1})


def test_nearest_returns_the_node_itself_and_the_closest() -> None:
    rng = np.random.default_rng(1)
    table = _table(rng)
    R, T, idx = table.lookup(table.fields)
    np.testing.assert_array_equal(idx, np.arange(len(table)))
    np.testing.assert_array_equal(R, table.r_corr)
    np.testing.assert_array_equal(T, table.t_corr)
    queries = table.fields[3] + np.array([[1e-3, 0, -1e-3, 2e-3]])
    _, _, idx = table.lookup(queries)
    assert idx.tolist() == [3]
    # Brute-force nearest on the key distance for random queries.
    q = np.column_stack([rng.uniform(0, 1.3, 40), rng.uniform(-3, 3, 40),
                         rng.uniform(0, 1.3, 40), rng.uniform(-3, 3, 40)])
    d = np.linalg.norm(field_keys(q)[:, None] - field_keys(table.fields)[None], axis=-1)
    _, _, idx = table.lookup(q)
    np.testing.assert_array_equal(idx, np.argmin(d, axis=1))


def test_azimuth_wraps_and_is_irrelevant_at_normal_incidence() -> None:
    eye = np.tile(np.eye(3), (2, 1, 1))
    table = CompensationTable([[0.5, math.pi - 0.01, 0.5, 0.0], [0.5, 0.0, 0.5, 0.0]], eye,
                              np.zeros((2, 3)))
    _, _, idx = table.lookup([0.5, -math.pi + 0.01, 0.5, 0.0])
    assert int(idx) == 0
    table0 = CompensationTable([[0.0, 2.0, 0.5, 0.0], [0.3, 0.0, 0.5, 0.0]], eye, np.zeros((2, 3)))
    _, _, idx = table0.lookup([0.0, -1.0, 0.5, 0.0])
    assert int(idx) == 0


def test_idw_exact_at_nodes_orthonormal_between_and_shapes() -> None:
    rng = np.random.default_rng(2)
    table = _table(rng)
    R, T, _ = table.lookup(table.fields, method="idw")
    np.testing.assert_allclose(R, table.r_corr, atol=1e-12)
    np.testing.assert_allclose(T, table.t_corr, atol=1e-15)
    q = rng.uniform(0, 1.2, size=(2, 5, 4))
    R, T, idx = table.lookup(q, method="idw")
    assert R.shape == (2, 5, 3, 3) and T.shape == (2, 5, 3) and idx.shape == (2, 5)
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    assert err < 1e-12
    assert is_rotation(R, tol=1e-12)


def test_idw_midpoint_of_two_rotations_about_one_axis_is_the_half_angle() -> None:
    axis = np.array([0.0, 1.0, 0.0])
    r = np.stack([axis_angle_matrix(axis, 0.0), axis_angle_matrix(axis, 4e-3)])
    table = CompensationTable([[0.2, 0.0, 0.4, 0.0], [0.4, 0.0, 0.4, 0.0]], r,
                              [[0, 0, 0], [2e-4, 0, 0]])
    R, T, _ = table.lookup([0.3, 0.0, 0.4, 0.0], method="idw", k=2)
    assert geodesic_angle(R, axis_angle_matrix(axis, 2e-3)) < 1e-6
    np.testing.assert_allclose(T, [1e-4, 0, 0], rtol=1e-3)


def test_round_trip_json_and_validation() -> None:
    table = _table(np.random.default_rng(3))
    back = CompensationTable.from_dict(json.loads(json.dumps(table.to_dict())))
    np.testing.assert_array_equal(back.r_corr, table.r_corr)
    np.testing.assert_array_equal(back.fields, table.fields)
    assert back.metadata == {"robot": "sim", "iterations": 1}
    with pytest.raises(ValueError, match="missing key 'r_corr'"):
        CompensationTable.from_dict({"fields": [], "t_corr": []})
    with pytest.raises(ValueError, match="proper rotations"):
        CompensationTable([[0, 0, 0, 0]], [np.diag([1.0, 1, -1])], [[0, 0, 0]])
    with pytest.raises(ValueError, match="needs r_corr"):
        CompensationTable([[0, 0, 0, 0]], np.zeros((2, 3, 3)), [[0, 0, 0]])
    with pytest.raises(ValueError, match="unknown lookup method"):
        table.lookup(table.fields, method="linear")
