"""``bsdf-bench sequence``: the sequencer's state diagram, the file schema, and file checks."""

from __future__ import annotations

import argparse

from bsdf_instrument.cli.paths import user_path

NAME = "sequence"
HELP = "print the sequencer state diagram (mermaid) or the file schema; check a sequence file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", metavar="WHAT", required=True,
                           parser_class=type(p))
    sub.add_parser("diagram", help="the state machine as a mermaid stateDiagram")
    sub.add_parser("schema", help="every field of bench and sequence files")
    check = sub.add_parser("check", help="the preflight of `run` (files, instruments, drivers, "
                                         "limits; nothing connected) and the phases")
    check.add_argument("sequence", metavar="SEQUENCE", type=user_path)
    check.add_argument("--bench", metavar="FILE", default=None, type=user_path)


def run(args: argparse.Namespace) -> int:
    if args.what == "diagram":
        from sequences.machine import mermaid_diagram

        print(mermaid_diagram(), end="")
        return 0
    if args.what == "schema":
        from bsdf_instrument.config import schema_text

        print(schema_text(), end="")
        return 0
    from bsdf_instrument.config import load_bench, load_sequence
    from sequences.preflight import excluded_text, refuse_violations, run_preflight
    from sequences.runner import bench_file, sequence_file

    seq_path = sequence_file(args.sequence)
    sequence = load_sequence(seq_path, relative_to=seq_path.resolve().parent)  # as run reads it
    bench = load_bench(bench_file(args.bench))
    # the preflight of `run` and `run --dry-run`: input findings exit 2, limit violations 1
    refuse_violations(run_preflight(bench, sequence))
    print(f"sequence {sequence.name!r} on bench {bench.name!r}: ok")
    for spec in sequence.phases:
        n = "" if spec.fields is None else f", {len(spec.fields)} fields"
        excluded = excluded_text(spec)
        print(f"  {getattr(spec, 'label', spec.kind)}{n}"
              + ("" if excluded is None else f" ({excluded})"))
    return 0
