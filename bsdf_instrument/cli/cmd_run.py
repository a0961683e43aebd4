"""``bsdf-bench run``: run a sequence file on a bench (by default the twin, configuration 1)."""

from __future__ import annotations

import argparse
import sys

from bsdf_instrument.cli.paths import user_path

NAME = "run"
HELP = "run a sequence file (characterise, calibrate, acquire) and store the results"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", metavar="SEQUENCE", type=user_path,
                   help="sequence file, or a shipped one: demo, full-bsdf, calibrate-only")
    p.add_argument("--bench", metavar="FILE", default=None, type=user_path,
                   help="bench file or shipped bench name (default: the twin, csl-config1)")
    p.add_argument("--out", metavar="DIR", default=None, type=user_path,
                   help="run folder to create (default: runs/<sequence>-<UTC time>)")
    p.add_argument("--seed", type=int, default=None,
                   help="twin seed (default: the bench file's twin.seed, else random; stored "
                        "in the run for resume)")
    p.add_argument("--time-scale", type=float, default=None, metavar="X",
                   help="twin only: really wait X seconds per simulated second "
                        "(default: no waiting)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or log lines")
    p.add_argument("--verbose", action="store_true",
                   help="the console shows the info events too: connections, state changes, "
                        "the source reference (default: warnings and errors only)")
    p.add_argument("--dry-run", action="store_true",
                   help="connect nothing: compute every pose and stage angle of the sequence and "
                        "check them against the bench's limits (exit 1 on a violation)")
    p.add_argument("--json", action="store_true", help="with --dry-run: the report as JSON")
    p.add_argument("--publish", metavar="SPEC", action="append", default=[],
                   help="send the run's bluesky (event-model) documents as points are stored: "
                        "jsonl (RUN_DIR/documents.jsonl), jsonl:PATH or tiled:URI (key in "
                        "TILED_API_KEY); repeatable; needs the bluesky extra "
                        "(docs/facility.md)")


#: exit status of a run left paused for an operator (resume it with `bsdf-bench resume`)
EXIT_PAUSED = 3


def dry_run(args: argparse.Namespace) -> int:
    """The preflight of the whole sequence (:func:`sequences.preflight.run_preflight`, as
    ``run`` and ``sequence check`` make it): text (or JSON), exit 1 on any violation."""
    import json

    from bsdf_instrument.config import load_bench, load_sequence
    from sequences.preflight import run_preflight
    from sequences.runner import bench_file, sequence_file

    seq_path = sequence_file(args.sequence)
    sequence = load_sequence(seq_path, relative_to=seq_path.resolve().parent)  # as run reads it
    bench = load_bench(bench_file(args.bench))
    report = run_preflight(bench, sequence)  # input findings: ConfigurationError, exit 2
    if args.json:
        print(json.dumps({"bench": str(bench.path), "sequence": str(sequence.path),
                          **report.to_dict()}, indent=2))
    else:
        print(f"bench {bench.path}, sequence {sequence.path}")
        print(report.text())
    return 0 if report.ok else 1


def run(args: argparse.Namespace) -> int:
    if args.dry_run:  # before the run's imports (logging, sequencer, store): it needs none
        return dry_run(args)
    from sequences.runner import execute, interrupt_aborts, prepare_new
    from sequences.summary import exit_code, format_summary

    if args.json:
        from drivers.errors import ConfigurationError

        raise ConfigurationError("--json goes with --dry-run (a run prints its summary as text "
                                 "and stores everything in the run folder)", field="--json",
                                 hint="add --dry-run for the JSON preflight report")
    stream = None if args.quiet else sys.stderr
    sinks: list[object] = []
    if args.publish:  # refused (bad spec, no extra, no server) before the run folder exists
        from bsdf_instrument.facility.publish import open_sinks

        sinks = list(open_sinks(args.publish))
    prepared = prepare_new(args.sequence, args.bench, args.out, args.seed,
                           time_scale=args.time_scale, progress_stream=stream)
    publisher = None
    if sinks:
        from bsdf_instrument.facility.publish import attach

        publisher = attach(prepared, sinks)  # type: ignore[arg-type]
    try:
        with interrupt_aborts(prepared.sequencer):
            outcome = execute(prepared, console=stream, verbose=args.verbose)
    finally:
        if publisher is not None:
            publisher.close()
    print(format_summary(outcome))
    return EXIT_PAUSED if outcome.state == "paused" else exit_code(outcome)
