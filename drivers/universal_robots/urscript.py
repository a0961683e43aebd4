"""URScript one-liners for the secondary interface (TCP 30002): format and parse.

``movel(p[x, y, z, rx, ry, rz], a=<m/s²>, v=<m/s>)`` takes the TCP pose in the base frame as
metres and a rotation vector in radians [V: python-urx ``_format_move``, UR Script manual];
``stopl(a)`` decelerates linearly at ``a`` m/s². Each statement is sent newline-terminated; the
controller answers nothing on this port.

Numbers are written with fixed decimals: 7 for the pose (0.1 µm, 0.02 arcsec) and 4 for
accelerations and speeds, so the wire text never has an exponent. The parser is the emulator's:
it accepts what a human or another client may send (spaces, keyword order, ``r=``/``t=``
arguments, a ``def ...: ... end`` program wrapping several statements).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

POSE_DECIMALS = 7
MOTION_DECIMALS = 4


def _fixed(value: float, decimals: int, what: str) -> str:
    if not math.isfinite(value):
        raise ValueError(f"URScript {what} must be finite, got {value}")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if text.lstrip("-").strip("0.") == "" else text


def format_pose(pose6: Sequence[float]) -> str:
    """``p[x,y,z,rx,ry,rz]`` with fixed decimals."""
    if len(pose6) != 6:
        raise ValueError(f"a URScript pose has 6 numbers, got {len(pose6)}")
    return "p[" + ",".join(_fixed(float(x), POSE_DECIMALS, "pose") for x in pose6) + "]"


def format_movel(pose6: Sequence[float], *, a: float, v: float) -> str:
    """``movel(p[...], a=..., v=...)`` (no terminator)."""
    for value, what in ((a, "acceleration a"), (v, "speed v")):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"URScript movel {what} must be positive, got {value}")
    return (
        f"movel({format_pose(pose6)}, a={_fixed(a, MOTION_DECIMALS, 'a')}, "
        f"v={_fixed(v, MOTION_DECIMALS, 'v')})"
    )


def format_stopl(a: float) -> str:
    """``stopl(a)`` (no terminator)."""
    if not (math.isfinite(a) and a > 0):
        raise ValueError(f"URScript stopl deceleration must be positive, got {a}")
    return f"stopl({_fixed(a, MOTION_DECIMALS, 'a')})"


# --- parsing (emulator side) ------------------------------------------------------------------

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_MOVE = re.compile(
    r"^(?P<cmd>movel|movej|movep)\s*\(\s*(?P<p>p?)\s*\[(?P<pose>[^\]]*)\]\s*(?P<kw>(?:,[^)]*)?)\)$"
)
_STOP = re.compile(rf"^(?P<cmd>stopl|stopj)\s*\(\s*(?P<a>{_NUM})?\s*\)$")
_KW = re.compile(rf"^\s*(?P<k>[a-z])\s*=\s*(?P<v>{_NUM})\s*$")


@dataclass(frozen=True)
class ScriptCommand:
    """One parsed statement: ``movel``/``movej``/``movep`` with target and keywords, or a stop."""

    name: str
    target: tuple[float, ...] = ()
    is_pose: bool = True
    keywords: dict[str, float] = field(default_factory=dict)


class ScriptSyntaxError(ValueError):
    """A statement the emulator cannot run (the controller would show a compile error)."""


def parse_statement(text: str) -> ScriptCommand | None:
    """Parse one statement; None for a statement the emulator ignores (comments, blanks)."""
    line = text.strip()
    if not line or line.startswith("#"):
        return None
    m = _STOP.match(line)
    if m:
        kw = {"a": float(m.group("a"))} if m.group("a") else {}
        return ScriptCommand(m.group("cmd"), keywords=kw)
    m = _MOVE.match(line)
    if not m:
        raise ScriptSyntaxError(f"unsupported or malformed URScript statement: {line[:80]!r}")
    try:
        target = tuple(float(x) for x in m.group("pose").split(","))
    except ValueError as exc:
        raise ScriptSyntaxError(f"bad numbers in {line[:80]!r}") from exc
    if len(target) != 6 or not all(math.isfinite(x) for x in target):
        raise ScriptSyntaxError(f"a pose needs 6 finite numbers: {line[:80]!r}")
    keywords: dict[str, float] = {}
    for part in filter(None, (s.strip() for s in m.group("kw").split(","))):
        km = _KW.match(part)
        if not km:
            raise ScriptSyntaxError(f"bad argument {part!r} in {line[:80]!r}")
        keywords[km.group("k")] = float(km.group("v"))
    return ScriptCommand(m.group("cmd"), target, bool(m.group("p")), keywords)


def split_program(text: str) -> list[str]:
    """Statements of a line or a ``def name(): ... end`` program (one statement per line)."""
    lines = [ln.strip() for ln in text.splitlines()]
    if lines and lines[0].startswith("def ") and lines[0].endswith(":"):
        body = lines[1:]
        if body and body[-1] == "end":
            body = body[:-1]
        return [ln for ln in body if ln]
    return [ln for ln in lines if ln]
