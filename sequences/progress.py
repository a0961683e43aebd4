"""A progress bar per phase on stderr, with an ETA from the wall-clock rate so far.

On a terminal the bar redraws in place; elsewhere (pipes, CI, tests) it prints one plain line at
each tenth of the way so logs stay readable. The ETA uses real elapsed time, not the bench clock:
on the twin (virtual time) it predicts how long the computer will take, which is what a person
waiting wants to know.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO


def format_duration(seconds: float) -> str:
    """``h:mm:ss`` (or ``m:ss`` under an hour)."""
    s = max(0, round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class ProgressBar:
    """Counts ``total`` steps of one phase: ``advance()`` after each, ``close()`` at the end."""

    def __init__(
        self,
        label: str,
        total: int,
        *,
        stream: IO[str] | None = None,
        width: int = 30,
        now: Callable[[], float] = time.monotonic,
        done: int = 0,
    ) -> None:
        self.label = label
        self.total = max(int(total), 0)
        self.stream = stream
        self.width = width
        self._now = now
        self._start = now()
        self._start_done = int(done)
        self.done = int(done)
        self._last_decile = -1
        isatty = getattr(stream, "isatty", None)
        self._tty = bool(isatty and isatty())
        self._closed = False
        self._draw()

    def eta_s(self) -> float | None:
        """Seconds left at the rate seen in this session, None before the first step."""
        steps = self.done - self._start_done
        if steps <= 0:
            return None
        rate = (self._now() - self._start) / steps
        return rate * (self.total - self.done)

    def text(self) -> str:
        frac = self.done / self.total if self.total else 1.0
        filled = round(self.width * frac)
        bar = "#" * filled + "-" * (self.width - filled)
        eta = self.eta_s()
        eta_text = "ETA --:--" if eta is None else f"ETA {format_duration(eta)}"
        return f"[{self.label}] |{bar}| {self.done}/{self.total} {100 * frac:3.0f}% {eta_text}"

    def advance(self, n: int = 1) -> None:
        self.done = min(self.done + n, self.total)
        self._draw()

    def _draw(self) -> None:
        if self.stream is None:
            return
        if self._tty:
            self.stream.write("\r" + self.text())
            self.stream.flush()
            return
        decile = int(10 * self.done / self.total) if self.total else 10
        if decile != self._last_decile:
            self._last_decile = decile
            self.stream.write(self.text() + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.stream is not None and self._tty:
            self.stream.write("\n")
            self.stream.flush()


def default_stream() -> IO[str]:
    return sys.stderr
