"""Twin-backed device models for the protocol emulators ("rehearsal"): the real drivers, over
real sockets, measure the simulated bench.

Implemented: the stage (ESP301 emulator's ``StageModel``: a trapezoidal axis whose position drives
the twin's β) and the radiometer (Keithley emulator's ``RadiometerModel``: the twin's detector
current, noise and offset). The tracker and robot models are not written yet (see the report).
"""

from __future__ import annotations

import math
from typing import Any

from sim.emulators.esp301 import TrapezoidStage
from sim.twin.physics import Twin


class TwinStageModel:
    """ESP301 ``StageModel`` on the twin: every position query also sets the twin's β."""

    def __init__(self, twin: Twin) -> None:
        self.twin = twin
        self.axis = TrapezoidStage(position_deg=math.degrees(twin.beta_cmd))

    def _sync(self, now: float) -> float:
        p = self.axis.position(now)
        with self.twin.lock:
            self.twin.beta_cmd = math.radians(p)
        return p

    def command_move(self, target_deg: float, velocity: float, now: float,
                     acceleration: float | None = None) -> float:
        self._sync(now)
        return self.axis.command_move(target_deg, velocity, now, acceleration)

    def position(self, now: float) -> float:
        return self._sync(now)

    def moving(self, now: float) -> bool:
        self._sync(now)
        return self.axis.moving(now)

    def stop(self, now: float, *, abort: bool = False) -> None:
        self.axis.stop(now, abort=abort)
        self._sync(now)

    def home(self, now: float) -> float:
        return self.axis.home(now)


class TwinRadiometerModel:
    """Keithley ``RadiometerModel`` on the twin: detector current (signal + dark), the twin's
    reading noise, and its input offset (removed by the meter's zero correction)."""

    def __init__(self, twin: Twin) -> None:
        self.twin = twin

    def current(self, now: float) -> float:
        return self.twin.detector_current() + self.twin.params.radiometer.dark_a

    def noise_rms(self, nplc: float, range_a: float) -> float:
        return self.twin.reading.sigma(range_a, nplc)

    def input_offset(self, range_a: float) -> float:
        return self.twin.params.radiometer.offset_a


def rehearsal_models(twin: Twin) -> dict[str, Any]:
    """role → twin-backed device model for ``make_<role>_emulator(model=...)``."""
    return {"stage": TwinStageModel(twin), "radiometer": TwinRadiometerModel(twin)}
