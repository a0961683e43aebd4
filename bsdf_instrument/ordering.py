"""Motion-aware field ordering: visit the fields of a plan in an order that takes less bench time.

What the geometry allows: the two-rotation alignment puts V_inc on V_incident, then turns the
sample about V_incident until the plane (V_inc, V_obs) contains V_observation(β). Two fields share
one sample pose exactly when they share V_inc and that plane (with the same sense): in-plane
fields of one incidence, every θs of one φs at normal incidence, repeated fields. Those differ in
β only, so the stage alone serves them. Every other field needs a robot move — a rotation about
the beam, with settling (and, in a validation run, a tracker measurement): the dominant cost.

The method, on the commanded flange poses (``plan.flange_rotation_s1`` / ``_translation_s1``, so
compensation corrections are respected) and, when the time model has an arm, their joints (one
inverse kinematics per distinct pose; the transition costs are then joint-space move times, so
the tour optimises the time the arm really takes):

1. group fields whose commanded poses coincide (within the time model's no-move thresholds);
   inside a group the stage sweeps β monotonically, up or down (boustrophedon), entering at the
   end nearest to where the stage is;
2. order the groups by a greedy nearest-neighbour tour on the time model's transition cost as
   the phase executes it (:func:`~bsdf_instrument.timing.move_time`: max(robot, stage) where
   robot and stage move together, robot + stage where in sequence [+ tracker]; with an arm
   the joints charged between each pose's copies nearest home, so that a tour does not wind a
   joint up to its limit: :func:`_robot_time_unwound`), candidates proposed by a KD-tree on an
   embedding (joints over their speeds with an arm, else the pose; β weighed
   :data:`EMBED_BETA_WEIGHT`) so that 100 000 groups need no N×N matrix;
3. improve the tour by 2-opt segment reversals (exact for oriented groups: reversing a segment
   reverses each group's sweep and keeps its inner transitions) and Or-opt segment moves, both
   proposed by each group's nearest neighbours (robot times tabled once for
   :data:`TABLE_NEIGHBOURS` of them), evaluated all at once per round and applied in
   independent sets; after the first round only the groups whose tour neighbours changed
   propose moves (don't-look bits). Every size gets it: the work per round is O(G·k). The
   path starts at ``start`` (the park: its first move counted) or anywhere; its end is free;
4. iterate: batches of double-bridge kicks, one per window of positions, re-optimised inside
   the windows and kept window by window only where not longer (:func:`_kicked_search`); the
   budget shrinks with the group count so the work stays linear (:func:`_kick_budget`);
5. keep the file order instead if the time model says it is not slower (so the result is never
   worse than the file).

Deterministic: seeded randomness (``seed``), ties broken by index. Pure computation, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bsdf_instrument.neighbours import NeighbourIndex, neighbour_index
from bsdf_instrument.planning import FieldPlan
from bsdf_instrument.timing import (
    DEFAULT_TIME_MODEL,
    BenchTimeModel,
    arm_joints,
    follow_joints,
    joint_move_time,
    joint_speeds,
    joint_step,
    move_time,
    point_time,
    robot_moves,
    robot_path_times,
    robot_time_between,
    rotation_angle_between,
    sequence_time,
    stage_move_time,
)

Arr = NDArray[np.float64]
Idx = NDArray[np.int64]

METHODS = ("motion", "file")
#: neighbours per group whose robot times are tabled (the local search makes edges to these)
TABLE_NEIGHBOURS = 40
#: cost (s) added to a move the safety check refused (``order_fields(avoid=...)``): more than
#: any tour of real moves saves, finite so that the local search's gains stay exact sums
AVOID_PENALTY_S = 1.0e5


def pose_groups(plan: FieldPlan, model: BenchTimeModel = DEFAULT_TIME_MODEL) -> Idx:
    """Group id per field (N,): fields with the same commanded flange pose share an id.

    Poses are binned at a quarter of the no-move thresholds, so members of one group are never
    a robot move apart. Ids are numbered by first appearance in the file.
    """
    n = len(plan)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    rot_bin = max(model.robot_min_move_rad, 1e-12) / 4.0
    pos_bin = max(model.robot_min_move_m, 1e-12) / 4.0
    keys = np.concatenate([
        np.round(plan.flange_rotation_s1.reshape(n, 9) / rot_bin),
        np.round(plan.flange_translation_s1 / pos_bin),
    ], axis=1).astype(np.int64)
    inverse = _row_ids(keys)
    first = np.full(int(inverse.max()) + 1, n, dtype=np.int64)
    np.minimum.at(first, inverse, np.arange(n))
    rank = np.empty_like(first)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    return rank[inverse]


#: odd 64-bit multipliers of the row hash (:func:`_row_ids`), one per key column
_ROW_MUL = (np.arange(1, 13, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) | np.uint64(1)


def _row_ids(keys: Idx) -> Idx:
    """Id per row of ``keys`` (N, 12) such that equal rows share an id and different rows do
    not: ``np.unique(keys, axis=0, return_inverse=True)``'s inverse, via a 64-bit hash of each
    row and a 1-D unique (several times faster: no structured sort); every row is compared with
    the first row of its hash, and on any collision the exact row-wise unique is used."""
    with np.errstate(over="ignore"):
        h = (keys.astype(np.uint64) * _ROW_MUL[:keys.shape[1]]).sum(axis=1, dtype=np.uint64)
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if np.array_equal(keys, keys[first[inverse]]):
        return inverse.astype(np.int64)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _tracker(model: BenchTimeModel, angle: Arr, dist: Arr) -> Arr | float:
    """Tracker time (s) a move of ``angle``/``dist`` adds."""
    if not model.track_after_robot_move:
        return 0.0
    return np.where(robot_moves(angle, dist, model), model.tracker_measure_s, 0.0)


def _transition(
    model: BenchTimeModel, Ra: Arr, ta: Arr, ba: Arr, Rb: Arr, tb: Arr, bb: Arr,
    qa: Arr | None = None, qb: Arr | None = None,
) -> Arr:
    """Cost (s) of moving from (pose a, β a) to (pose b, β b), readings excluded: the concurrent
    move plus the tracker measurement a robot move may require. Symmetric in a and b. ``q*``:
    the poses' joints when the model has an arm (joint-space move times)."""
    angle = rotation_angle_between(Ra, Rb)
    dist = np.linalg.norm(tb - ta, axis=-1)
    robot = robot_time_between(model, Ra, ta, Rb, tb, qa, qb)
    stage = stage_move_time(ba, bb, model)
    return move_time(robot, stage, model) + _tracker(model, angle, dist)


def _robot_costs(model: BenchTimeModel, Ra: Arr, ta: Arr, Rb: Arr, tb: Arr,
                 qa: Arr | None = None, qb: Arr | None = None) -> tuple[Arr, Arr]:
    """(robot move time, tracker time) in s between poses a and b (broadcast)."""
    angle = rotation_angle_between(Ra, Rb)
    dist = np.linalg.norm(tb - ta, axis=-1)
    tracker = _tracker(model, angle, dist)
    return (_robot_time_unwound(model, Ra, ta, Rb, tb, qa, qb),
            np.broadcast_to(tracker, angle.shape))


def _robot_time_unwound(model: BenchTimeModel, Ra: Arr, ta: Arr, Rb: Arr, tb: Arr,
                        qa: Arr | None, qb: Arr | None) -> Arr:
    """The robot's time a → b as the ordering charges it: :func:`robot_time_between`, but with
    an arm the joints travel from the joints of a to those of b, each pose's joints its copy
    nearest home (:func:`arm_joints`), not the short way round to the copy nearest a. Along a
    path the arm's joints follow the moves (:func:`~bsdf_instrument.timing.follow_joints`):
    a tour that keeps taking the short way round winds a joint (wrist 3, turning the sample
    about the beam) up to its limit, where it unwinds the long way — seconds that no transition
    cost shows (at 100 fields one such unwinding made a tour 2.9 % longer). Charged from the
    copies nearest home, every move of a tour is timed as the arm makes it, as long as no move
    turns a joint more than half a turn; where both ways are the same (no joint beyond half a
    turn) this is :func:`robot_time_between` exactly."""
    short = robot_time_between(model, Ra, ta, Rb, tb, qa, qb)
    if model.arm is None or qa is None or qb is None:
        return short
    qa, qb = np.asarray(qa, float), np.asarray(qb, float)
    direct = qb - qa
    if not np.any(np.abs(direct) > np.pi):  # nothing goes the other way round
        return short
    extra = joint_move_time(direct, model) - joint_move_time(joint_step(qa, qb, model), model)
    return np.where((short > 0) & np.isfinite(extra), short + extra, short)


def _enter(
    model: BenchTimeModel, robot: Arr, tracker: Arr, beta: float, lo: Arr, hi: Arr
) -> tuple[Arr, NDArray[np.bool_]]:
    """Cheapest transition into each candidate group given the robot part, and whether to
    enter it at its low-β end (sweep forward)."""
    c_lo = move_time(robot, stage_move_time(beta, lo, model), model)
    c_hi = move_time(robot, stage_move_time(beta, hi, model), model)
    fw = c_lo <= c_hi
    return np.where(fw, c_lo, c_hi) + tracker, fw


class _Groups:
    """Per-group pose and β range, with members sorted by β."""

    def __init__(self, plan: FieldPlan, gid: Idx, model: BenchTimeModel) -> None:
        n = len(plan)
        self.members = np.lexsort((np.arange(n), plan.beta, gid))  # by group, then β, then index
        counts = np.bincount(gid)
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        head = self.members[self.bounds[:-1]]
        self.R = plan.flange_rotation_s1[head]
        self.t = plan.flange_translation_s1[head]
        self.lo = plan.beta[head]
        self.hi = plan.beta[self.members[self.bounds[1:] - 1]]
        #: the groups' joints (one IK per group) when the model times moves in joint space
        self.q: Arr | None = arm_joints(model, self.R, self.t) if model.arm is not None else None
        self.q_embedded: Arr | None = None
        #: moves between groups to avoid (keys a·G + b, both ways, sorted): see ``avoid``
        self.avoid = np.zeros(0, dtype=np.int64)

    def avoid_moves(self, gid: Idx, pairs: Idx) -> None:
        """Avoid the moves between the groups of field pairs ``pairs (M, 2)`` (both ways: the
        local search's reversals take a transition's cost as symmetric); pairs inside one group
        (stage-only moves) are not avoidable and are left."""
        a, b = gid[pairs[:, 0]], gid[pairs[:, 1]]
        a, b = a[a != b], b[a != b]
        g = len(self)
        self.avoid = np.unique(np.concatenate([self.avoid, a * g + b, b * g + a]))

    def penalty(self, a: Idx | int, b: Idx | int) -> Arr:
        """:data:`AVOID_PENALTY_S` where the move a → b is to be avoided, else 0."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        if not self.avoid.size:
            return np.zeros(np.broadcast(a, b).shape)
        return np.where(np.isin(a * len(self) + b, self.avoid), AVOID_PENALTY_S, 0.0)

    def joints(self, idx: Idx | int) -> Arr | None:
        return None if self.q is None else self.q[idx]

    def __len__(self) -> int:
        return int(self.lo.size)

    def ends(self, tour: Idx, forward: NDArray[np.bool_]) -> tuple[Arr, Arr]:
        """(entry β, exit β) per tour position, ``forward[p]`` the sweep of ``tour[p]``."""
        lo, hi = self.lo[tour], self.hi[tour]
        return np.where(forward, lo, hi), np.where(forward, hi, lo)

    def expand(self, tour: Idx, forward: NDArray[np.bool_]) -> Idx:
        parts = []
        for g, fw in zip(tour.tolist(), forward.tolist(), strict=True):
            seg = self.members[self.bounds[g]:self.bounds[g + 1]]
            parts.append(seg if fw else seg[::-1])
        return np.concatenate(parts).astype(np.int64)


def _joint_embedding(groups: _Groups, model: BenchTimeModel) -> Arr | None:
    """Joints over their speeds (s), when every group has joints; else None (computed once)."""
    if groups.q is None or np.isnan(groups.q).any():
        return None
    if groups.q_embedded is None:
        groups.q_embedded = groups.q / joint_speeds(model)
    return groups.q_embedded


#: weight of β in the neighbour embedding: a move costs max(robot, stage) where the two move
#: together, so β matters only where the stage's turn outlasts the robot's move; at full weight
#: the neighbour lists favour groups at the same β over groups a short robot move away
#: (2000 fields: 4.5 % over LKH-3's tour; at 0.3: 1.4 %)
EMBED_BETA_WEIGHT = 0.3


def _embedding(groups: _Groups, model: BenchTimeModel, beta: Arr) -> Arr:
    """Points whose Euclidean distances approximate move durations (s): joints over their
    speeds with an arm, else ‖ΔR‖_F ≈ √2·angle and the translation over its speed."""
    g = len(groups)
    qe = _joint_embedding(groups, model)
    robot = [qe] if qe is not None else [
        groups.R.reshape(g, 9) / (math.sqrt(2.0) * model.robot_angular_speed_rad_s),
        groups.t / model.robot_linear_speed_m_s]
    return np.concatenate([*robot, (EMBED_BETA_WEIGHT * beta / model.stage_speed_rad_s)[:, None]],
                          axis=1)


@dataclass(frozen=True, eq=False)
class _Neighbours:
    """Each group's ``k`` nearest groups in the embedding (itself excluded), the KD-tree, and
    the robot and tracker times to each (computed once for the tour and the local search)."""

    tree: NeighbourIndex
    nbr: Idx
    robot: Arr
    tracker: Arr

    @classmethod
    def of(cls, groups: _Groups, model: BenchTimeModel, k: int) -> _Neighbours:
        g = len(groups)
        X = _embedding(groups, model, 0.5 * (groups.lo + groups.hi))
        tree = neighbour_index(X)
        kk = min(k + 1, g)
        idx = tree.query(X, k=kk)[1].reshape(g, kk)
        # drop each group itself (first unless a duplicate point ties); keep k columns
        self_col = idx == np.arange(g)[:, None]
        drop = np.where(self_col.any(axis=1), np.argmax(self_col, axis=1), kk - 1)
        keep = np.ones_like(idx, dtype=bool)
        keep[np.arange(g), drop] = False
        nbr = idx[keep].reshape(g, kk - 1) if kk > 1 else idx
        q = groups.q
        robot, tracker = _robot_costs(model, groups.R[:, None], groups.t[:, None],
                                      groups.R[nbr], groups.t[nbr],
                                      None if q is None else q[:, None],
                                      None if q is None else q[nbr])
        robot = robot + groups.penalty(np.arange(g)[:, None], nbr)
        return cls(tree, nbr, robot, np.array(tracker, float))


def _nearest_neighbour_tour(
    groups: _Groups, model: BenchTimeModel, start: int | _Start, k: int, nb: _Neighbours
) -> tuple[Idx, NDArray[np.bool_]]:
    """Greedy tour from ``start`` (a group, swept up; or a start pose: the group and sweep
    cheapest from it): each step goes to the unvisited group (and sweep direction)
    with the smallest transition cost among the ``k`` KD-tree neighbours of the current group
    (robot parts precomputed for all groups at once); when they are all visited, among more
    neighbours of the current (pose, β), and finally among all unvisited groups."""
    g = len(groups)
    tree, nbr, robot_nb, tracker_nb = nb.tree, nb.nbr, nb.robot, nb.tracker
    visited = np.zeros(g, dtype=bool)
    tour = np.empty(g, dtype=np.int64)
    forward = np.ones(g, dtype=bool)
    if isinstance(start, _Start):
        cost, fw = _enter(model, start.robot, start.tracker, start.beta, groups.lo, groups.hi)
        cur = int(np.flatnonzero(cost == cost.min())[0])
        forward[0] = bool(fw[cur])
    else:
        cur = start
    beta = float(groups.hi[cur] if forward[0] else groups.lo[cur])
    visited[cur] = True
    tour[0] = cur
    for step in range(1, g):
        free = ~visited[nbr[cur]]
        if free.any():
            cand = nbr[cur][free]
            robot, tracker = robot_nb[cur][free], tracker_nb[cur][free]
        else:
            cand = np.zeros(0, dtype=np.int64)
            if 8 * k < g - step:
                ii = tree.query(_embedding_point(groups, model, cur, beta), k=8 * k)[1]
                cand = ii[~visited[ii]]
            if cand.size == 0:
                cand = np.flatnonzero(~visited)
            robot, tracker = _pair_costs(groups, model, np.full(cand.size, cur), cand)
        cost, fw = _enter(model, robot, tracker, beta, groups.lo[cand], groups.hi[cand])
        best = np.flatnonzero(cost == cost.min())
        pick = best[np.argmin(cand[best])]
        cur = int(cand[pick])
        forward[step] = bool(fw[pick])
        beta = float(groups.hi[cur] if fw[pick] else groups.lo[cur])
        visited[cur] = True
        tour[step] = cur
    return tour, forward


def _embedding_point(groups: _Groups, model: BenchTimeModel, g: int, beta: float) -> Arr:
    qe = _joint_embedding(groups, model)
    robot = [qe[g]] if qe is not None else [
        groups.R[g].reshape(9) / (math.sqrt(2.0) * model.robot_angular_speed_rad_s),
        groups.t[g] / model.robot_linear_speed_m_s]
    return np.concatenate([*robot, [EMBED_BETA_WEIGHT * beta / model.stage_speed_rad_s]])


def _pair_costs(groups: _Groups, model: BenchTimeModel, a: Idx, b: Idx) -> tuple[Arr, Arr]:
    """(robot move time, tracker time) between groups ``a`` and ``b`` (element-wise)."""
    q = groups.q
    robot, tracker = _robot_costs(model, groups.R[a], groups.t[a], groups.R[b], groups.t[b],
                                  None if q is None else q[a], None if q is None else q[b])
    return robot + groups.penalty(a, b), tracker


@dataclass(frozen=True, eq=False)
class _Start:
    """Where the path starts (the pose the phase moves from, and β): the robot and tracker
    time from it to every group (G,), the avoided first moves' penalty included."""

    beta: float
    robot: Arr
    tracker: Arr

    @classmethod
    def of(cls, groups: _Groups, model: BenchTimeModel, R: Arr, t: Arr, beta: float,
           avoid: Idx) -> _Start:
        R, t = np.asarray(R, float), np.asarray(t, float)
        q = None if groups.q is None else arm_joints(model, R, t)
        robot, tracker = _robot_costs(model, R[None], t[None], groups.R, groups.t,
                                      None if q is None else q[None], groups.q)
        robot = robot.copy()
        robot[avoid] += AVOID_PENALTY_S
        return cls(float(beta), robot, np.array(np.broadcast_to(tracker, robot.shape), float))

    def cost(self, b: Idx, beta_b: Arr, model: BenchTimeModel) -> Arr:
        """Executed cost (s) of the first move, into group b at ``beta_b``."""
        return (move_time(self.robot[b], stage_move_time(self.beta, beta_b, model), model)
                + self.tracker[b])


_HASH_MUL = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing


class _KeyIndex:
    """Where each of a set of distinct, sorted, non-negative int64 keys is (open addressing,
    linear probing, load ≤ 1/2): a lookup costs one or two gathers, where a binary search over
    the keys costs ~20 dependent ones (the local search's hot path); a key not settled in two
    probes is binary-searched."""

    def __init__(self, keys: Idx) -> None:
        self.keys = keys
        self.bits = max(4, int(np.ceil(np.log2(2 * max(keys.size, 1)))))
        self.mask = (1 << self.bits) - 1
        self.slots = np.full(1 << self.bits, -1, dtype=np.int64)  # index into keys, -1 empty
        pending = np.arange(keys.size, dtype=np.int64)
        h = self._hash(keys)
        while pending.size:
            hp = h[pending]
            free = self.slots[hp] == -1
            slot, first = np.unique(hp[free], return_index=True)
            self.slots[slot] = pending[free][first]
            placed = np.zeros(keys.size, dtype=bool)
            placed[pending[free][first]] = True
            pending = pending[~placed[pending]]
            h[pending] = (h[pending] + 1) & self.mask

    def _hash(self, key: Idx) -> Idx:
        with np.errstate(over="ignore"):
            mixed = key.astype(np.uint64) * _HASH_MUL
        return (mixed >> np.uint64(64 - self.bits)).astype(np.int64)

    def find(self, key: Idx) -> Idx:
        """Index of each key in ``keys`` (-1 where absent)."""
        out = np.full(key.shape, -1, dtype=np.int64)
        todo = np.arange(key.size, dtype=np.int64)
        flat = key.reshape(-1)
        h = self._hash(flat)
        res = out.reshape(-1)
        for _ in range(2):  # two probes settle nearly all; the few left: binary search
            s = self.slots[h[todo]]
            found = s >= 0
            match = found.copy()
            match[found] = self.keys[s[found]] == flat[todo[found]]
            res[todo[match]] = s[match]
            todo = todo[found & ~match]
            h[todo] = (h[todo] + 1) & self.mask
        if todo.size:
            j = np.minimum(np.searchsorted(self.keys, flat[todo]), self.keys.size - 1)
            res[todo] = np.where(self.keys[j] == flat[todo], j, -1)
        return out


class _Edges:
    """Transition costs of moves between oriented groups. The robot part of a pair of groups is
    looked up in the neighbour table (each group and its neighbours, both ways, computed once);
    a pair not in it is computed when ``exact``, else taken as infinite (a move that needs it
    is not proposed: the local search makes edges to neighbours only)."""

    def __init__(self, groups: _Groups, model: BenchTimeModel, nbr: Idx, robot_nb: Arr,
                 tracker_nb: Arr, start: _Start | None = None) -> None:
        self.groups, self.model = groups, model
        #: the fixed start of the path (None: the start is free)
        self.start = start
        g = len(groups)
        self.g = g
        a = np.repeat(np.arange(g, dtype=np.int64), nbr.shape[1])
        b = nbr.reshape(-1).astype(np.int64)
        keys = np.concatenate([a * g + b, b * g + a])
        robot = np.concatenate([robot_nb.reshape(-1)] * 2)
        tracker = np.concatenate([np.broadcast_to(tracker_nb, robot_nb.shape).reshape(-1)] * 2)
        self.keys, first = np.unique(keys, return_index=True)
        self.robot_of, self.tracker_of = robot[first], tracker[first]
        self.index = _KeyIndex(self.keys)

    def robot(self, a: Idx, b: Idx, exact: bool = False) -> tuple[Arr, Arr]:
        """Robot and tracker time a → b (element-wise); see the class for pairs not in the
        table."""
        a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
        key = a * self.g + b
        j = self.index.find(key)
        hit = j >= 0
        robot = np.where(hit, self.robot_of[j], np.inf)
        tracker = np.where(hit, self.tracker_of[j], 0.0)
        if exact and not hit.all():
            miss = ~hit
            r, t = _pair_costs(self.groups, self.model, a[miss], b[miss])
            robot[miss], tracker[miss] = r, t
        return robot, tracker

    def cost(self, a: Idx, beta_a: Arr, b: Idx, beta_b: Arr, exact: bool = False) -> Arr:
        """Executed cost (s) of the move from group a at β ``beta_a`` into group b at
        ``beta_b``: the robot and stage moves as executed (:func:`move_time`) + tracker."""
        robot, tracker = self.robot(a, b, exact)
        return move_time(robot, stage_move_time(beta_a, beta_b, self.model), self.model) + tracker


def _path_edges(groups: _Groups, tour: Idx, forward: NDArray[np.bool_], edges: _Edges) -> Arr:
    """E (G+1,): E[i] the executed cost of the move from position i to i+1; E[G-1] = 0 (the
    free end), E[G] (read as E[-1]) the first move from the start, 0 when it is free."""
    g = tour.size
    b_in, b_out = groups.ends(tour, forward)
    E = np.zeros(g + 1)
    E[:g - 1] = edges.cost(tour[:-1], b_out[:-1], tour[1:], b_in[1:], exact=True)
    if edges.start is not None:
        E[g] = float(edges.start.cost(tour[:1], b_in[:1], edges.model)[0])
    return E


def _local_search(
    groups: _Groups, model: BenchTimeModel, tour: Idx, forward: NDArray[np.bool_],
    nbr: Idx, edges: _Edges, max_rounds: int, *, cuts: Idx | None = None,
    active: NDArray[np.bool_] | None = None,
) -> tuple[Idx, NDArray[np.bool_]]:
    """2-opt and Or-opt on the open path of oriented groups (a free end; the start free or,
    with ``edges.start``, the first move from it counted), the moves
    proposed by each group's neighbour list: a 2-opt reverses positions a+1..b (each group's
    sweep reversed too: exact, a group's inner transitions are symmetric) to make the edge
    from a group to one of its neighbours; an Or-opt moves a segment of 1–3 groups, as it is or
    reversed, next to a neighbour of its first or last group. Each round evaluates every such
    move at once (vectorised) and applies the improving ones whose gains are independent
    (:func:`_independent`), best first; from the second round on only groups whose tour
    neighbours changed propose moves (``active``: the groups that propose in the first round;
    default all). It stops when no move improves or after ``max_rounds``. ``cuts``: window
    boundaries (sorted positions, -1 and G included): only moves inside one window
    [cuts[j], cuts[j+1]] are made, its end positions and the edges outside it unchanged."""
    tour, forward = tour.copy(), forward.copy()
    g = tour.size
    if g < 3:
        return tour, forward
    k = nbr.shape[1]
    if active is None:
        active = np.ones(g, dtype=bool)  # groups whose tour neighbours changed (all, at first)
    start = edges.start
    for _ in range(max_rounds):
        pos = np.empty(g, dtype=np.int64)
        pos[tour] = np.arange(g)
        b_in, b_out = groups.ends(tour, forward)
        E = _path_edges(groups, tour, forward, edges)  # E[g - 1] = 0, E[-1] = E[g]: the ends
        act = active[tour]  # per position

        def C(i: Idx, bi: Arr, j: Idx, bj: Arr) -> Arr:
            """Cost from position i's group at β bi to position j's at bj; 0 where j is the
            free end (g); where i is the start (-1), the first move (0 if the start is free)."""
            jj = tour[np.minimum(j, g - 1)]
            c = edges.cost(tour[np.maximum(i, 0)], bi, jj, bj)
            first = 0.0 if start is None else start.cost(jj, bj, model)
            return np.where(j >= g, 0.0, np.where(i < 0, first, c))

        moves: list[tuple[Arr, Idx, Idx, Idx, Idx]] = []  # gain, kind, x, y, z
        # 2-opt: the new edge (position i → candidate at p), reversal of (lo+1 .. hi)
        at = np.flatnonzero(act)
        i = np.repeat(at, k)
        p = pos[nbr[tour[at]].reshape(-1)]
        # the new edge made at the successor side (lo, hi) or at the predecessor side
        lo = np.concatenate([np.minimum(i, p), np.minimum(i, p) - 1])
        hi = np.concatenate([np.maximum(i, p), np.maximum(i, p) - 1])
        ok = (lo < hi) & (lo >= -1)
        lo, hi = lo[ok], hi[ok]
        gain = (E[lo] + E[hi] - C(lo, b_out[lo], hi, b_out[hi])
                - C(lo + 1, b_in[lo + 1], hi + 1, b_in[np.minimum(hi + 1, g - 1)]))
        moves.append((gain, np.zeros_like(lo), lo, hi, np.zeros_like(lo)))
        # Or-opt: segment s..e inserted between q and q+1 (q = -1: at the start), kind 1 as
        # is, 2 reversed; every length, anchor and sense gathered, then evaluated at once
        parts: list[tuple[Idx, Idx, Idx, NDArray[np.bool_]]] = []  # s, e, q, reversed
        for length in (1, 2, 3):
            s_all = np.arange(0, g - length + 1)
            e_all = s_all + length - 1
            for end_is_start in (True, False):
                anchor = s_all if end_is_start else e_all
                live = act[anchor]
                cp = pos[nbr[tour[anchor[live]]]].reshape(-1)  # candidate positions
                s_l = np.repeat(s_all[live], k)
                e_l = np.repeat(e_all[live], k)
                for rev in (False, True):
                    # start anchor: as is after c / reversed before c; end anchor: as is
                    # before c / reversed after c
                    q_l = cp if end_is_start != rev else cp - 1
                    parts.append((s_l, e_l, q_l, np.full(s_l.size, rev)))
        sv, ev, qv, rv = (np.concatenate([pt[j] for pt in parts]) for j in range(4))
        valid = (qv >= -1) & ((qv < sv - 1) | (qv > ev))
        sv, ev, qv, rv = sv[valid], ev[valid], qv[valid], rv[valid]
        nxt = np.minimum(ev + 1, g - 1)
        remove = E[sv - 1] + E[ev] - C(sv - 1, b_out[sv - 1], ev + 1, b_in[nxt])
        qn = np.minimum(qv + 1, g - 1)
        head, tail = np.where(rv, ev, sv), np.where(rv, sv, ev)  # first and last after the move
        add = (C(qv, b_out[qv], head, np.where(rv, b_out[ev], b_in[sv]))
               + C(tail, np.where(rv, b_in[sv], b_out[ev]), qv + 1, b_in[qn]))
        moves.append((remove - (add - E[qv]), np.where(rv, 2, 1), sv, ev, qv))
        gains = np.concatenate([m[0] for m in moves])
        kind = np.concatenate([m[1] for m in moves])
        xs = np.concatenate([m[2] for m in moves])
        ys = np.concatenate([m[3] for m in moves])
        zs = np.concatenate([m[4] for m in moves])
        good = np.flatnonzero(gains > 1e-9)
        kd, x, y, z = kind[good], xs[good], ys[good], zs[good]
        lo = np.where(kd == 0, x, np.minimum(x - 1, z))
        hi = np.where(kd == 0, y + 1, np.maximum(y + 1, z + 1))
        if cuts is not None:  # inside one window: [lo, hi] within [cuts[j], cuts[j+1]]
            inside = hi <= cuts[np.searchsorted(cuts, lo, side="right")]
            good, kd, x, y, z, lo, hi = (a[inside] for a in (good, kd, x, y, z, lo, hi))
        if good.size == 0:
            break
        rank = np.argsort(-gains[good], kind="stable")
        good, kd, x, y, z, lo, hi = (a[rank] for a in (good, kd, x, y, z, lo, hi))
        picked = _independent(lo, hi, kd == 0)
        sel = np.flatnonzero(picked)
        before = _adjacent(tour)
        for m in sel[np.argsort((hi - lo)[sel], kind="stable")].tolist():  # inner first
            _apply(tour, forward, int(kd[m]), int(x[m]), int(y[m]), int(z[m]))
        after = _adjacent(tour)
        active = np.any(np.sort(before, axis=1) != np.sort(after, axis=1), axis=1)
    return tour, forward


def _kicked_search(
    groups: _Groups, model: BenchTimeModel, tour: Idx, forward: NDArray[np.bool_],
    nbr: Idx, edges: _Edges, batches: int, window: int, max_rounds: int, seed: int,
) -> tuple[Idx, NDArray[np.bool_]]:
    """Iterated local search, many kicks at once: each batch cuts the path into windows of
    ``window`` positions (a random offset per batch; a window's end positions stay), gives every
    window a double-bridge kick (two adjacent random segments of its interior swapped: a move
    2-opt and Or-opt cannot simply undo), re-optimises inside the windows from the groups the
    kick touched (:func:`_local_search` with ``cuts``), and keeps each window's new order only
    where its cost did not rise (windows are independent: the edges of one are not another's).
    So the path never gets longer. Seeded: the same ``seed`` gives the same order."""
    g = tour.size
    if g < 8 or batches <= 0:
        return tour, forward
    rng = np.random.default_rng(seed)
    w = max(8, min(window, g))
    for _ in range(batches):
        off = int(rng.integers(0, w))
        inner = np.arange(off, g, w)
        cuts = np.unique(np.concatenate([[-1], inner, [g]])).astype(np.int64)
        E = _path_edges(groups, tour, forward, edges)
        cum = np.concatenate([[0.0], np.cumsum(E[:g - 1])])
        ends = np.clip(cuts, 0, g - 1)
        first_window = cuts[:-1] < 0  # holds the first move from the start (E[g])
        before = cum[ends[1:]] - cum[ends[:-1]] + np.where(first_window, E[g], 0.0)
        new_t, new_f = tour.copy(), forward.copy()
        touched = np.zeros(g, dtype=bool)
        first, last = cuts[:-1] + 1, cuts[1:] - 1  # the interior of each window
        for a0, a1 in zip(first.tolist(), last.tolist(), strict=True):
            if a1 - a0 < 2:
                continue
            p1, p2, p3 = np.sort(rng.choice(np.arange(a0, a1 + 2), size=3, replace=False))
            if p2 - p1 < 1 or p3 - p2 < 1:
                continue
            new_t[p1:p3] = np.concatenate([tour[p2:p3], tour[p1:p2]])
            new_f[p1:p3] = np.concatenate([forward[p2:p3], forward[p1:p2]])
            for q in (p1 - 1, p1, p3 - 1, p3, p1 + p3 - p2 - 1, p1 + p3 - p2):
                if 0 <= q < g:
                    touched[new_t[q]] = True
        if not touched.any():
            continue
        new_t, new_f = _local_search(groups, model, new_t, new_f, nbr, edges, max_rounds,
                                     cuts=cuts, active=touched)
        E = _path_edges(groups, new_t, new_f, edges)
        cum = np.concatenate([[0.0], np.cumsum(E[:g - 1])])
        after = cum[ends[1:]] - cum[ends[:-1]] + np.where(first_window, E[g], 0.0)
        keep = after <= before + 1e-9
        pos_window = np.searchsorted(cuts, np.arange(g), side="right") - 1
        take = keep[pos_window]
        tour = np.where(take, new_t, tour)
        forward = np.where(take, new_f, forward)
    return tour, forward


def _adjacent(tour: Idx) -> Idx:
    """Per group (G, 2): the groups before and after it in the tour (-1 at the ends)."""
    g = tour.size
    out = np.full((g, 2), -1, dtype=np.int64)
    out[tour[1:], 0] = tour[:-1]
    out[tour[:-1], 1] = tour[1:]
    return out


def _independent(lo: Idx, hi: Idx, reversal: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Greedy (in the given order, best first) a set of moves whose gains do not depend on
    each other: intervals [lo, hi] of the positions each move changes or whose transitions it
    changes, pairwise disjoint, or — both reversals — one strictly inside the other (a
    reversal keeps the transitions inside it, mirrored: symmetric costs). Applied shortest
    first, each move then finds its positions as evaluated."""
    n = lo.size
    acc_lo = np.empty(n, dtype=np.int64)
    acc_hi = np.empty(n, dtype=np.int64)
    acc_rev = np.empty(n, dtype=bool)
    picked = np.zeros(n, dtype=bool)
    m = 0
    for j in range(n):
        a, b, r = int(lo[j]), int(hi[j]), bool(reversal[j])
        if m:
            L, H, R = acc_lo[:m], acc_hi[:m], acc_rev[:m]
            fine = (b < L) | (a > H)
            if r:
                fine |= R & (((a > L) & (b < H)) | ((a < L) & (b > H)))
            if not fine.all():
                continue
        acc_lo[m], acc_hi[m], acc_rev[m] = a, b, r
        m += 1
        picked[j] = True
    return picked


def _apply(tour: Idx, forward: NDArray[np.bool_], kd: int, x: int, y: int, z: int) -> None:
    """Apply one move in place: kind 0 reverses positions x+1..y; kind 1 (2: reversed) moves
    the segment x..y to between positions z and z+1."""
    if kd == 0:
        seg = slice(x + 1, y + 1)
        tour[seg] = tour[seg][::-1]
        forward[seg] = ~forward[seg][::-1]
        return
    seg_t, seg_f = tour[x:y + 1].copy(), forward[x:y + 1].copy()
    if kd == 2:
        seg_t, seg_f = seg_t[::-1], ~seg_f[::-1]
    n_seg = y - x + 1
    if z < x:  # insert before the segment: z+1 .. x-1 shift right
        rest_t, rest_f = tour[z + 1:x].copy(), forward[z + 1:x].copy()
        tour[z + 1:z + 1 + n_seg], forward[z + 1:z + 1 + n_seg] = seg_t, seg_f
        tour[z + 1 + n_seg:y + 1], forward[z + 1 + n_seg:y + 1] = rest_t, rest_f
    else:  # after: y+1 .. z shift left
        rest_t, rest_f = tour[y + 1:z + 1].copy(), forward[y + 1:z + 1].copy()
        n_rest = z - y
        tour[x:x + n_rest], forward[x:x + n_rest] = rest_t, rest_f
        tour[x + n_rest:z + 1], forward[x + n_rest:z + 1] = seg_t, seg_f


#: the kicked search's budget: KICK_WORK // G² batches, at most KICK_BATCHES_MAX, of windows
#: of KICK_WINDOW positions. Up to ~500 groups a batch costs mostly a fixed overhead per
#: local-search round, so small plans get the full 10 batches (30 found the same tours at 100
#: and 280 fields and 0.03 % shorter ones at 500, for 3× the time); above, a batch costs O(G)
#: and the count falls as 1/G², so the kicked search's time falls too (7 batches at 1000
#: groups, 2 at 2000, none above 2738) and the ordering's time stays that of steps 1–3 at the
#: largest sizes.
KICK_WORK = 7_500_000
KICK_BATCHES_MAX = 10
KICK_WINDOW = 24


def _kick_budget(g: int) -> tuple[int, int]:
    """(batches, window) of the kicked search for ``g`` groups."""
    return min(KICK_BATCHES_MAX, KICK_WORK // max(g, 1) ** 2), KICK_WINDOW


def route_time(plan: FieldPlan, order: Idx, model: BenchTimeModel,
               start: tuple[Arr, Arr, float] | None = None, *,
               joints: Arr | None = None) -> float:
    """Simulated duration (s) of visiting ``plan`` in ``order``: :func:`sequence_time` (the first
    point taken as reached), or with ``start`` (flange rotation, translation, β) the first point
    moved to from there, the joints following the path from the start pose's. ``joints``: the
    :func:`arm_joints` of the start pose (first row, when ``start`` is given) and of every field
    (N rows), when already computed — the same time without solving the IK again."""
    idx = np.asarray(order, dtype=np.int64)
    if joints is not None and model.arm is not None and idx.size >= 2 - (start is not None):
        return _route_time_of_joints(plan, idx, model, start, joints)
    if start is None:
        return sequence_time(plan, order, model)
    R = np.concatenate([np.asarray(start[0], float)[None], plan.flange_rotation_s1[idx]])
    t = np.concatenate([np.asarray(start[1], float)[None], plan.flange_translation_s1[idx]])
    b = np.concatenate([[float(start[2])], plan.beta[idx]])
    moved = robot_moves(rotation_angle_between(R[:-1], R[1:]),
                        np.linalg.norm(t[1:] - t[:-1], axis=-1), model)
    return float(np.sum(point_time(robot_path_times(R, t, model),
                                   stage_move_time(b[:-1], b[1:], model), moved, model)))


def _route_time_of_joints(plan: FieldPlan, idx: Idx, model: BenchTimeModel,
                          start: tuple[Arr, Arr, float] | None, joints: Arr) -> float:
    """:func:`route_time` with the IK of its poses given: the arithmetic of
    :func:`~bsdf_instrument.timing.robot_path_times` and :func:`~bsdf_instrument.timing.
    point_times`, ``joints`` in place of :func:`arm_joints` (tested equal)."""
    R, t, b = plan.flange_rotation_s1[idx], plan.flange_translation_s1[idx], plan.beta[idx]
    if start is not None:
        R = np.concatenate([np.asarray(start[0], float)[None], R])
        t = np.concatenate([np.asarray(start[1], float)[None], t])
        b = np.concatenate([[float(start[2])], b])
        q = np.concatenate([joints[:1], joints[1:][idx]])
    else:
        q = joints[idx]
    q = follow_joints(q, model)
    robot = robot_time_between(model, R[:-1], t[:-1], R[1:], t[1:], q[:-1], q[1:])
    stage = stage_move_time(b[:-1], b[1:], model)
    moved = robot_moves(rotation_angle_between(R[:-1], R[1:]),
                        np.linalg.norm(t[1:] - t[:-1], axis=-1), model)
    if start is None:  # the first point taken as reached: it pays its readings
        robot, stage = np.concatenate([[0.0], robot]), np.concatenate([[0.0], stage])
        moved = np.concatenate([[True], moved])
    return float(np.sum(point_time(robot, stage, moved, model)))


def order_fields(
    plan: FieldPlan,
    time_model: BenchTimeModel = DEFAULT_TIME_MODEL,
    method: str = "motion",
    *,
    start: tuple[Arr, Arr, float] | None = None,
    avoid: ArrayLike | None = None,
    candidates: int = 16,
    search_candidates: int = 8,
    max_rounds: int = 200,
    kick_batches: int | None = None,
    kick_window: int | None = None,
    seed: int = 0,
) -> Idx:
    """A permutation of ``range(len(plan))``: the order in which to visit the fields.

    ``method="file"`` keeps the file order; ``"motion"`` groups fields sharing a flange pose,
    sweeps β inside each group and tours the groups (nearest neighbour over ``candidates``
    KD-tree neighbours, then 2-opt and Or-opt on the ``search_candidates`` nearest of each
    group, at most ``max_rounds`` rounds; 0: the nearest-neighbour tour alone), then an
    iterated search with ``kick_batches`` batches of double-bridge kicks in windows of
    ``kick_window`` positions (default :func:`_kick_budget`: many for small plans, few for
    large; 0: none; random but seeded by ``seed``, so the order is reproducible), all on the
    executed cost (:func:`~bsdf_instrument.timing.move_time`: overlapped moves when the model
    overlaps them).

    ``start`` (flange rotation (3, 3), translation (3,) S2 in S1, β rad): where the phase
    moves from (the park pose), so the first move is part of the cost and the tour begins
    where it is cheapest from there; None: the start is free (the first point taken as
    reached). The end is free. ``avoid`` (M, 2) field indices: moves a → b (a = -1: the first
    move, from ``start``) the safety check refused; the tour avoids moves between those
    fields' pose groups (both ways) with a penalty of :data:`AVOID_PENALTY_S` each, so it
    makes one only where no other tour is found. The motion order is returned only when the
    time model rates it faster than the file order (both from ``start``).
    """
    if method not in METHODS:
        raise ValueError(f"unknown ordering method {method!r}; choose one of {METHODS}")
    n = len(plan)
    file_order = np.arange(n, dtype=np.int64)
    if method == "file" or n < 2:
        return file_order
    gid = pose_groups(plan, time_model)
    groups = _Groups(plan, gid, time_model)
    pairs = np.zeros((0, 2), dtype=np.int64) if avoid is None else \
        np.asarray(avoid, dtype=np.int64).reshape(-1, 2)
    if pairs.size and (pairs.max() >= n or pairs.min() < -1):
        raise ValueError(f"avoid: field indices must lie in -1..{n - 1}, got {pairs.tolist()}")
    first = pairs[:, 0] < 0
    groups.avoid_moves(gid, pairs[~first])
    origin: int | _Start = int(gid[0])
    if start is not None:
        origin = _Start.of(groups, time_model, start[0], start[1], start[2],
                           np.unique(gid[pairs[first, 1]]))
    if len(groups) == 1:
        forward = np.ones(1, dtype=bool)
        if isinstance(origin, _Start):
            forward = _enter(time_model, origin.robot, origin.tracker, origin.beta, groups.lo,
                             groups.hi)[1]
        tour = np.zeros(1, dtype=np.int64)
    else:
        k = max(1, candidates, search_candidates, TABLE_NEIGHBOURS)
        nb = _Neighbours.of(groups, time_model, k)
        tour, forward = _nearest_neighbour_tour(groups, time_model, origin, max(1, candidates),
                                                nb)
        if max_rounds > 0 and len(groups) > 2:
            ks = max(1, min(search_candidates, nb.nbr.shape[1]))
            edges = _Edges(groups, time_model, nb.nbr, nb.robot, nb.tracker,
                           origin if isinstance(origin, _Start) else None)
            tour, forward = _local_search(groups, time_model, tour, forward, nb.nbr[:, :ks],
                                          edges, max_rounds)
            batches, window = _kick_budget(len(groups))
            batches = batches if kick_batches is None else kick_batches
            window = window if kick_window is None else kick_window
            if batches > 0:
                before = np.sort(_adjacent(tour), axis=1)
                tour, forward = _kicked_search(groups, time_model, tour, forward,
                                               nb.nbr[:, :ks], edges, batches, window,
                                               max_rounds, seed)
                # moves across the windows, from the groups whose tour neighbours changed
                changed = np.any(before != np.sort(_adjacent(tour), axis=1), axis=1)
                tour, forward = _local_search(groups, time_model, tour, forward,
                                              nb.nbr[:, :ks], edges, max_rounds,
                                              active=changed)
    order = groups.expand(tour, forward)
    q = None  # the IK of the start and the fields, solved once for both route times
    if time_model.arm is not None:
        q = arm_joints(time_model, plan.flange_rotation_s1, plan.flange_translation_s1)
        if start is not None:
            q = np.concatenate([arm_joints(time_model, start[0], start[1])[None], q])
    if route_time(plan, order, time_model, start, joints=q) < route_time(
            plan, file_order, time_model, start, joints=q):
        return order
    return file_order
