"""Contract tests every RotationStage back end must pass.

Subclass :class:`StageConformance` in a test module, provide an ``instrument`` fixture that yields
a connected stage, and override :meth:`StageConformance.inject_fault` for the fault kinds the back
end can produce (``"following_error"``, ``"limit"``); return False to skip those tests.
"""

from __future__ import annotations

import math

import pytest

from drivers.errors import BenchError, LimitViolation, MotionError
from drivers.interfaces import Identity, InstrumentStatus, RotationStage


class StageConformance:
    """The RotationStage contract: SI angles (rad), settled positions, our errors only."""

    #: how close a settled position must be to its target, rad
    tolerance_rad: float = math.radians(0.01)
    #: targets exercised, rad (inside every bench's limits)
    targets_rad: tuple[float, ...] = (0.5, -0.25, 1.2)

    def inject_fault(self, kind: str) -> bool:
        """Arm ``kind`` for the next move; False when this back end cannot."""
        return False

    def test_identify(self, instrument: RotationStage) -> None:
        ident = instrument.identify()
        assert isinstance(ident, Identity)
        assert ident.vendor and ident.model
        assert instrument.connected

    def test_status(self, instrument: RotationStage) -> None:
        status = instrument.status()
        assert isinstance(status, InstrumentStatus)
        assert status.ok

    def test_home_leaves_axis_idle(self, instrument: RotationStage) -> None:
        instrument.home()
        assert instrument.is_moving() is False
        assert math.isfinite(instrument.position())

    def test_move_to_returns_settled_position_in_radians(self, instrument: RotationStage) -> None:
        instrument.home()
        for target in self.targets_rad:
            pos = instrument.move_to(target)
            assert isinstance(pos, float)
            assert abs(pos - target) <= self.tolerance_rad
            assert abs(instrument.position() - target) <= self.tolerance_rad
            assert instrument.is_moving() is False

    def test_move_without_wait_then_wait(self, instrument: RotationStage) -> None:
        instrument.home()
        target = self.targets_rad[0]
        assert instrument.move_to(target, wait=False) == pytest.approx(target)
        assert isinstance(instrument.is_moving(), bool)
        pos = instrument.wait(timeout=60.0)
        assert abs(pos - target) <= self.tolerance_rad
        assert instrument.is_moving() is False

    def test_stop_ends_motion(self, instrument: RotationStage) -> None:
        instrument.home()
        instrument.move_to(self.targets_rad[-1], wait=False)
        instrument.stop()
        pos = instrument.wait(timeout=60.0)
        assert instrument.is_moving() is False
        assert math.isfinite(pos)

    def test_errors_is_a_list_of_text_and_reads_clean(self, instrument: RotationStage) -> None:
        first = instrument.errors()
        assert isinstance(first, list)
        assert all(isinstance(e, str) for e in first)
        assert instrument.errors() == []

    def test_non_finite_target_is_refused(self, instrument: RotationStage) -> None:
        instrument.home()
        before = instrument.position()
        with pytest.raises(BenchError):
            instrument.move_to(math.nan)
        assert instrument.position() == pytest.approx(before, abs=self.tolerance_rad)

    def test_following_error_is_a_motion_error(self, instrument: RotationStage) -> None:
        instrument.home()
        if not self.inject_fault("following_error"):
            pytest.skip("back end cannot inject a following error")
        with pytest.raises(MotionError):
            instrument.move_to(self.targets_rad[-1])
        assert instrument.is_moving() is False

    def test_limit_is_a_limit_violation(self, instrument: RotationStage) -> None:
        instrument.home()
        if not self.inject_fault("limit"):
            pytest.skip("back end cannot inject a limit switch")
        with pytest.raises(LimitViolation):
            instrument.move_to(self.targets_rad[-1])
        assert instrument.is_moving() is False
