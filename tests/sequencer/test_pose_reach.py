"""The neighbour term in the arm's pose: how far a lookup reaches (``pose_reach``), the
variance coefficients fitted to the cross-validation (``variance_coefficients``) and the acquire
phase's use of them (``neighbour_error_rad`` with the commanded rotations).

Why the pose: on the twin the true error of a nearest lookup correlates with the pose distance
to the calibrated field it took (r = 0.93) and hardly with the field-key distance (r = 0.38);
fields one θs step apart can need the same pose or one 10° away (docs/twin.md)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import (
    CompensationTable,
    blend_weights,
    pose_reach,
    variance_coefficients,
)
from bsdf_instrument.rotations import exp_map, geodesic_angle
from sequences.phases.acquire import neighbour_error_rad


def _rotations(rng: np.random.Generator, n: int, spread: float = 0.3) -> np.ndarray:
    return exp_map(rng.normal(scale=spread, size=(n, 3)))


@given(st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_nearest_reach_is_the_squared_geodesic_angle(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q, nodes = _rotations(rng, 5), _rotations(rng, 7)
    idx = rng.integers(0, 7, size=(5, 1))
    reach = pose_reach(q, nodes, idx, np.ones((5, 1)))
    np.testing.assert_allclose(reach, geodesic_angle(q, nodes[idx[:, 0]]) ** 2, rtol=1e-9,
                               atol=1e-18)


def test_a_blend_centred_on_the_query_reaches_nothing() -> None:
    """Nodes at ±x about the query with equal weights: an error linear in the pose is
    reproduced there, so the reach is zero; weighted 3:1 it is |x/2|²."""
    base = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    x = np.array([0.01, -0.02, 0.005])
    nodes = np.stack([base @ exp_map(x), base @ exp_map(-x)])
    idx = np.array([[0, 1], [0, 1]])
    reach = pose_reach(np.stack([base, base]), nodes, idx, np.array([[0.5, 0.5], [0.75, 0.25]]))
    assert reach[0] < 1e-12 * float(x @ x)
    assert reach[1] == pytest.approx(float(x @ x) / 4, rel=1e-6)


def test_blend_weights_are_the_lookups() -> None:
    """The idw lookup blends with these weights: a table whose corrections are rotations about
    one axis returns the weighted mean angle."""
    rng = np.random.default_rng(5)
    f = np.radians(np.column_stack([rng.uniform(0, 60, 30), np.zeros(30),
                                    rng.uniform(0, 60, 30), np.full(30, 180.0)]))
    ang = rng.uniform(-1e-3, 1e-3, 30)
    table = CompensationTable(f, exp_map(np.outer(ang, [0, 0, 1])), np.zeros((30, 3)))
    q = np.radians([[22.0, 0.0, 31.0, 180.0]])
    idx, w, _ = table.neighbours(q, "idw")
    R, _, _ = table.lookup(q, method="idw")
    assert np.allclose(w.sum(axis=1), 1.0)
    assert float(Rotation.from_matrix(R[0]).as_rotvec()[2]) == pytest.approx(
        float(w[0] @ ang[idx[0]]), rel=1e-9)
    assert blend_weights(np.array([[0.1, 0.2]]), "nearest").tolist() == [[1.0, 0.0]]


def _draw(rng: np.random.Generator, terms: np.ndarray, c: np.ndarray, floor: float) -> np.ndarray:
    v = 2 * floor**2 + terms @ c
    return np.linalg.norm(rng.normal(size=(len(terms), 3)) * np.sqrt(v)[:, None], axis=1)


def test_variance_coefficients_recover_known_terms() -> None:
    """Left-out angles drawn with per-component variance 2·floor² + c₁·reach + c₂·d²: the fit
    finds both; a term the data do not carry fits to (nearly) nothing."""
    rng = np.random.default_rng(11)
    theta = rng.uniform(0.01, 0.3, 600)
    terms = np.column_stack([(theta * rng.uniform(0.0, 1.0, 600)) ** 2,
                             rng.uniform(0.05, 0.5, 600) ** 2])
    c, floor = np.array([(5.0 * 4.85e-6 / 0.0175) ** 2, (50 * 4.85e-6) ** 2]), 3e-5
    got = variance_coefficients(_draw(rng, terms, c, floor), terms, floor)
    np.testing.assert_allclose(got, c, rtol=0.3)
    alone = variance_coefficients(_draw(rng, terms, c * [1, 0], floor), terms, floor)
    assert alone[0] == pytest.approx(c[0], rel=0.3)
    assert alone[1] * float(np.mean(terms[:, 1])) < 0.05 * c[0] * float(np.mean(terms[:, 0]))
    assert variance_coefficients(np.ones(4), np.zeros((4, 2))).tolist() == [0.0, 0.0]


def test_the_acquire_phase_charges_the_reach_in_pose_not_in_key() -> None:
    """Two queries at the same key distance from their nearest calibrated field, one whose
    commanded pose is that field's and one 5° away: the second gets the larger error (the
    key distance alone cannot tell them apart)."""
    rng = np.random.default_rng(2)
    n = 40
    f = np.radians(np.column_stack([rng.uniform(0, 60, n), np.zeros(n),
                                    rng.uniform(0, 60, n), np.full(n, 180.0)]))
    poses = _rotations(rng, n, 0.4)
    # corrections that change with the pose: a smooth error field of the arm
    r_corr = exp_map(1e-3 * np.einsum("ij,nj->ni", rng.normal(size=(3, 3)),
                                      Rotation.from_matrix(poses).as_rotvec()))
    table = CompensationTable(f, r_corr, np.zeros((n, 3)))
    q = f[:1] + np.radians([[0.0, 0.0, 2.0, 0.0]])
    idx, _, _ = table.neighbours(np.vstack([q, q]), "nearest")
    same = poses[idx[0, 0]]
    away = same @ exp_map(np.array([0.0, np.radians(5.0), 0.0]))
    extra, rate = neighbour_error_rad(table, np.vstack([q, q]), "nearest",
                                      rotations=np.stack([same, away]), table_rotations=poses)
    assert rate > 0.0
    assert extra[1] > 1.5 * extra[0]
    keyed, _ = neighbour_error_rad(table, np.vstack([q, q]), "nearest")
    assert keyed[0] == keyed[1] > 0.0  # the key distance cannot tell them apart
