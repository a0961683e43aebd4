"""Motion-aware ordering: permutation, never slower than the file, pose groups and β sweeps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import AlphaTable, field_alpha
from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.frames import Frame
from bsdf_instrument.ordering import order_fields, pose_groups
from bsdf_instrument.planning import Characterisation, FieldPlan, plan_fields
from bsdf_instrument.timing import BenchTimeModel, rotation_angle_between, sequence_time

DEG = math.pi / 180
MODEL = BenchTimeModel()


def characterisation() -> Characterisation:
    """An exact bench: detector turning about +Z of S0, V_incident = −X, α(β) = β."""
    betas = np.radians(np.arange(5.0, 176.0, 5.0))
    obs = np.stack([-np.cos(betas), -np.sin(betas), np.zeros_like(betas)], axis=-1)
    incident = np.array([-1.0, 0.0, 0.0])
    table = AlphaTable.from_vectors(betas, incident, obs)
    rz = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    return Characterisation(
        Frame(np.eye(3), np.array([3.0, 0.0, 0.0]), "S0", "T"),
        Frame(rz, np.array([0.0, 1.0, -0.8]), "S1", "S0"),
        Frame(np.eye(3), np.array([0.0, 0.0, 0.2]), "S3", "S2"),
        np.zeros(3), np.array([0.0, 0.0, 1.0]), incident, table,
    )


CHAR = characterisation()


def grid(theta_i, phi_i, theta_s, phi_s) -> np.ndarray:
    """Cartesian product in degrees (θi outermost, φs innermost) → plannable fields, rad."""
    mesh = np.meshgrid(*(np.asarray(a, float) for a in (theta_i, phi_i, theta_s, phi_s)),
                       indexing="ij")
    f = np.radians(np.stack([m.reshape(-1) for m in mesh], axis=-1))
    a = field_alpha(*f.T)
    return f[(a > 6 * DEG) & (a < 174 * DEG)]


def plan_of(fields: np.ndarray, compensation: CompensationTable | None = None) -> FieldPlan:
    return plan_fields(CHAR, fields, compensation)


def robot_moves(plan: FieldPlan, order: np.ndarray) -> int:
    R = plan.flange_rotation_s1[order]
    t = plan.flange_translation_s1[order]
    moved = (rotation_angle_between(R[:-1], R[1:]) > MODEL.robot_min_move_rad) | (
        np.linalg.norm(np.diff(t, axis=0), axis=1) > MODEL.robot_min_move_m)
    return int(moved.sum())


def is_permutation(order: np.ndarray, n: int) -> bool:
    return order.shape == (n,) and np.array_equal(np.sort(order), np.arange(n))


def test_same_pose_fields_are_grouped_as_the_alignment_allows() -> None:
    # normal incidence: every θs of one φs shares the sample pose (only β differs)
    normal = grid([0], [0], [20, 40, 60], [0, 90])
    g = pose_groups(plan_of(normal), MODEL)
    assert g.max() + 1 == 2
    assert np.all(g[normal[:, 3] == 0] == g[0]) and np.all(g[normal[:, 3] > 0] != g[0])
    # oblique incidence: in-plane forward scatter shares one pose, out-of-plane fields do not
    oblique = grid([30], [0], [20, 40, 60], [180, 90])
    g = pose_groups(plan_of(oblique), MODEL)
    fwd = np.isclose(oblique[:, 3], np.pi)
    assert len(set(g[fwd].tolist())) == 1
    assert len(set(g[~fwd].tolist())) == int((~fwd).sum())
    assert not set(g[fwd].tolist()) & set(g[~fwd].tolist())


def test_motion_order_visits_each_pose_once_and_sweeps_beta_monotonically() -> None:
    f = grid([0, 30], [0], np.arange(10, 81, 10), np.arange(0, 360, 45))
    plan = plan_of(f)
    order = order_fields(plan, MODEL, "motion")
    assert is_permutation(order, len(plan))
    gid = pose_groups(plan, MODEL)
    runs = np.flatnonzero(np.diff(gid[order]) != 0) + 1
    assert len(runs) + 1 == gid.max() + 1  # every group is one contiguous run
    assert robot_moves(plan, order) == gid.max()
    directions = []
    for seg in np.split(order, runs):
        d = np.diff(plan.beta[seg])
        assert np.all(d >= 0) or np.all(d <= 0)
        if d.size and np.any(d != 0):
            directions.append(bool(d[d != 0][0] > 0))
    assert True in directions and False in directions  # back and forth, not always upward
    assert sequence_time(plan, order, MODEL) < 0.8 * sequence_time(plan, None, MODEL)


def test_compensation_splits_groups_by_commanded_pose() -> None:
    f = grid([0], [0], [20, 40, 60], [0])
    plain = pose_groups(plan_of(f), MODEL)
    assert plain.max() == 0
    rng = np.random.default_rng(5)
    table = CompensationTable(f, Rotation.from_rotvec(rng.normal(0, 1e-4, (len(f), 3))).as_matrix(),
                              np.zeros((len(f), 3)))
    split = pose_groups(plan_of(f, table), MODEL)
    assert split.max() + 1 == len(f)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_fields_give_a_deterministic_permutation_no_slower_than_file(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 300
    f = np.stack([rng.uniform(0, 70 * DEG, n), rng.uniform(0, 2 * np.pi, n),
                  rng.uniform(0, 70 * DEG, n), rng.uniform(0, 2 * np.pi, n)], axis=-1)
    a = field_alpha(*f.T)
    plan = plan_of(f[(a > 6 * DEG) & (a < 174 * DEG)])
    order = order_fields(plan, MODEL)
    assert is_permutation(order, len(plan))
    np.testing.assert_array_equal(order, order_fields(plan, MODEL))
    assert sequence_time(plan, order, MODEL) <= sequence_time(plan, None, MODEL)


def test_two_opt_never_lengthens_the_nearest_neighbour_tour() -> None:
    rng = np.random.default_rng(8)
    f = grid([0, 20, 45], [0], np.arange(10, 71, 15), np.sort(rng.uniform(0, 360, 7)))
    plan = plan_of(f)
    nn_only = order_fields(plan, MODEL, max_rounds=0)
    improved = order_fields(plan, MODEL)
    assert is_permutation(nn_only, len(plan)) and is_permutation(improved, len(plan))
    assert sequence_time(plan, improved, MODEL) <= sequence_time(plan, nn_only, MODEL) + 1e-9


@settings(max_examples=25)
@given(
    tracked=st.booleans(),
    theta_i=st.lists(st.sampled_from([0, 10, 25, 40, 60]), min_size=1, max_size=3, unique=True),
    theta_s=st.lists(st.integers(0, 75), min_size=1, max_size=5, unique=True),
    phi_s=st.lists(st.integers(0, 359), min_size=1, max_size=5, unique=True),
    shuffle=st.integers(0, 2**31 - 1),
)
def test_never_slower_than_file_order_on_random_grids(
    tracked, theta_i, theta_s, phi_s, shuffle
) -> None:
    f = grid(theta_i, [0], theta_s, phi_s)
    if len(f) == 0:
        return
    f = f[np.random.default_rng(shuffle).permutation(len(f))]
    plan = plan_of(f)
    model = BenchTimeModel(track_after_robot_move=tracked)
    order = order_fields(plan, model)
    assert is_permutation(order, len(plan))
    assert sequence_time(plan, order, model) <= sequence_time(plan, None, model) + 1e-9


def test_one_pose_in_shuffled_order_becomes_one_monotonic_sweep() -> None:
    f = grid([0], [0], [70, 20, 50, 10, 40, 60, 30], [0])
    plan = plan_of(f)
    order = order_fields(plan, MODEL)
    assert is_permutation(order, len(plan))
    assert np.all(np.diff(plan.beta[order]) > 0)
    assert sequence_time(plan, order, MODEL) < sequence_time(plan, None, MODEL)


def test_file_method_and_trivial_plans() -> None:
    plan = plan_of(grid([0, 30], [0], [20, 40], [0, 90]))
    np.testing.assert_array_equal(order_fields(plan, MODEL, "file"), np.arange(len(plan)))
    one = plan_of(grid([0], [0], [30], [0]))
    np.testing.assert_array_equal(order_fields(one, MODEL), [0])
    with pytest.raises(ValueError, match="'random'"):
        order_fields(plan, MODEL, "random")


def test_the_order_is_scored_on_the_executed_cost() -> None:
    """Moving in sequence, the ordering minimises robot + stage: its order is not slower on that
    cost than the order made for overlapped moves (and vice versa)."""
    plan = plan_of(grid([0, 20, 40, 60], [0], np.arange(10, 81, 10), np.arange(0, 360, 45)))
    seq = BenchTimeModel(overlap_moves=False)
    o_seq, o_ov = order_fields(plan, seq), order_fields(plan, MODEL)
    assert sequence_time(plan, o_seq, seq) <= sequence_time(plan, o_ov, seq) + 1e-9
    assert sequence_time(plan, o_ov, MODEL) <= sequence_time(plan, o_seq, MODEL) + 1e-9


def test_local_search_runs_at_every_size_and_never_lengthens_the_tour() -> None:
    """No size cliff: 2-opt/Or-opt improve the nearest-neighbour tour of many pose groups."""
    rng = np.random.default_rng(4)
    f = np.radians(np.column_stack([rng.uniform(0, 70, 3000), np.zeros(3000),
                                    rng.uniform(5, 80, 3000), rng.uniform(0, 360, 3000)]))
    a = field_alpha(*f.T)
    plan = plan_of(f[(a > 6 * DEG) & (a < 174 * DEG)][:2000])
    nn_only = order_fields(plan, MODEL, max_rounds=0)
    improved = order_fields(plan, MODEL)
    assert len(np.unique(pose_groups(plan))) > 1500  # above the old 2-opt limit
    assert sequence_time(plan, improved, MODEL) < sequence_time(plan, nn_only, MODEL)


def _distinct_pose_fields(seed: int, n: int) -> np.ndarray:
    """``n`` seeded random fields at oblique incidence whose commanded poses all differ."""
    rng = np.random.default_rng(seed)
    f = np.radians(np.column_stack([rng.uniform(15, 60, 4 * n), np.zeros(4 * n),
                                    rng.uniform(10, 70, 4 * n), rng.uniform(20, 340, 4 * n)]))
    a = field_alpha(*f.T)
    f = f[(a > 6 * DEG) & (a < 174 * DEG)]
    _, first = np.unique(pose_groups(plan_of(f), MODEL), return_index=True)
    return f[np.sort(first)][:n]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_small_plans_reach_the_brute_force_optimum(seed: int) -> None:
    """Seven poses: every order is tried; the ordering finds the shortest (any start)."""
    from itertools import permutations

    plan = plan_of(_distinct_pose_fields(seed, 7))
    assert len(np.unique(pose_groups(plan, MODEL))) == 7
    best = min(sequence_time(plan, np.array(p), MODEL) for p in permutations(range(7)))
    assert sequence_time(plan, order_fields(plan, MODEL), MODEL) == pytest.approx(best, abs=1e-9)


def _search_setup(seed: int, n: int):  # type: ignore[no-untyped-def]
    from bsdf_instrument.ordering import (
        TABLE_NEIGHBOURS,
        _Edges,
        _Groups,
        _nearest_neighbour_tour,
        _Neighbours,
    )

    plan = plan_of(_distinct_pose_fields(seed, n))
    groups = _Groups(plan, pose_groups(plan, MODEL), MODEL)
    nb = _Neighbours.of(groups, MODEL, TABLE_NEIGHBOURS)
    tour, forward = _nearest_neighbour_tour(groups, MODEL, 0, 16, nb)
    edges = _Edges(groups, MODEL, nb.nbr, nb.robot, nb.tracker)
    return groups, nb, tour, forward, edges


@pytest.mark.parametrize("seed", [0, 1])
def test_the_kicked_search_never_returns_a_longer_path_than_its_start(seed: int) -> None:
    """Kicks that do not pay are undone window by window: from the nearest-neighbour tour and
    from its own local optimum, the path is a permutation and never longer."""
    from bsdf_instrument.ordering import _kicked_search, _local_search, _path_edges

    groups, nb, tour, forward, edges = _search_setup(seed, 150)
    g = len(groups)
    optimum = _local_search(groups, MODEL, tour, forward, nb.nbr[:, :8], edges, 200)
    for start_t, start_f in ((tour, forward), optimum):
        t, f = _kicked_search(groups, MODEL, start_t, start_f, nb.nbr[:, :8], edges,
                              batches=6, window=16, max_rounds=200, seed=seed)
        assert np.array_equal(np.sort(t), np.arange(g))
        assert (_path_edges(groups, t, f, edges).sum()
                <= _path_edges(groups, start_t, start_f, edges).sum() + 1e-9)


def test_the_kicked_search_is_deterministic_for_a_seed_and_improves_the_local_optimum() -> None:
    groups, nb, tour, forward, edges = _search_setup(5, 200)
    from bsdf_instrument.ordering import _kicked_search, _local_search, _path_edges

    t0, f0 = _local_search(groups, MODEL, tour, forward, nb.nbr[:, :8], edges, 200)
    runs = [_kicked_search(groups, MODEL, t0, f0, nb.nbr[:, :8], edges, batches=20,
                           window=24, max_rounds=200, seed=11) for _ in range(2)]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert (_path_edges(groups, *runs[0], edges).sum()
            < _path_edges(groups, t0, f0, edges).sum() - 1e-6)


def test_the_hashed_edge_index_agrees_with_a_binary_search() -> None:
    from bsdf_instrument.ordering import _KeyIndex

    rng = np.random.default_rng(2)
    keys = np.unique(rng.integers(0, 10**9, 5000))
    query = np.concatenate([rng.choice(keys, 3000), rng.integers(0, 10**9, 3000)])
    j = np.minimum(np.searchsorted(keys, query), keys.size - 1)
    np.testing.assert_array_equal(_KeyIndex(keys).find(query), np.where(keys[j] == query, j, -1))
