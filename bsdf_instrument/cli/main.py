"""``bsdf-bench``: the command-line entry point.

Subcommands live in ``bsdf_instrument/cli/cmd_*.py``; each module defines ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``. They are discovered here, so adding a command
touches no other file. Command modules import their heavy dependencies inside ``run``.

Errors: a bad option or a :class:`~drivers.errors.ConfigurationError` exits 2 with one line on
stderr; so does an ``OSError`` that means a path the user gave is wrong (too long a name, a folder
where a file belongs: :mod:`bsdf_instrument.cli.paths`), naming the path; any other
:class:`~drivers.errors.BenchError` exits 1 with one line; ``--debug`` shows the traceback.
Ctrl-C exits 130. A reader that closes stdout early (``| head``) ends the command quietly with
status 1 (the Python documentation's recipe: stdout to devnull, no traceback).
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from bsdf_instrument import __version__


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (no usage dump) and exits 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _commands() -> dict[str, ModuleType]:
    import bsdf_instrument.cli as pkg

    found: dict[str, ModuleType] = {}
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("cmd_"):
            mod = importlib.import_module(f"bsdf_instrument.cli.{info.name}")
            found[mod.NAME] = mod
    rank = {name: i for i, name in enumerate(ORDER)}
    return dict(sorted(found.items(), key=lambda kv: (rank.get(kv[0], len(ORDER)), kv[0])))


#: ``--help`` lists the commands in the order of work: check the files, run, resume, look at the
#: results; then the instrument tools and the twin's studies (a command not named here: last)
ORDER = ("sequence", "run", "resume", "report", "export", "instruments", "emulate", "validate",
         "budget", "soak")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="bsdf-bench",
        description="Control a robot-arm BSDF test bench, its simulators and its twin.",
    )
    parser.add_argument("--version", action="version", version=f"bsdf-bench {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name, mod in _commands().items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


_PATH_HINTS = {
    errno.ENAMETOOLONG: "shorten the path",
    errno.EISDIR: "a folder is where a file belongs: remove or rename it",
    errno.ENOTDIR: "a file is where a folder belongs: check the path",
}


def main(argv: Sequence[str] | None = None) -> int:
    from drivers.errors import BenchError, ConfigurationError

    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    if not getattr(args, "_run", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        rc = int(args._run(args) or 0)
        sys.stdout.flush()  # here, so a reader that left (`| head`) is seen here, not at exit
        return rc
    except BrokenPipeError:
        if not _stdout_closed():
            raise  # another pipe or socket: not ours to hide
        return _stdout_gone()
    except ConfigurationError as exc:
        if args.debug:
            raise
        print(f"bsdf-bench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BenchError as exc:
        if args.debug:
            raise
        print(f"bsdf-bench {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        from bsdf_instrument.cli.paths import on_user_path, user_paths

        name = on_user_path(exc, user_paths(vars(args).values()))
        if name is None or args.debug:
            raise
        print(f"bsdf-bench {args.command}: error: {name}: {exc.strerror or exc} "
              f"({_PATH_HINTS.get(exc.errno or 0, 'check the path')})", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bsdf-bench {args.command}: interrupted", file=sys.stderr)
        return 130


def _stdout_closed() -> bool:
    """Whether stdout's reader has gone (poll reports an error on it); True when the platform
    cannot say."""
    try:
        import select

        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError, ImportError):
        return True


def _stdout_gone() -> int:
    """The reader of stdout closed it (``bsdf-bench … | head``): exit quietly, status 1. As the
    Python documentation advises (signal module, "Note on SIGPIPE"), stdout is pointed at
    devnull first, so the interpreter's final flush of what is left cannot fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
