"""The twin's in-process back ends pass the role conformance suites."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from drivers.clock import ManualClock
from drivers.conformance.radiometer import RadiometerConformance
from drivers.conformance.robot import RobotConformance
from drivers.conformance.stage import StageConformance
from drivers.conformance.tracker import TrackerConformance
from drivers.registry import DriverContext, create
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0], clock=ManualClock())


def _make(role: str, twin: Twin):  # type: ignore[no-untyped-def]
    inst = create(role, "sim", name=f"sim-{role}", address=f"twin://{role}",
                  context=DriverContext(twin=twin, clock=twin.clock))
    inst.connect()
    return inst


class TestSimTrackerConformance(TrackerConformance):
    tolerance_m = 1e-4

    @pytest.fixture
    def instrument(self, twin: Twin) -> Iterator[object]:
        self.twin = twin
        t = _make("tracker", twin)
        t.initialise()
        yield t
        t.close()

    def true_positions(self) -> dict[str, np.ndarray]:
        return {n: self.twin.smr_true_t(n) for n in ("S0-1", "S1-2", "S3-1")}

    def inject_fault(self, kind: str) -> bool:
        if kind != "beam_break":
            return False
        self.twin.beam_break_armed += 1
        return True


class TestSimRobotConformance(RobotConformance):
    @pytest.fixture
    def instrument(self, twin: Twin) -> Iterator[object]:
        r = _make("robot", twin)
        self.robot = r
        yield r
        r.close()

    def inject_fault(self, kind: str) -> bool:
        if kind != "protective_stop":
            return False
        self.robot.inject(kind)
        return True


class TestSimStageConformance(StageConformance):
    @pytest.fixture
    def instrument(self, twin: Twin) -> Iterator[object]:
        s = _make("stage", twin)
        self.stage = s
        yield s
        s.close()

    def inject_fault(self, kind: str) -> bool:
        if kind not in ("following_error", "limit"):
            return False
        self.stage.inject(kind)
        return True


class TestSimRadiometerConformance(RadiometerConformance):
    @pytest.fixture
    def instrument(self, twin: Twin) -> Iterator[object]:
        r = _make("radiometer", twin)
        self.radiometer = r
        yield r
        r.close()

    def inject_fault(self, kind: str) -> bool:
        if kind != "overflow":
            return False
        self.radiometer.inject(kind)
        return True
