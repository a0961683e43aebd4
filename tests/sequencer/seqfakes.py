"""Small stand-ins for the run store and the instruments, to test the machine alone."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.interfaces import (
    Identity,
    InstrumentStatus,
    Pose,
    RobotController,
    RotationStage,
)


class FakeStore:
    """The RunStore calls the sequencer makes, kept in lists."""

    def __init__(self, run_id: str = "run-test") -> None:
        self.run_id = run_id
        self.statuses: list[str] = []
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.points: list[Any] = []
        self.characterisation: dict[str, Any] | None = None
        self.calibration: tuple[dict[str, Any], list[dict[str, Any]]] | None = None

    def set_status(self, status: str) -> None:
        self.statuses.append(status)

    def record_event(self, kind: str, phase: str | None = None, field: int | None = None,
                     instrument: str | None = None, **data: Any) -> None:
        self.events.append((kind, {"phase": phase, "field": field, "instrument": instrument,
                                   **data}))

    def event_kinds(self) -> list[str]:
        return [k for k, _ in self.events]


class _Base:
    def __init__(self, name: str) -> None:
        super().__init__(name, f"fake://{name}")  # type: ignore[call-arg]
        self.calls: list[str] = []

    def _connect(self) -> None:
        self.calls.append("connect")

    def _close(self) -> None:
        self.calls.append("close")

    def identify(self) -> Identity:
        return Identity("fake", type(self).__name__)

    def status(self) -> InstrumentStatus:
        return InstrumentStatus(True, "ok")


class FakeRobot(_Base, RobotController):
    """A robot whose move can be held open (``hold``) so a test can abort mid-move."""

    def __init__(self, name: str = "robot") -> None:
        super().__init__(name)
        self.moving = False
        self.pose = Pose.identity()
        self.hold: threading.Event | None = None
        self.in_move = threading.Event()
        self.stopped = threading.Event()

    def power_on(self) -> None:
        self.calls.append("power_on")

    def move_to(self, pose: Pose, *, speed: float | None = None,
                acceleration: float | None = None, timeout: float | None = None) -> Pose:
        self.calls.append("move_to")
        self.moving = True
        self.stopped.clear()
        self.in_move.set()
        if self.hold is not None:
            # wait (not under the instrument lock, like a polling driver) until stopped or released
            while not self.stopped.is_set() and not self.hold.is_set():
                self.stopped.wait(0.01)
        self.in_move.clear()
        if self.stopped.is_set():
            from drivers.errors import MotionError

            raise MotionError("move stopped", instrument=self.name, address=self.address)
        self.moving = False
        self.pose = pose
        return pose

    def current_pose(self) -> Pose:
        return self.pose

    def is_moving(self) -> bool:
        return self.moving

    def stop(self) -> None:
        self.calls.append("stop")
        self.moving = False
        self.stopped.set()

    def fault(self) -> str | None:
        return None

    def reset_fault(self) -> None:
        pass


class FakeStage(_Base, RotationStage):
    def __init__(self, name: str = "stage") -> None:
        super().__init__(name)
        self.angle = 0.0
        self.moving = False

    def home(self) -> None:
        self.calls.append("home")
        self.angle = 0.0

    def move_to(self, angle: float, *, wait: bool = True, timeout: float | None = None) -> float:
        self.calls.append("move_to")
        self.angle = angle
        self.moving = not wait
        return angle

    def position(self) -> float:
        return self.angle

    def is_moving(self) -> bool:
        return self.moving

    def wait(self, timeout: float | None = None) -> float:
        self.moving = False
        return self.angle

    def stop(self) -> None:
        self.calls.append("stop")
        self.moving = False

    def errors(self) -> list[str]:
        return []


@dataclass(frozen=True)
class FakePhaseSpec:
    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    fields: np.ndarray | None = None


@dataclass(frozen=True)
class FakeSequence:
    phases: list[FakePhaseSpec]
    name: str = "fake"
