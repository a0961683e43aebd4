"""Planning throughput: alignment, β, translation and compensation lookup for N fields.

Plans N random fields (default 100 000) end to end through ``plan_fields`` with a compensation
table of ~50 calibrated fields, on the nominal geometry of the shipped bench file
``sim/benches/csl-config1.yaml`` characterised exactly (no measurement noise: speed does not
depend on it). Prints the median of the repeats and ``fields_per_s``. Target: 100 000 fields in
under 0.5 s.

    python tests/benchmarks/bench_planning.py [--fields N] [--repeats R] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import AlphaTable, field_alpha
from bsdf_instrument.compensation import CompensationTable
from bsdf_instrument.geometry import BenchGeometry
from bsdf_instrument.planning import Characterisation, FieldPlan, plan_fields
from bsdf_instrument.rotations import axis_angle_matrix

BENCH = "csl-config1"
DEG = np.pi / 180


def bench_geometry(name: str = BENCH) -> BenchGeometry:
    """The nominal geometry of a shipped bench file."""
    from bsdf_instrument.config import load_bench
    from sim.resources import packaged_bench

    bench = load_bench(packaged_bench(name))
    bench.require("geometry")
    assert bench.geometry is not None
    return bench.geometry


def exact_characterisation(g: BenchGeometry) -> Characterisation:
    """The characterisation an error-free bench would measure: nominal frames, and
    V_observation(β) = V_incident turned by β about the detector axis (α(β) = |β|)."""
    betas = g.characterisation_betas
    obs = axis_angle_matrix(np.broadcast_to(g.detector_axis_s0, (betas.size, 3)), betas) @ \
        g.incident_s0
    table = AlphaTable.from_vectors(betas, g.incident_s0, obs)
    return Characterisation(g.s0_in_tracker, g.s1_in_s0, g.tool, g.detector_centre_s0,
                            g.detector_axis_s0, g.incident_s0, table)


def plannable(char: Characterisation, fields: np.ndarray, margin: float = 0.5 * DEG) -> np.ndarray:
    """Mask of fields whose α lies inside the characterised α(β) range (with a margin)."""
    a = field_alpha(*np.asarray(fields).T)
    table = char.alpha_table
    return (a > table.alpha.min() + margin) & (a < table.alpha.max() - margin)


def random_fields(char: Characterisation, n: int, seed: int = 1) -> np.ndarray:
    """``n`` random plannable fields (θi, θs ≤ 80°, any azimuth), rad."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    got = 0
    while got < n:
        m = 2 * (n - got) + 16
        f = np.stack([rng.uniform(0, 80 * DEG, m), rng.uniform(0, 2 * np.pi, m),
                      rng.uniform(0, 80 * DEG, m), rng.uniform(0, 2 * np.pi, m)], axis=-1)
        f = f[plannable(char, f)]
        out.append(f)
        got += len(f)
    return np.concatenate(out)[:n]


def compensation_table(char: Characterisation, k: int = 50, seed: int = 2) -> CompensationTable:
    """A table of ``k`` calibrated fields with corrections of a few hundred arcsec / 0.1 mm."""
    rng = np.random.default_rng(seed)
    cal = random_fields(char, k, seed=seed)
    r_corr = Rotation.from_rotvec(rng.normal(0, 1e-3, (k, 3))).as_matrix()
    t_corr = rng.normal(0, 1e-4, (k, 3))
    return CompensationTable(cal, r_corr, t_corr, {"source": "bench_planning synthetic"})


def run(n_fields: int, repeats: int) -> dict[str, Any]:
    char = exact_characterisation(bench_geometry())
    table = compensation_table(char)
    fields = random_fields(char, n_fields)
    plan_fields(char, fields[:1000], table)  # warm-up (imports, caches)
    times = []
    plan: FieldPlan | None = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan = plan_fields(char, fields, table)
        times.append(time.perf_counter() - t0)
    assert plan is not None and len(plan) == n_fields
    median = statistics.median(times)
    return {
        "benchmark": "planning",
        "bench": BENCH,
        "fields": n_fields,
        "calibrated_fields": len(table),
        "repeats": repeats,
        "median_s": median,
        "min_s": min(times),
        "fields_per_s": n_fields / median,
        "target_s_for_100k": 0.5,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fields", type=int, default=100_000, help="number of fields (default 1e5)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.fields < 1 or args.repeats < 1:
        p.error("--fields and --repeats must be >= 1")
    result = run(args.fields, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"planned {result['fields']} fields (compensation table of "
              f"{result['calibrated_fields']}): median {result['median_s']:.3f} s over "
              f"{result['repeats']} repeats, fields_per_s = {result['fields_per_s']:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
