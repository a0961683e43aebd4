"""Rehearsal: the real Keithley and ESP301 drivers, over sockets, measure the twin."""

from __future__ import annotations

import math

import pytest

from drivers.clock import ManualClock
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles
from sim.twin.rehearsal import rehearsal_models


def test_keithley_driver_reads_the_twin_detector() -> None:
    from drivers.keithley6485 import Keithley6485
    from sim.emulators.keithley import make_radiometer_emulator

    clock = ManualClock()
    twin = Twin.from_profile(shipped_profiles()[0], clock=clock)
    model = rehearsal_models(twin)["radiometer"]
    with make_radiometer_emulator(port=0, clock=clock, model=model) as emu:
        drv = Keithley6485("pA", emu.visa_address, clock=clock, timeout_s=2.0)
        drv.connect()
        try:
            drv.zero_correct()
            reading = drv.read(5)
        finally:
            drv.close()
    expect = twin.detector_current() + twin.params.radiometer.dark_a
    assert reading.mean == pytest.approx(expect, rel=0.02)


def test_esp301_driver_turns_the_twin_detector() -> None:
    from drivers.esp301 import ESP301Stage
    from sim.emulators.esp301 import make_stage_emulator

    clock = ManualClock()
    twin = Twin.from_profile(shipped_profiles()[0], clock=clock)
    model = rehearsal_models(twin)["stage"]
    with make_stage_emulator(port=0, clock=clock, model=model) as emu:
        drv = ESP301Stage("stage", emu.visa_address, clock=clock, timeout_s=2.0)
        drv.connect()
        try:
            drv.home()
            drv.move_to(math.radians(40.0))
        finally:
            drv.close()
    assert twin.beta_cmd == pytest.approx(math.radians(40.0), abs=1e-4)
