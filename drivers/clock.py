"""Injectable clocks: every wait in drivers, emulators, the twin and the sequencer goes through one.

``SystemClock`` is wall time. ``ManualClock`` is virtual time that advances only when someone sleeps
or calls :meth:`ManualClock.advance`, so tests and the twin run as fast as the CPU allows while
keeping every duration the physics asks for.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """What a clock offers: seconds since an arbitrary epoch, wall time, and a sleep."""

    def monotonic(self) -> float: ...

    def time(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class SystemClock:
    """The real clock."""

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ManualClock:
    """Virtual time: ``sleep`` advances it instantly. Thread-safe.

    ``epoch`` is the wall-clock time that virtual zero corresponds to (for timestamps).
    """

    def __init__(self, start: float = 0.0, epoch: float = 1_800_000_000.0) -> None:
        self._now = float(start)
        self._epoch = float(epoch)
        self._lock = threading.Lock()

    def monotonic(self) -> float:
        with self._lock:
            return self._now

    def time(self) -> float:
        with self._lock:
            return self._epoch + self._now

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"cannot advance a clock by a negative time ({seconds} s)")
        with self._lock:
            self._now += float(seconds)


class ScaledClock(ManualClock):
    """Virtual time that really waits ``scale`` seconds per virtual second (``scale`` < 1 is
    faster than life). Lets a person (or a test that must kill a run mid-way) watch the twin
    work at a chosen speed; virtual time still advances by exactly what was asked. ``epoch``
    defaults to the wall time at creation."""

    def __init__(self, scale: float, start: float = 0.0, epoch: float | None = None) -> None:
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"the time scale must be positive and finite, got {scale}")
        super().__init__(start, time.time() if epoch is None else epoch)
        self.scale = float(scale)

    def advance(self, seconds: float) -> None:
        if seconds <= 0:
            return
        time.sleep(seconds * self.scale)
        super().advance(seconds)


SYSTEM_CLOCK = SystemClock()
