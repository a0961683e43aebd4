"""Time of the preflight of an N-field run, and of its safety checks (issue 15: 100k fields ≤ 5 s).

For each N, a fresh process loads an N-field acquire grid on the shipped ``csl-config1`` twin
(as ``bench_memory.py`` does), imports everything first, then runs ``sequences.preflight`` once
untraced and prints its wall and CPU seconds (``time.process_time``: the figure to read on a
loaded machine) and the CPU seconds of its parts: the keep-out sweeps, the joint-space checks
(the IK of every path sample, the unwinding moves' sweeps), the visiting order, and the rest
(planning, the per-pose checks, the report). ``--tree PATH`` runs the same in another checkout
(``PYTHONPATH=PATH``) in the same run, for an A/B.

    python tests/benchmarks/bench_preflight.py [--fields 10000 100000] [--tree /work/main]
        [--repeats 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from grid_sequence import write_grid_sequence

CHILD = r"""
import json, sys, time
from pathlib import Path
n_ti, n_ts, folder = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
seq = folder / "seq.yaml"  # written by the parent (grid_sequence.py)
import bsdf_instrument.limits as limits
import sequences.preflight as pre
import sequences.runner  # noqa: F401  (imports the preflight would pull in, not timed)
from bsdf_instrument.config import load_bench, load_sequence
from sim.resources import packaged_bench
bench, sequence = load_bench(packaged_bench("csl-config1")), load_sequence(seq)
parts = {"keep_out": 0.0, "joint_checks": 0.0, "ordering": 0.0}

def timed(module, name, part):
    fn = getattr(module, name)
    def wrapper(*a, **k):
        t = time.process_time()
        try:
            return fn(*a, **k)
        finally:
            parts[part] += time.process_time() - t
    setattr(module, name, wrapper)

timed(limits, "_keep_out_clearance", "keep_out")
timed(limits, "joint_checks", "joint_checks")
timed(limits, "joint_move_sweeps", "joint_checks")
timed(pre, "_in_visiting_order", "ordering")
t, cpu = time.perf_counter(), time.process_time()
report = pre.preflight(bench, sequence)
wall, cpu = time.perf_counter() - t, time.process_time() - cpu
parts["rest"] = cpu - sum(parts.values())
print(json.dumps({"fields": n_ti * n_ts, "wall_s": wall, "cpu_s": cpu,
                  "parts_cpu_s": parts, "ok": report.ok,
                  "violations": len(report.violations),
                  "min_clearance_m": report.min_clearance_m}))
"""


def _grid(n: int) -> tuple[int, int]:
    side = max(2, round(math.sqrt(n)))
    return side, max(2, round(n / side))


def run(n: int, tree: str | None) -> dict[str, Any]:
    n_ti, n_ts = _grid(n)
    env = dict(os.environ)
    cwd = tree or str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = cwd
    with tempfile.TemporaryDirectory() as folder:
        write_grid_sequence(folder, n_ti, n_ts, "pre")
        out = subprocess.run([sys.executable, "-c", CHILD, str(n_ti), str(n_ts), folder],
                             capture_output=True, text=True, check=True, cwd=cwd, env=env)
    rec: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    rec["tree"] = cwd
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--tree", help="another checkout to time in the same run (A/B)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    trees = [None] + ([args.tree] if args.tree else [])
    for n in args.fields:
        for _ in range(args.repeats):
            for tree in trees:
                rec = run(n, tree)
                if args.json:
                    print(json.dumps(rec))
                    continue
                p = rec["parts_cpu_s"]
                print(f"{rec['fields']:>8} fields  {rec['tree']}: wall {rec['wall_s']:.2f} s, "
                      f"cpu {rec['cpu_s']:.2f} s (keep-out {p['keep_out']:.2f}, joint checks "
                      f"{p['joint_checks']:.2f}, ordering {p['ordering']:.2f}, rest "
                      f"{p['rest']:.2f}); ok {rec['ok']}, {rec['violations']} violation(s), "
                      f"min clearance {rec['min_clearance_m']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
