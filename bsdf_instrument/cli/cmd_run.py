"""``bsdf-bench run``: run a sequence file on a bench (by default the twin, configuration 1)."""

from __future__ import annotations

import argparse
import sys

NAME = "run"
HELP = "run a sequence file (characterise, calibrate, acquire) and store the results"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQUENCE",
                   help="sequence file, or a shipped one: demo, full-bsdf, calibrate-only")
    p.add_argument("--bench", metavar="FILE", default=None,
                   help="bench file or shipped bench name (default: the twin, csl-config1)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="run folder to create (default: runs/<sequence>-<UTC time>)")
    p.add_argument("--seed", type=int, default=None,
                   help="twin seed (default: random; stored in the run for resume)")
    p.add_argument("--time-scale", type=float, default=None, metavar="X",
                   help="twin only: really wait X seconds per simulated second "
                        "(default: no waiting)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or log lines")


def run(args: argparse.Namespace) -> int:
    from sequences.runner import execute, interrupt_aborts, prepare_new
    from sequences.summary import exit_code, format_summary

    stream = None if args.quiet else sys.stderr
    prepared = prepare_new(args.sequence, args.bench, args.out, args.seed,
                           time_scale=args.time_scale, progress_stream=stream)
    with interrupt_aborts(prepared.sequencer):
        outcome = execute(prepared, console=stream)
    print(format_summary(outcome))
    return exit_code(outcome)
