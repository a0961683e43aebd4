"""Memory per field of the preflight (and of a run), behind ``sequences.memory``'s estimate.

For each N, a fresh process loads an N-field acquire grid on the shipped ``csl-config1`` twin and
runs the preflight (the dry run's plan, visiting order and limit check) — or, with ``--run``, the
whole run (characterise + acquire, one reading per point), or with ``--dry-run`` the CLI's
``run --dry-run`` untraced (peak RSS, wall and CPU seconds: the issue 15 figures, 1,000,000 fields
within 4 GB, 100,000-field preflight time). Prints the tracemalloc peak (numpy's
buffers included) and the growth of the process's peak RSS, each per field, next to the
estimator's ``BYTES_PER_FIELD``; the marginal figure (between the two largest N) is the one the
estimate must cover. ``--calibrated K`` also times and measures acquire's neighbour-error step
for K calibrated fields and 5,000 acquired ones.

    python tests/benchmarks/bench_memory.py [--fields 2000 10000 20000] [--run | --dry-run]
        [--calibrated 4000] [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from typing import Any

from grid_sequence import write_grid_sequence

CHILD = r"""
import json, resource, sys, time, tracemalloc
from pathlib import Path
n_ti, n_ts, mode, folder = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], Path(sys.argv[4])
seq = folder / "seq.yaml"  # written by the parent (grid_sequence.py)
from bsdf_instrument.config import load_bench, load_sequence
from sequences.preflight import preflight
from sim.resources import packaged_bench
bench, sequence = load_bench(packaged_bench("csl-config1")), load_sequence(seq)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
t = time.perf_counter()
cpu = time.process_time()
traced = None
if mode == "run":
    from bsdf_instrument.cli.main import main
    rc = main(["run", str(seq), "--out", str(folder / "run"), "--quiet"])
    assert rc == 0, rc
elif mode == "dry-run":
    import contextlib, io
    from bsdf_instrument.cli.main import main
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main(["run", str(seq), "--dry-run"])
    assert rc == 0, rc
else:
    tracemalloc.start()
    preflight(bench, sequence)
    traced = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"fields": n_ti * n_ts, "traced_peak_b": traced, "rss_growth_b": peak - base,
                  "peak_rss_b": peak, "wall_s": time.perf_counter() - t,
                  "cpu_s": time.process_time() - cpu}))
"""

NEIGHBOUR = r"""
import json, sys, time, tracemalloc
import numpy as np
from scipy.spatial.transform import Rotation
from bsdf_instrument.compensation import CompensationTable
from sequences.phases.acquire import neighbour_error_rad
k = int(sys.argv[1]); rng = np.random.default_rng(1)
def fields(n):
    return np.radians(np.column_stack([rng.uniform(0, 80, n), rng.uniform(-180, 180, n),
                                       rng.uniform(0, 80, n), rng.uniform(-180, 180, n)]))
table = CompensationTable(fields(k), Rotation.random(k, rng).as_matrix(), np.zeros((k, 3)))
query = fields(5000)
tracemalloc.start(); t = time.perf_counter()
neighbour_error_rad(table, query, "idw")
wall = time.perf_counter() - t; peak = tracemalloc.get_traced_memory()[1]
print(json.dumps({"calibrated": k, "traced_peak_b": peak, "wall_s": wall}))
"""


def _child(code: str, *args: object) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True,
                         text=True, timeout=3600)
    if out.returncode:
        raise SystemExit(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _grid(n: int) -> tuple[int, int]:
    """A θi × θs grid of about n fields (θs 50 values, or fewer for small n)."""
    n_ts = min(50, max(2, n // 2))
    return max(2, round(n / n_ts)), n_ts


def main(argv: list[str] | None = None) -> int:
    from sequences.memory import BYTES_PER_CALIBRATED, BYTES_PER_FIELD

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fields", type=int, nargs="+", default=[2000, 10000, 20000])
    how = p.add_mutually_exclusive_group()
    how.add_argument("--run", action="store_true", help="measure whole runs, not the preflight")
    how.add_argument("--dry-run", action="store_true",
                     help="measure `run --dry-run` untraced: peak RSS, wall and CPU seconds")
    p.add_argument("--calibrated", type=int, default=0, metavar="K")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    rows = []
    mode = "run" if a.run else "dry-run" if a.dry_run else "preflight"
    for n in sorted(a.fields):
        with tempfile.TemporaryDirectory() as folder:
            write_grid_sequence(folder, *_grid(n), "mem")
            rows.append(_child(CHILD, *_grid(n), mode, folder))
    if len(rows) >= 2:
        lo, hi = rows[-2], rows[-1]
        span = hi["fields"] - lo["fields"]
        marginal = {"rss_b_per_field": (hi["rss_growth_b"] - lo["rss_growth_b"]) / span}
        if hi["traced_peak_b"] is not None:
            marginal["traced_b_per_field"] = (hi["traced_peak_b"] - lo["traced_peak_b"]) / span
    else:
        marginal = {}
    result: dict[str, Any] = {"mode": mode, "estimate_b_per_field": BYTES_PER_FIELD,
                              "rows": rows, "marginal": marginal}
    if a.calibrated:
        result["neighbour"] = _child(NEIGHBOUR, a.calibrated)
        result["neighbour"]["estimate_b"] = BYTES_PER_CALIBRATED * a.calibrated
    if a.json:
        print(json.dumps(result))
        return 0
    print(f"{mode}: estimate {BYTES_PER_FIELD} B per field")
    for r in rows:
        traced = "" if r["traced_peak_b"] is None else \
            f"traced {r['traced_peak_b'] / r['fields']:7.0f} B/field  "
        print(f"  {r['fields']:7d} fields: {traced}RSS growth "
              f"{r['rss_growth_b'] / r['fields']:7.0f} B/field  peak RSS "
              f"{r['peak_rss_b'] / 1e9:.2f} GB  {r['wall_s']:.1f} s wall  {r['cpu_s']:.1f} s CPU")
    for k, v in marginal.items():
        print(f"  marginal {k}: {v:.0f}")
    if a.calibrated:
        nb = result["neighbour"]
        print(f"neighbour step, {nb['calibrated']} calibrated × 5000 fields: traced peak "
              f"{nb['traced_peak_b'] / 1e6:.0f} MB (calibrated-field term of the estimate "
              f"{nb['estimate_b'] / 1e6:.0f} MB), {nb['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
