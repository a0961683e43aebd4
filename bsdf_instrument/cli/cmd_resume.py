"""``bsdf-bench resume``: finish an interrupted run (killed, aborted or faulted) in its folder."""

from __future__ import annotations

import argparse
import sys

from bsdf_instrument.cli.paths import user_path

NAME = "resume"
HELP = "continue an interrupted run: skip what is stored, measure what is missing"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", type=user_path,
                   help="the run folder `bsdf-bench run` created")
    p.add_argument("--time-scale", type=float, default=None, metavar="X",
                   help="twin only: really wait X seconds per simulated second")
    p.add_argument("--quiet", action="store_true", help="no progress bars or log lines")
    p.add_argument("--verbose", action="store_true",
                   help="the console shows the info events too: connections, state changes, "
                        "the source reference (default: warnings and errors only)")
    p.add_argument("--wal-merged", action="store_true",
                   help="the killed run's run.sqlite-wal was merged into run.sqlite by an SQLite "
                        "tool: accept it once it is intact and holds the last point log.jsonl "
                        "records (a copy that lost its WAL is still refused)")


def run(args: argparse.Namespace) -> int:
    from sequences.runner import execute, interrupt_aborts, prepare_resume
    from sequences.summary import exit_code, format_summary

    stream = None if args.quiet else sys.stderr
    prepared = prepare_resume(args.run_dir, time_scale=args.time_scale, progress_stream=stream,
                              wal_merged=args.wal_merged)
    with interrupt_aborts(prepared.sequencer):
        outcome = execute(prepared, console=stream, verbose=args.verbose)
    print(format_summary(outcome))
    from bsdf_instrument.cli.cmd_run import EXIT_PAUSED

    return EXIT_PAUSED if outcome.state == "paused" else exit_code(outcome)
