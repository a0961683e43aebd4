"""Every fenced command in README.md and ``bsdf_instrument/docs/*.md`` runs as written (issue 14).

Which fences are commands: a fence whose info string is ``sh``, ``bash``, ``shell`` or ``console``.
In ``sh``/``bash``/``shell`` blocks every line is a command (a trailing ``\\`` continues it, a
``#`` starts a comment, blank and comment-only lines are ignored); in ``console`` blocks only the
lines that start with ``$ `` are, the rest is their output. Output samples, usage synopses
(``[--fields N]``) and file trees belong in plain ````` ``` ````` fences, which are not run.

How a block runs: its commands in order, in one fresh temporary folder that holds a copy of what
the checkout gives a reader (``sequences/*.yaml``, ``tests/benchmarks/*.py``), with the exit
status 0 expected unless annotated. ``bsdf-bench ARGS`` runs in this process (``main(ARGS)``, the
entry point's own function); ``python ARGS`` runs the current interpreter; a command ending in
`` &`` starts in the background (``python -m bsdf_instrument.cli.main``) and the next command
starts once it has printed its first line on stdout (a server says it is listening); ``kill %N``
stops the N-th background command with SIGTERM and expects it to exit 0. Background commands
still running when the block ends are stopped. Any other program fails the test: teach the
runner, or mark the block.

Annotations, HTML comments on the lines directly above the fence (invisible when rendered, visible
in the source), each with its reason in parentheses; ``on "TEXT"`` names the one command of the
block containing TEXT (a marker whose TEXT matches no command, or several, fails)::

    <!-- docs-test: skip (why it cannot run in a test) -->            the block, or `on "TEXT"`
    <!-- docs-test: soak (how long it takes) -->                      only under `-m soak`
    <!-- docs-test: exit 2 on "TEXT" (why) -->                        another exit status
    <!-- docs-test: ctrl-c on "TEXT" (why) -->       a server: SIGINT once it printed a line
    <!-- docs-test: given my-bench.yaml = sim/benches/csl-config1.yaml -->  a file the text
                                                     tells the reader to make, copied in first

A trailing comment on a command that says ``exit N`` as a clause of its own (``# exit 4``,
``# identify them; exit 4: not ready yet``) is the same as ``exit N`` for it. The default suite
runs every block's commands except the ``soak`` ones; the ``soak`` variant (``.ci/run``) runs the
whole block in order, so a soak command's successors see what it made. A new block without a
marker runs.
"""

from __future__ import annotations

import os
import queue
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "bsdf_instrument" / "docs").glob("*.md"))]
COMMAND_FENCES = {"sh", "bash", "shell", "console"}
#: what a checkout gives the reader of the docs (paths they name relative to it)
CHECKOUT = ("sequences/*.yaml", "tests/benchmarks/*.py")
VERBS = {"skip", "soak", "exit", "ctrl-c", "given"}
READY_TIMEOUT_S = 300.0  # a background server's first line (the twin is built first)
_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([^`\s]*)")
_MARKER = re.compile(r"^\s*<!--\s*docs-test:\s*(.*?)\s*-->\s*$")


class DocError(ValueError):
    """A malformed block or annotation: names the file and line."""


@dataclass(frozen=True)
class Command:
    line: int  # 1-based, in the doc
    text: str  # as written, without the trailing comment
    argv: tuple[str, ...]
    background: bool
    exit_code: int = 0
    skip: str | None = None  # the reason
    soak: str | None = None
    ctrl_c: bool = False


@dataclass(frozen=True)
class Block:
    doc: str  # relative to the repository root
    line: int  # of the opening fence
    commands: tuple[Command, ...]
    skip: str | None = None
    soak: str | None = None
    given: tuple[tuple[str, str], ...] = ()

    @property
    def id(self) -> str:
        return f"{self.doc}:{self.line}"

    @property
    def has_soak(self) -> bool:
        return self.soak is not None or any(c.soak is not None for c in self.commands)


@dataclass
class _Marker:
    line: int
    verb: str
    arg: str
    on: str | None
    reason: str | None
    used: bool = field(default=False)


def _split_comment(line: str) -> tuple[str, str]:
    """``(code, comment)``: the first ``#`` outside quotes that starts a word begins the comment."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip(), line[i + 1:].strip()
    return line.rstrip(), ""


def _parse_marker(doc: str, lineno: int, body: str) -> _Marker:
    where = f"{doc}:{lineno}"
    reason = None
    m = re.search(r"\((.*)\)\s*$", body)
    if m:
        reason, body = m.group(1).strip(), body[: m.start()].strip()
    on = None
    m = re.search(r'\bon\s+"([^"]+)"', body)
    if m:
        on, body = m.group(1), (body[: m.start()] + body[m.end():]).strip()
    verb, _, arg = body.partition(" ")
    if verb not in VERBS:
        raise DocError(f"{where}: unknown docs-test annotation {verb!r} (one of "
                       f"{', '.join(sorted(VERBS))})")
    if verb in {"skip", "soak", "exit", "ctrl-c"} and not reason:
        raise DocError(f"{where}: docs-test {verb} needs its reason in parentheses")
    if verb == "exit" and not re.fullmatch(r"\d+", arg.strip()):
        raise DocError(f"{where}: docs-test exit needs a status, got {arg!r}")
    if verb == "given" and not re.fullmatch(r"\S+\s*=\s*\S+", arg.strip()):
        raise DocError(f"{where}: docs-test given needs `FILE = SOURCE`, got {arg!r}")
    return _Marker(lineno, verb, arg.strip(), on, reason)


def _commands(doc: str, lang: str, body: list[tuple[int, str]]) -> list[Command]:
    out: list[Command] = []
    pending: list[str] = []
    start = 0
    for lineno, raw in body:
        if lang == "console":
            if raw.startswith("$ "):
                raw = raw[2:]
            elif not pending:
                continue  # output
        if not pending:
            start = lineno
        if raw.rstrip().endswith("\\"):
            pending.append(raw.rstrip()[:-1])
            continue
        code, comment = _split_comment(" ".join([*pending, raw]))
        pending = []
        if not code.strip():
            continue
        try:
            argv = shlex.split(code)
        except ValueError as exc:
            raise DocError(f"{doc}:{start}: cannot split {code!r}: {exc}") from None
        background = argv[-1] == "&"
        m = re.search(r"(?:^|[;:,(]\s*)exit (\d+)\b", comment)
        out.append(Command(start, code.strip(), tuple(argv[:-1] if background else argv),
                           background, int(m.group(1)) if m else 0))
    return out


def _apply(doc: str, markers: list[_Marker], commands: list[Command]) -> dict[str, object]:
    """Apply the annotations to the commands; the block-level ones are returned."""
    block: dict[str, object] = {"given": []}
    for mk in markers:
        if mk.verb == "given":
            dest, _, src = (s.strip() for s in mk.arg.partition("="))
            if not (ROOT / src).is_file():
                raise DocError(f"{doc}:{mk.line}: docs-test given: no file {src!r}")
            block["given"].append((dest, src))  # type: ignore[attr-defined]
            continue
        if mk.on is None:
            targets = range(len(commands))
            if mk.verb in {"skip", "soak"}:
                block[mk.verb] = mk.reason
                continue
        else:
            targets = [i for i, c in enumerate(commands) if mk.on in c.text]
            if len(targets) != 1:
                raise DocError(f'{doc}:{mk.line}: docs-test on "{mk.on}" matches '
                               f"{len(targets)} commands of the block below, not one")
        for i in targets:
            change = {"skip": {"skip": mk.reason}, "soak": {"soak": mk.reason},
                      "exit": {"exit_code": int(mk.arg or 0)}, "ctrl-c": {"ctrl_c": True}}
            commands[i] = replace(commands[i], **change[mk.verb])  # type: ignore[arg-type]
    return block


def parse_doc(doc: str, text: str) -> list[Block]:
    """The command blocks of one Markdown text, annotations applied (:class:`DocError` on a
    malformed one or on an annotation that belongs to no command block)."""
    lines = text.splitlines()
    blocks: list[Block] = []
    markers: list[_Marker] = []  # annotations seen since the last non-blank, non-marker line
    i = 0
    while i < len(lines):
        m = _MARKER.match(lines[i])
        if m:
            markers.append(_parse_marker(doc, i + 1, m.group(1)))
            i += 1
            continue
        if re.search(r"(?<!`)<!--\s*docs-test:", lines[i]):  # not one quoted as `code`
            raise DocError(f"{doc}:{i + 1}: a docs-test annotation is one HTML comment on "
                           "its own line: <!-- docs-test: VERB ... (reason) -->")
        fence = _FENCE.match(lines[i])
        if not fence:
            if lines[i].strip() and markers:
                raise DocError(f"{doc}:{markers[0].line}: docs-test annotation not directly "
                               "above a command fence")
            i += 1
            continue
        mark, lang = fence.group(1), fence.group(2).lower()
        start, body = i + 1, []
        i += 1
        while i < len(lines) and not (lines[i].strip().startswith(mark[0] * len(mark))
                                      and not lines[i].strip().strip(mark[0])):
            body.append((i + 1, lines[i]))
            i += 1
        i += 1
        if lang not in COMMAND_FENCES:
            if markers:
                raise DocError(f"{doc}:{markers[0].line}: docs-test annotation above a "
                               f"```{lang} fence, which is not run")
            continue
        commands = _commands(doc, lang, body)
        extra = _apply(doc, markers, commands)
        blocks.append(Block(doc, start, tuple(commands), skip=extra.get("skip"),  # type: ignore[arg-type]
                            soak=extra.get("soak"),  # type: ignore[arg-type]
                            given=tuple(extra["given"])))  # type: ignore[arg-type]
        markers = []
    if markers:
        raise DocError(f"{doc}:{markers[0].line}: docs-test annotation not above a fence")
    return blocks


def _all_blocks() -> tuple[list[Block], list[str]]:
    blocks, errors = [], []
    for path in DOCS:
        try:
            blocks += parse_doc(str(path.relative_to(ROOT)), path.read_text(encoding="utf-8"))
        except DocError as exc:
            errors.append(str(exc))
    return blocks, errors


BLOCKS, PARSE_ERRORS = _all_blocks()


# --- running -----------------------------------------------------------------------------------


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


class _Job:
    """A command in a subprocess whose stdout is drained by a thread (a server never blocks on
    a full pipe); the first line is what ``ready`` waits for."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.err_path = cwd / f".job-{id(self)}.stderr"
        self._err = self.err_path.open("wb")
        self.proc = subprocess.Popen(argv, cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                                     stderr=self._err, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.out: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.out.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def ready(self) -> bool:
        try:
            return self.lines.get(timeout=READY_TIMEOUT_S) is not None
        except queue.Empty:
            return False

    def stop(self, sig: int) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()
        finally:
            self._err.close()

    def report(self) -> str:
        err = self.err_path.read_text(errors="replace") if self.err_path.exists() else ""
        return f"stdout:\n{''.join(self.out)[-2000:]}\nstderr:\n{err[-2000:]}"


def _cli(argv: tuple[str, ...]) -> list[str]:
    """The subprocess form of a documented command (the current interpreter)."""
    if argv[0] == "bsdf-bench":
        return [sys.executable, "-m", "bsdf_instrument.cli.main", *argv[1:]]
    if argv[0] == "python":
        return [sys.executable, *argv[1:]]
    raise AssertionError(f"the docs test does not know how to run {argv[0]!r}: teach "
                         "tests/docs/test_fenced_commands.py, or annotate the block")


def _checkout(tmp: Path, block: Block) -> None:
    for pattern in CHECKOUT:
        for src in ROOT.glob(pattern):
            dest = tmp / src.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest)
    for dest, src in block.given:
        (tmp / dest).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / src, tmp / dest)


def run_block(block: Block, tmp: Path, capsys: pytest.CaptureFixture[str], *,
              soak: bool) -> int:
    """Run the block's commands in ``tmp`` (the soak ones only if ``soak``); the number run."""
    from bsdf_instrument.cli.main import main

    _checkout(tmp, block)
    jobs: list[_Job] = []
    ran = 0
    old = Path.cwd()
    os.chdir(tmp)
    try:
        for cmd in block.commands:
            if cmd.skip is not None or (cmd.soak is not None and not soak):
                continue
            ran += 1
            where = f"{block.doc}:{cmd.line}: `{cmd.text}`"
            if cmd.argv[0] == "kill":
                assert len(cmd.argv) == 2 and re.fullmatch(r"%\d+", cmd.argv[1]), where
                job = jobs[int(cmd.argv[1][1:]) - 1]
                rc = job.stop(signal.SIGTERM)
                assert rc == cmd.exit_code, f"{where}: the job exited {rc}\n{job.report()}"
                continue
            if cmd.background or cmd.ctrl_c:
                job = _Job(_cli(cmd.argv), tmp)
                jobs.append(job)
                assert job.ready(), f"{where}: printed no line\n{job.report()}"
                if cmd.ctrl_c:
                    rc = job.stop(signal.SIGINT)
                    assert rc == cmd.exit_code, f"{where}: exit {rc}\n{job.report()}"
                continue
            if cmd.argv[0] == "bsdf-bench":
                capsys.readouterr()
                try:
                    rc = main(list(cmd.argv[1:]))
                except SystemExit as exc:  # argparse (--help, a usage error)
                    rc = exc.code if isinstance(exc.code, int) else 1
                out, err = capsys.readouterr()
            else:
                proc = subprocess.run(_cli(cmd.argv), cwd=tmp, env=_env(), capture_output=True,
                                      text=True, check=False)
                rc, out, err = proc.returncode, proc.stdout, proc.stderr
            assert rc == cmd.exit_code, (f"{where}: exit {rc}, the docs say {cmd.exit_code}\n"
                                         f"stdout:\n{out[-2000:]}\nstderr:\n{err[-2000:]}")
    finally:
        os.chdir(old)
        for job in jobs:
            job.stop(signal.SIGTERM)
    return ran


def _params(soak: bool) -> list[object]:
    out: list[object] = []
    for b in BLOCKS:
        if soak and not b.has_soak:
            continue
        marks: list[pytest.MarkDecorator] = []
        if b.skip is not None:
            marks.append(pytest.mark.skip(reason=f"{b.id}: {b.skip}"))
        elif soak or b.soak is not None:
            marks += [pytest.mark.soak, pytest.mark.timeout(3600)]
        elif all(c.skip is not None for c in b.commands):
            marks.append(pytest.mark.skip(reason=f"{b.id}: " + "; ".join(
                sorted({c.skip for c in b.commands if c.skip}))))
        elif all(c.skip is not None or c.soak is not None for c in b.commands):
            continue  # every command is skipped or soak: the soak variant runs them
        out.append(pytest.param(b, id=b.id, marks=marks))
    return out


@pytest.mark.parametrize("block", _params(soak=False))
def test_block_runs_as_written(block: Block, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    assert run_block(block, tmp_path, capsys, soak=block.soak is not None) > 0


@pytest.mark.parametrize("block", [p for p in _params(soak=True)
                                   if p.values[0].soak is None])  # type: ignore[attr-defined]
def test_block_runs_whole_soak(block: Block, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    """The blocks with a soak command, whole and in order (the default test left those out)."""
    assert run_block(block, tmp_path, capsys, soak=True) > 0


# --- the extractor itself ----------------------------------------------------------------------


def test_annotations_are_well_formed() -> None:
    assert not PARSE_ERRORS, "\n".join(PARSE_ERRORS)


def test_every_doc_is_read_and_the_known_blocks_are_found() -> None:
    """A guard against an extractor that silently finds nothing."""
    ids = {b.doc for b in BLOCKS}
    assert {"README.md", "bsdf_instrument/docs/sequencer.md"} <= ids
    texts = [c.text for b in BLOCKS for c in b.commands]
    assert "bsdf-bench sequence schema" in texts
    assert sum(len(b.commands) for b in BLOCKS) >= 20


def test_parser_rules() -> None:
    doc = "\n".join([
        "<!-- docs-test: given my.yaml = sim/benches/csl-config1.yaml -->",
        '<!-- docs-test: exit 2 on "resume" (finished above) -->',
        '<!-- docs-test: soak on "run full" (long) -->',
        "```sh",
        "bsdf-bench run full \\",
        "   --out x      # a comment with a # inside",
        "bsdf-bench resume x",
        "",
        "# a comment line",
        "bsdf-bench emulate --json &   # a server",
        "kill %1",
        "bsdf-bench budget --json   # numbers; exit 3: why",
        "```",
        "```",
        "bsdf-bench not run: plain fence",
        "```",
        "```console",
        "$ bsdf-bench budget",
        "output line",
        "```",
    ])
    first, second = parse_doc("x.md", doc)
    assert [c.argv for c in first.commands] == [
        ("bsdf-bench", "run", "full", "--out", "x"), ("bsdf-bench", "resume", "x"),
        ("bsdf-bench", "emulate", "--json"), ("kill", "%1"), ("bsdf-bench", "budget", "--json")]
    run_full, resume, emulate, _, budget = first.commands
    assert run_full.soak == "long" and run_full.line == 5 and resume.exit_code == 2
    assert emulate.background and budget.exit_code == 3 and first.has_soak
    assert first.given == (("my.yaml", "sim/benches/csl-config1.yaml"),)
    assert [c.argv for c in second.commands] == [("bsdf-bench", "budget")]


@pytest.mark.parametrize("doc, message", [
    ("<!-- docs-test: skip -->\n```sh\nls\n```", "needs its reason"),
    ("<!-- docs-test: skipp (x) -->\n```sh\nls\n```", "unknown docs-test annotation"),
    ('<!-- docs-test: exit 2 on "nope" (x) -->\n```sh\nls\n```', "matches 0 commands"),
    ('<!-- docs-test: exit 2 on "l" (x) -->\n```sh\nls\nls -l\n```', "matches 2 commands"),
    ("<!-- docs-test: skip (x) -->\nprose\n```sh\nls\n```", "not directly above"),
    ("<!-- docs-test: skip (x) -->\n```yaml\na: 1\n```", "which is not run"),
    ("<!-- docs-test: given a = no/such/file -->\n```sh\nls\n```", "no file"),
    ("text <!-- docs-test: skip (x) --> text\n```sh\nls\n```", "its own line"),
])
def test_malformed_annotations_are_refused(doc: str, message: str) -> None:
    with pytest.raises(DocError, match=message):
        parse_doc("x.md", doc)
