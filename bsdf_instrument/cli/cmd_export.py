"""``bsdf-bench export``: a run's points as CSV, a Zemax tabular ``.bsdf``, ABg fits or LBNL
BSDF XML, or the whole run as bluesky documents (JSON lines, or into a Tiled server: the
bluesky extra, docs/facility.md); each file export says on stderr (and in
``<file>.meta.json``) which share of its nodes and TIS is measured, interpolated or
extrapolated, and ``--max-extrapolated`` refuses beyond a share."""

from __future__ import annotations

import argparse
import errno
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from bsdf_instrument.exports import Written
    from bsdf_instrument.store import RunStore
    from drivers.errors import ConfigurationError

from bsdf_instrument.cli.paths import user_path
from bsdf_instrument.export_formats import FORMATS, RUN_FORMATS

NAME = "export"
HELP = ("export a run's measured points as CSV, Zemax .bsdf, ABg fits or LBNL XML (several "
        "runs of a sample: merged), or the whole run as bluesky documents or into Tiled")
SUFFIX = {"csv": "csv", "zemax": "bsdf", "abg": "abg.json", "lbnl-xml": "xml",
          "bluesky-jsonl": "jsonl"}


def _share(text: str) -> float:
    """``--max-extrapolated``: a share in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a share between 0 and 1, got {text}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", type=user_path, nargs="+",
                   help="the run folder; several folders (runs of one sample on one bench) "
                        "merge every acquire phase of each into one file, which --output "
                        "names (CSV: a leading run column)")
    p.add_argument("--format", choices=FORMATS, default="csv",
                   help="csv: one row per point (docs/files.md, CSV); zemax: a Zemax tabular "
                        ".bsdf on the specular grid; abg: ABg fits per incidence (JSON and "
                        "the tools' files); lbnl-xml: LBNL BSDF XML tensor tree (needs the "
                        "optics extra, pyradiance) (docs/exports.md); bluesky-jsonl: the "
                        "whole run as event-model documents, one [name, doc] per line; tiled: "
                        "those documents written to the Tiled server --output URI (key in "
                        "TILED_API_KEY) (both: the bluesky extra, docs/facility.md) "
                        "(default: %(default)s)")
    p.add_argument("--output", metavar="FILE", default=None, type=user_path,
                   help="file to write (default: RUN_DIR/exports/<phase>.csv|.bsdf|"
                        ".abg.json|.xml, RUN_DIR/exports/bluesky.jsonl); --format tiled: the "
                        "server's URI")
    p.add_argument("--fill", choices=("zero", "nearest"), default="zero",
                   help="what a zemax grid node outside the measured directions gets: zero "
                        "(no scatter claimed there) or the nearest measured direction's value "
                        "(default: %(default)s)")
    p.add_argument("--max-extrapolated", metavar="F", type=_share, default=None,
                   help="refuse the export (exit 2, nothing written) when more than this share "
                        "(0-1) of its nodes, or of one incidence's TIS, is extrapolated")
    p.add_argument("--phase", default="acquire",
                   help="which acquisition: acquire, acquire-2, ... for a sequence's first, "
                        "second, ... acquire phase, or all: every acquire phase merged (the "
                        "phase column tells them apart; the same field in two phases gives "
                        "two rows) (default: %(default)s)")


_READ_ONLY = (errno.EROFS, errno.EACCES, errno.EPERM)


def cannot_write(what: str, exc: OSError, output: str | None, option: str) -> ConfigurationError:
    """The one-line error of an export or report that could not write ``exc.filename``: on
    read-only media (or without permission) it says so and names the option to write
    elsewhere."""
    from drivers.errors import ConfigurationError

    target = exc.filename or output
    read_only = exc.errno in _READ_ONLY
    where = "the run folder" if output is None else "that folder"
    reason = f"{exc.strerror or exc}" + (f" ({where} is read-only for this process)"
                                          if read_only else "")
    hint = (f"give {option} on writable storage" if read_only else
            f"give {option} with a path you can write to (not a folder)")
    return ConfigurationError(f"cannot write {what}: {reason}", file=str(target),
                              field="--output", value=output, hint=hint)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bsdf_instrument.exports import ALL_PHASES, acquire_phases
    from bsdf_instrument.store import RunStore
    from drivers.errors import ConfigurationError

    if len(args.run_dir) > 1:
        return _run_merged(args)
    run_dir = args.run_dir[0]
    if args.format in RUN_FORMATS:
        return _run_documents(args)
    store = RunStore.open(Path(run_dir), read_only=True)
    try:
        phases = acquire_phases(store)
        empty = not phases if args.phase == ALL_PHASES else not store.points(args.phase)
        if empty:
            stored = sorted({p.phase for p in store.points(None)})
            raise ConfigurationError(
                f"no points stored for phase {args.phase!r}", file=str(run_dir),
                field="--phase", value=args.phase,
                hint=f"this run has points of {', '.join(stored)}: give --phase {stored[0]}"
                if stored else "this run has no points yet: resume it, or run the sequence")
        try:
            written = _export_one(store, args)
        except ValueError as exc:
            raise ConfigurationError(f"cannot export as {args.format}: {exc}",
                                     file=str(run_dir), field="--format",
                                     value=args.format) from exc
        except OSError as exc:
            raise cannot_write("the export", exc, args.output, "--output FILE") from None
    finally:
        store.close()
    _say(written)
    return 0


def _run_documents(args: argparse.Namespace) -> int:
    """``bluesky-jsonl`` / ``tiled``: the run's event-model documents (every phase), validated
    against event-model's schemas, into a file or a Tiled server."""
    import sys
    from pathlib import Path

    from bsdf_instrument.facility import documents as bdocs
    from bsdf_instrument.store import RunStore
    from drivers.errors import ConfigurationError

    run_dir = args.run_dir[0]
    if args.format == "tiled" and not args.output:
        raise ConfigurationError("--format tiled writes to a Tiled server: give its URI",
                                 field="--output", hint="e.g. --output http://tiled.lab:8000 "
                                 "(the API key in TILED_API_KEY)")
    with RunStore.open(Path(run_dir), read_only=True) as store:
        docs = bdocs.run_documents(store)
        bdocs.validate(docs)
        if args.format == "tiled":
            from bsdf_instrument.facility.publish import open_sink

            sink = open_sink(f"tiled:{args.output}")
            sink.batch_size = 10_000  # type: ignore[attr-defined]  # a past run: batched
            for name, doc in docs:
                sink(name, doc)
            sink.flush()  # type: ignore[attr-defined]
            print(f"{args.output} {docs[0][1]['uid']}")
        else:
            from bsdf_instrument import exports

            try:
                written = exports.write_with_metadata(
                    *exports.output_path(store, args.output, "bluesky.jsonl"),
                    bdocs.to_jsonl(docs).encode("utf-8"), "bluesky-jsonl",
                    exports.csv_provenance(len(store.points(None))), None,
                    {"run": store.run_id, "start_uid": docs[0][1]["uid"]})
            except OSError as exc:
                raise cannot_write("the export", exc, args.output, "--output FILE") from None
            print(written.path)
            print(f"metadata: {written.metadata}", file=sys.stderr)
    counts: dict[str, int] = {}
    for name, _ in docs:
        counts[name] = counts.get(name, 0) + 1
    print("documents: " + ", ".join(f"{n} {k}" for k, n in counts.items())
          + ("" if docs[-1][0] == "stop" else
             f" (no stop: the run is {store.status}; resume it, then export)"), file=sys.stderr)
    return 0


def _export_one(store: RunStore, args: argparse.Namespace) -> Written:
    """One run's export in the format asked for."""
    from bsdf_instrument import exports

    if args.format == "csv":
        return exports.write_csv(store, args.output, phase=args.phase)
    if args.format == "zemax":
        return exports.write_zemax_export(store, args.output, phase=args.phase, fill=args.fill,
                                          max_extrapolated=args.max_extrapolated)
    if args.format == "abg":
        from bsdf_instrument.abg import write_abg_export

        return write_abg_export(store, args.output, phase=args.phase,
                                max_extrapolated=args.max_extrapolated)
    from bsdf_instrument.lbnl_xml import write_lbnl_export

    return write_lbnl_export(store, args.output, phase=args.phase,
                             max_extrapolated=args.max_extrapolated)


def _say(written: Written) -> None:
    """The path on stdout (scripts read it), where its numbers come from on stderr."""
    import sys

    print(written.path)
    for other in written.others:
        print(other)
    for line in written.provenance.lines():
        print(line, file=sys.stderr)
    print(f"metadata: {written.metadata}", file=sys.stderr)


def _run_merged(args: argparse.Namespace) -> int:
    """Several runs: every acquire phase of each, merged (same sample, same bench)."""
    from contextlib import ExitStack
    from pathlib import Path

    from bsdf_instrument.exports import ALL_PHASES, write_merged_csv, write_merged_zemax
    from bsdf_instrument.store import RunStore
    from drivers.errors import ConfigurationError

    if args.phase not in ("acquire", ALL_PHASES):
        raise ConfigurationError("several runs merge every acquire phase of each; --phase "
                                 "picks one phase of one run", field="--phase", value=args.phase,
                                 hint="drop --phase, or export one run")
    if args.output is None:
        raise ConfigurationError("a merge of several runs belongs to none of them: give "
                                 "--output FILE", field="--output",
                                 value=" ".join(map(str, args.run_dir)),
                                 hint=f"e.g. --output merged.{SUFFIX[args.format]}")
    if args.format not in ("csv", "zemax"):
        raise ConfigurationError("several runs merge as csv or zemax only", field="--format",
                                 value=args.format, hint="export one run at a time")
    with ExitStack() as stack:
        stores = [stack.enter_context(RunStore.open(Path(d), read_only=True))
                  for d in args.run_dir]
        for d, store in zip(args.run_dir, stores, strict=True):
            if not store.points(None):
                raise ConfigurationError("this run has no points to merge", file=str(d),
                                         field="RUN_DIR", value=str(d),
                                         hint="resume it, or leave it out")
        try:
            if args.format == "csv":
                written = write_merged_csv(stores, args.output)
            else:
                written = write_merged_zemax(stores, args.output, fill=args.fill,
                                             max_extrapolated=args.max_extrapolated)
        except ValueError as exc:
            raise ConfigurationError(f"cannot export as {args.format}: {exc}",
                                     field="--format", value=args.format) from exc
        except OSError as exc:
            raise cannot_write("the export", exc, args.output, "--output FILE") from None
    _say(written)
    return 0
