"""Simulated acquisition time of a full BSDF sequence in file order and in motion-aware order.

Takes the acquire grid of the shipped ``sequences/full-bsdf.yaml`` (through
``bsdf_instrument.config.load_sequence``) — or, when that file is absent, the equivalent grid
below — plans it on the nominal ``csl-config1`` bench and prints the time model's durations:
``naive_s`` (file order), ``ordered_s`` (``order_fields(method="motion")``) and the saving.
Fields whose α lies outside the characterised α(β) range cannot be planned and are dropped
(their count is printed). Target: at least 30 % less than file order.

    python tests/benchmarks/bench_ordering.py [--sequence PATH] [--json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from bsdf_instrument.ordering import order_fields, pose_groups
from bsdf_instrument.planning import plan_fields
from bsdf_instrument.timing import DEFAULT_TIME_MODEL, sequence_time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_planning import bench_geometry, exact_characterisation, plannable

SEQUENCE = pathlib.Path(__file__).resolve().parents[2] / "sequences" / "full-bsdf.yaml"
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


def sequence_fields(path: pathlib.Path) -> tuple[np.ndarray, str]:
    """The acquire fields (rad) of a sequence file, or the stand-in grid if it is absent."""
    if not path.is_file():
        return _grid_fields(FALLBACK_GRID), "built-in grid (sequences/full-bsdf.yaml absent)"
    from bsdf_instrument.config import load_sequence

    seq = load_sequence(path)
    parts = [ph.fields for ph in seq.phases if ph.kind == "acquire" and ph.fields is not None]
    if not parts:
        raise SystemExit(f"{path}: no acquire phase with fields; give --sequence another file")
    return np.concatenate(parts), str(path)


def run(path: pathlib.Path) -> dict[str, Any]:
    char = exact_characterisation(bench_geometry())
    fields, source = sequence_fields(path)
    ok = plannable(char, fields)
    plan = plan_fields(char, fields[ok])
    model = DEFAULT_TIME_MODEL
    t0 = time.perf_counter()
    order = order_fields(plan, model, method="motion")
    elapsed = time.perf_counter() - t0
    naive = sequence_time(plan, None, model)
    ordered = sequence_time(plan, order, model)
    return {
        "benchmark": "ordering",
        "source": source,
        "fields": int(ok.sum()),
        "dropped_unplannable": int((~ok).sum()),
        "pose_groups": int(pose_groups(plan, model).max() + 1),
        "naive_s": naive,
        "ordered_s": ordered,
        "saving_pct": 100.0 * (1.0 - ordered / naive),
        "ordering_compute_s": elapsed,
        "target_saving_pct": 30.0,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequence", type=pathlib.Path, default=SEQUENCE,
                   help="sequence file (default: the shipped sequences/full-bsdf.yaml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    r = run(args.sequence)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"{r['fields']} fields from {r['source']} ({r['dropped_unplannable']} dropped, "
              f"{r['pose_groups']} distinct poses): naive_s = {r['naive_s']:.0f} s, "
              f"ordered_s = {r['ordered_s']:.0f} s, saving {r['saving_pct']:.1f} % "
              f"(ordering took {r['ordering_compute_s']:.2f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
