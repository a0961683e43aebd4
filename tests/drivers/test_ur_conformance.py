"""URRobot against the UR emulator over real sockets passes the robot contract."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from drivers.conformance.robot import RobotConformance
from drivers.universal_robots import URRobot
from sim.emulators.ur import UREmulator, make_robot_emulator


class TestURRobotOnEmulator(RobotConformance):
    position_tolerance = 1e-4  # the driver's own default tolerances
    angle_tolerance = 2e-4
    stop_latency_s = 1.0

    @pytest.fixture
    def emulator(self) -> Iterator[UREmulator]:
        emu = make_robot_emulator(port=0, power_on_delay=0.05, brake_release_delay=0.05)
        emu.start()
        yield emu
        emu.stop()

    @pytest.fixture
    def instrument(self, emulator: UREmulator) -> Iterator[URRobot]:
        self._emulator = emulator
        robot = URRobot("arm", emulator.visa_address, timeout_s=1.0, poll_interval=0.01)
        robot.connect()
        yield robot
        robot.close()

    def inject_fault(self, kind: str) -> bool:
        if kind != "protective_stop":
            return False
        self._emulator.arm("protective_stop", delay=0.05)
        return True
