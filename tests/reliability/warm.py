"""A warm Python for the kill tests' child processes.

A child started with ``python -c`` spends ~2 s (more on a loaded machine) importing numpy, scipy
and the project before it does anything; the kill tests start dozens of them. :class:`Warm`
starts one interpreter that imports the project once and then *forks* a child per request: each
child is still a separate process with its own file descriptors, run as ``__main__`` with its
own ``sys.argv``, working directory, stdout/stderr files and normal interpreter exit (atexit,
flushes), so a SIGKILL kills it exactly as it kills a child started from scratch. Only the
imports are shared; the server runs nothing of the project itself. POSIX only (``os.fork``).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

#: what a run, a resume and a run-folder creation import (the server imports them once)
RUN_MODULES = ("numpy", "scipy.optimize", "scipy.spatial", "scipy.interpolate", "yaml",
               "structlog", "transitions", "bsdf_instrument.config", "bsdf_instrument.store",
               "bsdf_instrument.cli.main", "bsdf_instrument.compensation",
               "bsdf_instrument.dryrun", "bsdf_instrument.ordering", "bsdf_instrument.alignment",
               "sequences.runner", "sequences.preflight", "sequences.soak", "sim.twin",
               "sim.resources", "drivers.registry")

_SERVER = r"""
import json, os, sys

for name in json.loads(sys.argv[1]):
    __import__(name)


def serve():
    for line in sys.stdin:
        req = json.loads(line)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            return req
        sys.stdout.write(json.dumps({"pid": pid}) + "\n")
        sys.stdout.flush()
        _, status = os.waitpid(pid, 0)
        sys.stdout.write(json.dumps({"rc": os.waitstatus_to_exitcode(status)}) + "\n")
        sys.stdout.flush()
    raise SystemExit(0)


req = serve()
# the child: its own stdin/stdout/stderr, cwd and argv, then the code as __main__
null = os.open(os.devnull, os.O_RDONLY)
out = os.open(req["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
err = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
for fd, target in ((null, 0), (out, 1), (err, 2)):
    os.dup2(fd, target)
    os.close(fd)
sys.stdin = open(0, closefd=False)
os.chdir(req["cwd"])
sys.argv = req["argv"]
exec(compile(sys.argv.pop(0), "<warm child>", "exec"), {"__name__": "__main__"})
"""


#: ``bsdf-bench ARGS`` as ``python -m bsdf_instrument.cli.main ARGS`` runs it
CLI = "import sys; from bsdf_instrument.cli.main import main; raise SystemExit(main(sys.argv[1:]))"
_SOAK_CHILD = ("import sys; from sequences.soak import child_main; "
               "raise SystemExit(child_main(sys.argv[1:]))")


@dataclass(frozen=True)
class Done:
    """A child's exit status (−9 when SIGKILLed) and what it wrote."""

    returncode: int
    stdout: str
    stderr: str


class Child:
    """A running child of a :class:`Warm` server."""

    def __init__(self, server: Warm, pid: int, out: Path, err: Path) -> None:
        self._server, self.pid, self._out, self._err = server, pid, out, err

    def alive(self) -> bool:
        """Whether the child still runs (the server reaps it as soon as it ends)."""
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        return True

    def wait(self) -> Done:
        rc = self._server._reply("rc")
        self._server._busy = None
        return Done(rc, self._out.read_text(errors="replace"),
                    self._err.read_text(errors="replace"))


class Warm:
    """One warm interpreter forking the tests' children, one child at a time (a child a test
    left running is killed when the next one starts)."""

    def __init__(self, workdir: Path, cwd: Path, env: dict[str, str],
                 modules: tuple[str, ...] = RUN_MODULES) -> None:
        self._dir, self._cwd, self._n = workdir, cwd, 0
        self._busy: int | None = None  # the pid of the child not yet waited for
        self._proc = subprocess.Popen([sys.executable, "-c", _SERVER, json.dumps(modules)],
                                      cwd=cwd, env=env, stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True)

    def _reply(self, key: str) -> int:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the warm server ended ({self._proc.wait()})")
        return int(json.loads(line)[key])

    def start(self, code: str, *argv: str) -> Child:
        """Fork a child that runs ``code`` as ``python -c code argv...`` would."""
        if self._busy is not None:  # a test ended without waiting for its child: end it
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._busy, signal.SIGKILL)
            self._reply("rc")
            self._busy = None
        assert self._proc.stdin is not None
        self._n += 1
        out, err = self._dir / f"child-{self._n}.out", self._dir / f"child-{self._n}.err"
        req = {"argv": [code, "-c", *argv], "cwd": str(self._cwd), "stdout": str(out),
               "stderr": str(err)}
        self._proc.stdin.write(json.dumps(req) + "\n")
        self._proc.stdin.flush()
        pid = self._reply("pid")
        self._busy = pid
        return Child(self, pid, out, err)

    def run(self, code: str, *argv: str) -> Done:
        """Run ``code`` in a child to its end (or its death)."""
        return self.start(code, *argv).wait()

    def cli(self, *args: object) -> Done:
        """``bsdf-bench ARGS`` (``python -m bsdf_instrument.cli.main``) in a child."""
        return self.run(CLI, *map(str, args))

    def soak_child(self, args: list[str]) -> tuple[int, str]:
        """A :data:`sequences.soak.Launch`: ``python -m sequences.soak child ARGS``, forked."""
        done = self.run(_SOAK_CHILD, *args)
        return done.returncode, done.stderr

    def close(self) -> None:
        if self._proc.stdin is not None:
            self._proc.stdin.close()
        self._proc.wait(timeout=60)
        if self._proc.stdout is not None:
            self._proc.stdout.close()


def child_env(repo: Path) -> dict[str, str]:
    """The environment of the children: the repository first on the path."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(repo), *filter(None, [os.environ.get("PYTHONPATH")])])}
