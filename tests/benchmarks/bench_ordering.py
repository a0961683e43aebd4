"""Simulated acquisition time of a full BSDF sequence in file order and in motion-aware order.

Takes the shipped ``sequences/full-bsdf.yaml`` (through ``bsdf_instrument.config.load_sequence``)
— or, when that file is absent, the stand-in grid below — and plans its acquire fields on the
nominal ``csl-config1`` bench with a compensation table on the file's calibrate fields (seeded
synthetic corrections of a few hundred arcsec, as an uncompensated robot needs), so fields get
the nearest calibrated correction as in a real run. The time model reads ``samples`` × ``nplc``
of the acquire phase and times robot moves in joint space with the bench's arm (csl-config1's
UR10e: the slowest joint, URScript movej speed and acceleration; ``--cartesian``: the old
flange-pose model). Prints the durations ``naive_s`` (file order), ``ordered_s``
(``order_fields(method="motion")``) and the saving, and beside them the Cartesian model's
times of the same two orders (``cartesian_naive_s``, ``cartesian_of_order_s``). Fields whose α
lies outside the characterised α(β) range cannot be planned and are dropped (their count is
printed). Target: at least 30 % less than file order.

``executed_s``: the time the acquire phase executes for the motion order
(:func:`sequences.phases.acquire.phase_point_times`): robot and stage together where the bench's
keep-out check of both moving together (:func:`bsdf_instrument.limits.overlap_clearance`, the
csl-config1 limits) passes, else robot then stage; ``executed_sequential_s`` the same order
moved in sequence. ``reference_s``: the executed time of an independent near-optimal tour on the
same cost (the time model's transitions, each joint the short way round as the arm moves it —
not the ordering's own charge, which takes each pose's joints nearest home), from LKH-3 (the
``elkai`` package, a benchmark-only dependency: ``pip install elkai``), solved as a symmetric
TSP on two nodes per pose group (its two sweep ends, tied by a forced edge; one node where the
group's fields share one β), a start node (the park pose at β = 0, where the phase's first
move starts; its edges the first move's cost) and a free end node tied to it by a forced edge;
every executed time here includes the first move from the park, and the ordering is given that
start (as the preflight and the acquire phase give it); where LKH's matrix would not fit
(``--reference-max-groups``) or elkai is absent, the best of the library's own local search
from ``--starts`` random starts instead (not independent: ``reference_method`` says which).
``--sizes 100,500,2000,5000`` adds the same figures for seeded random subsets of a fine grid
(``order_s``: the ordering's compute time; ``kick_batches``: the iterated search's default
budget at that group count).

    PYTHONPATH=. python tests/benchmarks/bench_ordering.py [--sequence PATH] [--track]
        [--cartesian] [--sizes N,...] [--no-reference] [--json]
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import sys
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.ordering import order_fields, pose_groups
from bsdf_instrument.planning import plan_fields
from bsdf_instrument.timing import (
    BenchTimeModel,
    arm_joints,
    move_time,
    robot_time_between,
    sequence_time,
    stage_move_time,
)
from bsdf_instrument.units import ARCSEC

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_planning import BENCH, bench_geometry, exact_characterisation, plannable


def shipped_sequence(name: str = "full-bsdf.yaml") -> pathlib.Path:
    """The sequence file shipped in the ``sequences`` package (installed or source tree)."""
    import importlib.resources as resources

    return pathlib.Path(str(resources.files("sequences").joinpath(name)))


SEQUENCE = shipped_sequence()
# The stand-in grid (deg), θi outermost … φs innermost like the sequence loader.
FALLBACK_GRID = {
    "theta_i_deg": [0.0, 20.0, 40.0, 60.0],
    "phi_i_deg": [0.0],
    "theta_s_deg": np.arange(0.0, 80.1, 10.0),
    "phi_s_deg": np.arange(0.0, 359.9, 30.0),
}


def _grid_fields(grid: dict[str, Any]) -> np.ndarray:
    axes = [np.asarray(grid[k], float) for k in ("theta_i_deg", "phi_i_deg", "theta_s_deg",
                                                 "phi_s_deg")]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.radians(np.stack([m.reshape(-1) for m in mesh], axis=-1))


@dataclass(frozen=True)
class Workload:
    """What the benchmark plans: acquire fields (rad), calibrated fields, radiometer settings."""

    fields: np.ndarray
    calibrated: np.ndarray | None
    samples: int
    nplc: float
    source: str


def workload(path: pathlib.Path) -> Workload:
    """The acquire and calibrate fields of a sequence file, or the stand-in grid if absent."""
    if not path.is_file():
        return Workload(_grid_fields(FALLBACK_GRID), None, 5, 1.0,
                        "built-in grid (sequences/full-bsdf.yaml absent)")
    from bsdf_instrument.config import load_sequence

    seq = load_sequence(path)
    acq = [ph for ph in seq.phases if ph.kind == "acquire" and ph.fields is not None]
    cal = [ph.fields for ph in seq.phases if ph.kind == "calibrate" and ph.fields is not None]
    if not acq:
        raise SystemExit(f"{path}: no acquire phase with fields; give --sequence another file")
    params = acq[0].params
    return Workload(np.concatenate([ph.fields for ph in acq]),
                    np.concatenate(cal) if cal else None,
                    int(params.get("samples", 5)), float(params.get("nplc", 1.0)), str(path))


def synthetic_compensation(char: Any, calibrated: np.ndarray, seed: int = 3
                           ) -> CompensationTable:
    """Corrections a calibration could have found: ~300" rotations and ~0.2 mm shifts (seeded)."""
    cal = calibrated[plannable(char, calibrated)]
    rng = np.random.default_rng(seed)
    r = Rotation.from_rotvec(rng.normal(0, 300 * ARCSEC, (len(cal), 3))).as_matrix()
    return CompensationTable(cal, r, rng.normal(0, 2e-4, (len(cal), 3)),
                             {"source": "bench_ordering synthetic"})


def bench_arm(name: str = BENCH) -> Any:
    """The ``arm:`` of a shipped bench file (its ArmSetup)."""
    from bsdf_instrument.config import load_bench
    from sim.resources import packaged_bench

    return load_bench(packaged_bench(name)).arm


def bench_limits(name: str = BENCH) -> Any:
    """The safety limits of a shipped bench file."""
    from bsdf_instrument.config import load_bench
    from sim.resources import packaged_bench

    return load_bench(packaged_bench(name)).safety_limits


def park_start(name: str = BENCH) -> tuple[np.ndarray, np.ndarray, float]:
    """Where the acquire phase's first move starts: the bench's park pose, β = 0."""
    from bsdf_instrument.config import load_bench
    from sequences.preflight import park_pose
    from sim.resources import packaged_bench

    park = park_pose(load_bench(packaged_bench(name)))
    return park.rotation, park.origin, 0.0


def overlap_flags(plan: Any, order: np.ndarray, char: Any, limits: Any,
                  start: tuple[np.ndarray, np.ndarray, float]) -> np.ndarray:
    """Per move of ``order`` (the first from ``start``), whether robot and stage may move
    together: the guard's check (:func:`overlap_clearance`) from the previous pose."""
    from bsdf_instrument.limits import overlap_clearance

    R = np.concatenate([start[0][None], plan.flange_rotation_s1[order]])
    t = np.concatenate([start[1][None], plan.flange_translation_s1[order]])
    b = np.concatenate([[start[2]], plan.beta[order]])
    c = overlap_clearance(limits, char, R[:-1], t[:-1], R[1:], t[1:], b[:-1], b[1:])
    return np.isfinite(c) & (c >= 0)


def executed_s(plan: Any, order: np.ndarray, model: BenchTimeModel,
               overlap: np.ndarray | None,
               start: tuple[np.ndarray, np.ndarray, float]) -> float:
    """What the acquire phase executes for ``order``, the first move from ``start``."""
    from sequences.phases.acquire import phase_point_times

    return float(phase_point_times(plan, order, model, start, overlap=overlap).sum())


def _lkh_order(plan: Any, model: BenchTimeModel, start: tuple[np.ndarray, np.ndarray, float],
               runs: int = 1, seed: int = 1) -> np.ndarray:
    """LKH-3 (elkai) on the ordering's executed cost: one node per pose group whose fields share
    one β, two (its low and high β ends, tied by a forced edge) per group that sweeps β; a
    start node S (the park, its edge to a node the first move's cost) tied by a forced edge to
    a free end node F; returns the order. (One node for a single-β group keeps the matrix at
    ~(G + 2)² — 4 650 groups at 5 000 fields — where two per group made it 4× that.)"""
    from elkai import _elkai  # type: ignore[import-not-found]

    from bsdf_instrument.ordering import _Groups, _robot_costs, _Start

    gid = pose_groups(plan, model)
    groups = _Groups(plan, gid, model)
    G = len(groups)
    q = groups.q
    qa, qb = (None, None) if q is None else (q[:, None], q[None])
    tracker = _robot_costs(model, groups.R[:, None], groups.t[:, None], groups.R[None],
                           groups.t[None], qa, qb)[1]
    # the time model's own transition (joints the short way round), not the ordering's charge
    robot = robot_time_between(model, groups.R[:, None], groups.t[:, None], groups.R[None],
                               groups.t[None], qa, qb)
    robot = 0.5 * (robot + robot.T)  # the ordering's cost is taken symmetric
    tracker = np.broadcast_to(tracker, robot.shape)
    sweeps = groups.hi > groups.lo
    grp = np.repeat(np.arange(G), np.where(sweeps, 2, 1))  # the group of each node
    low = np.ones(grp.size, dtype=bool)  # node at the group's low-β end
    second = np.flatnonzero(np.diff(np.concatenate([[-1], grp])) == 0)
    low[second] = False
    ends = np.where(low, groups.lo[grp], groups.hi[grp])  # β of each node
    M = grp.size
    cost = (move_time(robot[grp][:, grp], stage_move_time(ends[:, None], ends[None], model),
                      model) + tracker[grp][:, grp])
    del robot, tracker
    first = _Start.of(groups, model, start[0], start[1], start[2], np.zeros(0, np.int64))
    q0 = None if q is None else arm_joints(model, start[0], start[1])[None]
    first.robot[:] = robot_time_between(model, start[0][None], start[1][None], groups.R,
                                        groups.t, q0, q)
    first_cost = first.cost(grp, ends, model)  # S → node: the first move, into that end
    scale = 1e4  # 0.1 ms resolution
    big = int(scale * (max(cost.max(), first_cost.max()) + 10.0)) * 4
    S, F = M, M + 1
    W = np.full((M + 2, M + 2), big, dtype=np.int64)
    W[:M, :M] += np.rint(cost * scale).astype(np.int64)
    del cost
    W[S, :M] = W[:M, S] = big + np.rint(first_cost * scale).astype(np.int64)
    W[F, :] = W[:, F] = big  # the free end
    W[S, F] = W[F, S] = 0
    W[second - 1, second] = W[second, second - 1] = 0  # a sweeping group's two ends
    np.fill_diagonal(W, 0)
    buf = io.StringIO()
    np.savetxt(buf, W, fmt="%d")
    del W
    problem = (f"TYPE : TSP\nDIMENSION : {M + 2}\nEDGE_WEIGHT_TYPE : EXPLICIT\n"
               f"EDGE_WEIGHT_FORMAT : FULL_MATRIX\nEDGE_WEIGHT_SECTION\n{buf.getvalue()}")
    params = f"RUNS = {runs}\nSEED = {seed}\nPROBLEM_FILE = :stdin:\n"
    tour = [int(v) - 1 for v in _elkai.solve_problem(params, problem)]
    k = tour.index(S)
    tour = tour[k:] + tour[:k]  # S first
    if tour[1] == F:  # S, F, ...: read the cycle the other way
        tour = [S, *tour[1:][::-1]]
    if tour[-1] != F:
        raise RuntimeError("LKH broke the forced start-end edge: raise the forcing weight")
    order_g, fw = [], []
    p = 1
    while p < len(tour) - 1:
        a = tour[p]
        g = int(grp[a])
        if sweeps[g]:
            b = tour[p + 1]
            if grp[b] != g:
                raise RuntimeError("LKH broke a forced edge: raise the forcing weight")
            p += 2
        else:
            p += 1
        order_g.append(g)
        fw.append(bool(low[a]))
    return groups.expand(np.array(order_g, dtype=np.int64), np.array(fw, dtype=bool))


def _multistart_order(plan: Any, model: BenchTimeModel, starts: int,
                      start: tuple[np.ndarray, np.ndarray, float], seed: int = 1) -> np.ndarray:
    """The best of the library's ordering from ``starts`` seeded random file orders."""
    from bsdf_instrument.ordering import route_time

    rng = np.random.default_rng(seed)
    best, best_s = None, np.inf
    for _ in range(starts):
        perm = rng.permutation(len(plan))
        o = perm[order_fields(plan.take(perm), model, start=start, max_rounds=10_000)]
        s = route_time(plan, o, model, start)
        if s < best_s:
            best, best_s = o, s
    assert best is not None
    return best


def reference(plan: Any, model: BenchTimeModel, max_groups: int, starts: int,
              start: tuple[np.ndarray, np.ndarray, float]) -> tuple[np.ndarray, str]:
    """A near-optimal order on the same cost (from the same start) and the method that found
    it."""
    G = int(pose_groups(plan, model).max() + 1)
    if max_groups >= G:
        try:
            return _lkh_order(plan, model, start), "LKH-3 (elkai)"
        except ImportError:
            pass
    return (_multistart_order(plan, model, starts, start),
            f"own local search, best of {starts} starts")


def figures(plan: Any, model: BenchTimeModel, char: Any, limits: Any, *,
            ref: bool, max_groups: int, starts: int) -> dict[str, Any]:
    """Ordering time, executed time (overlap where clear, and in sequence), the reference, all
    from the park (the acquire phase's first move)."""
    start = park_start()
    t0 = time.perf_counter()
    order = order_fields(plan, model, method="motion", start=start)
    order_s = time.perf_counter() - t0
    from bsdf_instrument.ordering import _kick_budget

    seq_model = replace(model, overlap_moves=False)
    groups = int(pose_groups(plan, model).max() + 1)
    out: dict[str, Any] = {
        "fields": len(plan),
        "pose_groups": groups,
        "kick_batches": _kick_budget(groups)[0],
        "order_s": order_s,
        "executed_s": executed_s(plan, order, model,
                                 overlap_flags(plan, order, char, limits, start), start),
        "executed_sequential_s": executed_s(plan, order, seq_model, None, start),
        "overlapped_moves": int(overlap_flags(plan, order, char, limits, start).sum()),
    }
    # the order the phase visits: learning the moves the overlap check does not clear
    from sequences.phases.acquire import CheckedOrder, visiting_order

    checks = [0.0]

    def check(o: np.ndarray) -> CheckedOrder:
        c0 = time.process_time()
        flags = overlap_flags(plan, o, char, limits, start)
        checks[0] += time.process_time() - c0
        return CheckedOrder(np.zeros(0, dtype=np.int64), flags)

    t0 = time.process_time()
    learned = visiting_order(plan, list(range(len(plan))), model, "motion", start=start,
                             refused=check)
    out["order_learned_cpu_s"] = time.process_time() - t0 - checks[0]
    out["overlap_check_cpu_s"] = checks[0]
    out["executed_learned_s"] = executed_s(plan, learned, model,
                                           overlap_flags(plan, learned, char, limits, start),
                                           start)
    if ref:
        t0 = time.perf_counter()
        r, method = reference(plan, model, max_groups, starts, start)
        out["reference_compute_s"] = time.perf_counter() - t0
        out["reference_method"] = method
        out["reference_s"] = executed_s(plan, r, model, overlap_flags(plan, r, char, limits,
                                                                      start), start)
        out["ordered_over_reference"] = out["executed_s"] / out["reference_s"]
        out["learned_over_reference"] = out["executed_learned_s"] / out["reference_s"]
    return out


def grid_subset(char: Any, n: int, seed: int = 7) -> np.ndarray:
    """``n`` fields drawn (seeded, file order kept) from a fine grid like full-bsdf's: θi 0–70°
    by 5°, φi 0, θs 5–80° by 2.5°, φs every 10°."""
    g = _grid_fields({"theta_i_deg": np.arange(0.0, 70.1, 5.0), "phi_i_deg": [0.0],
                      "theta_s_deg": np.arange(5.0, 80.1, 2.5),
                      "phi_s_deg": np.arange(0.0, 359.9, 10.0)})
    g = g[plannable(char, g)]
    rng = np.random.default_rng(seed)
    return g[np.sort(rng.choice(len(g), size=min(n, len(g)), replace=False))]


def run(path: pathlib.Path, track: bool = False, cartesian: bool = False,
        sizes: tuple[int, ...] = (), ref: bool = True, max_groups: int = 5000,
        starts: int = 8, seeds: tuple[int, ...] = (7,), full: bool = True) -> dict[str, Any]:
    char = exact_characterisation(bench_geometry())
    limits = bench_limits()
    w = workload(path)
    ok = plannable(char, w.fields)
    table = None if w.calibrated is None else synthetic_compensation(char, w.calibrated)
    plan = plan_fields(char, w.fields[ok], table)
    flat = BenchTimeModel(radiometer_samples=w.samples, radiometer_nplc=w.nplc,
                          track_after_robot_move=track)
    model = flat if cartesian else replace(flat, arm=bench_arm())
    t0 = time.perf_counter()
    order = order_fields(plan, model, method="motion", start=park_start())
    elapsed = time.perf_counter() - t0
    naive = sequence_time(plan, None, model)
    ordered = sequence_time(plan, order, model)
    out = {
        "benchmark": "ordering",
        "time_model": "cartesian" if cartesian else f"joint space ({model.arm.model.name})",
        "cartesian_naive_s": sequence_time(plan, None, flat),
        "cartesian_of_order_s": sequence_time(plan, order, flat),
        "source": w.source,
        "fields": int(ok.sum()),
        "dropped_unplannable": int((~ok).sum()),
        "calibrated_fields": 0 if table is None else len(table),
        "track_after_robot_move": track,
        "pose_groups": int(pose_groups(plan, model).max() + 1),
        "naive_s": naive,
        "ordered_s": ordered,
        "saving_pct": 100.0 * (1.0 - ordered / naive),
        "ordering_compute_s": elapsed,
        "target_saving_pct": 30.0,
    }
    if full:
        fig = figures(plan, model, char, limits, ref=ref, max_groups=max_groups, starts=starts)
        out.update({k: v for k, v in fig.items() if k not in ("fields", "pose_groups")})
    cal = None if w.calibrated is None else w.calibrated
    out["sizes"] = []
    for n in sizes:
        for seed in seeds:
            f = grid_subset(char, n, seed)
            tab = None if cal is None else synthetic_compensation(char, cal)
            fig = figures(plan_fields(char, f, tab), model, char, limits, ref=ref,
                          max_groups=max_groups, starts=starts)
            out["sizes"].append({"subset_seed": seed, **fig})
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", type=pathlib.Path, default=SEQUENCE,
                   help="sequence file (default: the shipped sequences/full-bsdf.yaml)")
    p.add_argument("--track", action="store_true",
                   help="time model with a tracker measurement after every robot move")
    p.add_argument("--cartesian", action="store_true",
                   help="time robot moves from the flange pose change (no arm)")
    p.add_argument("--sizes", default="",
                   help="comma-separated field counts of grid subsets to order too")
    p.add_argument("--no-reference", action="store_true", help="skip the reference solver")
    p.add_argument("--reference-max-groups", type=int, default=5000,
                   help="largest pose-group count LKH is given (its matrix is ~(G+2)^2)")
    p.add_argument("--starts", type=int, default=8,
                   help="random starts of the fallback reference")
    p.add_argument("--subset-seeds", default="7",
                   help="comma-separated seeds of the --sizes grid subsets (7: the benchmark's)")
    p.add_argument("--no-full", action="store_true",
                   help="skip the sequence file's own figures (the --sizes subsets only)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    sizes = tuple(int(v) for v in args.sizes.split(",") if v.strip())
    seeds = tuple(int(v) for v in args.subset_seeds.split(",") if v.strip())
    r = run(args.sequence, args.track, args.cartesian, sizes, not args.no_reference,
            args.reference_max_groups, args.starts, seeds, not args.no_full)
    if args.json or args.no_full:
        print(json.dumps(r))
    else:
        print(f"{r['time_model']}: "
              f"{r['fields']} fields from {r['source']} ({r['dropped_unplannable']} dropped, "
              f"{r['calibrated_fields']} calibrated, {r['pose_groups']} distinct poses): "
              f"naive_s = {r['naive_s']:.0f} s, "
              f"ordered_s = {r['ordered_s']:.0f} s, saving {r['saving_pct']:.1f} % "
              f"(ordering took {r['ordering_compute_s']:.2f} s); executed_s = "
              f"{r['executed_s']:.0f} s (in sequence {r['executed_sequential_s']:.0f} s)"
              + (f", reference_s = {r['reference_s']:.0f} s ({r['reference_method']})"
                 if "reference_s" in r else ""))
        for z in r["sizes"]:
            print(f"  {z['fields']} fields, {z['pose_groups']} poses: order_s = "
                  f"{z['order_s']:.2f} s, executed_s = {z['executed_s']:.0f} s"
                  + (f", reference_s = {z['reference_s']:.0f} s "
                     f"(×{z['ordered_over_reference']:.4f}, {z['reference_method']})"
                     if "reference_s" in z else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
