"""The contract every ``LaserTracker`` back end keeps (real driver on an emulator, twin, ...).

Subclass :class:`TrackerConformance` in a test module and provide:

- a fixture ``instrument``: a connected, initialised back end;
- ``true_positions(self) -> dict[str, np.ndarray]``: reflector name → true position in the
  tracker frame (m) that the back end will measure;
- optionally ``inject_fault(self, kind) -> bool``: arm ``"beam_break"`` for the next
  measurement; return False if the back end cannot (those tests are skipped).

``tolerance_m`` is how far a measurement may be from the truth (noise + model), ``max_std_m``
the largest standard deviation a healthy tracker reports.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from drivers.errors import BeamBroken, BenchError
from drivers.interfaces import Identity, InstrumentStatus, LaserTracker, TrackerPoint


class TrackerConformance:
    tolerance_m: float = 1e-3
    max_std_m: float = 1e-3
    pointing_offset_m: float = 0.01  # ``near`` is this far from the truth, like a nominal

    # -- hooks ------------------------------------------------------------------------------
    def true_positions(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def inject_fault(self, kind: str) -> bool:
        return False

    def _near(self, name: str) -> np.ndarray:
        truth = self.true_positions()[name]
        return truth + self.pointing_offset_m * np.array([0.0, 0.6, -0.8])

    def _two_targets(self) -> tuple[str, str]:
        names = list(self.true_positions())
        assert len(names) >= 2, "conformance needs at least two reflectors"
        return names[0], names[1]

    # -- contract ---------------------------------------------------------------------------
    def test_is_a_laser_tracker(self, instrument: Any) -> None:
        assert isinstance(instrument, LaserTracker)
        assert instrument.connected

    def test_identify_returns_identity(self, instrument: LaserTracker) -> None:
        ident = instrument.identify()
        assert isinstance(ident, Identity)
        assert ident.vendor and ident.model

    def test_status_ok_after_initialise(self, instrument: LaserTracker) -> None:
        instrument.initialise()  # again: must be idempotent
        st = instrument.status()
        assert isinstance(st, InstrumentStatus)
        assert st.ok, st

    def test_measure_returns_point_in_metres_near_truth(self, instrument: LaserTracker) -> None:
        for name, truth in self.true_positions().items():
            p = instrument.measure(name, near=self._near(name))
            assert isinstance(p, TrackerPoint)
            assert p.target == name
            assert p.xyz.shape == (3,) and p.xyz.dtype == np.float64
            assert np.all(np.isfinite(p.xyz))
            # metres: a mm or µm slip would put the point 1e3 / 1e6 times too far
            assert np.linalg.norm(p.xyz - truth) < self.tolerance_m, (name, p.xyz, truth)

    def test_std_positive_and_small(self, instrument: LaserTracker) -> None:
        name = next(iter(self.true_positions()))
        p = instrument.measure(name, near=self._near(name))
        assert p.std.shape == (3,)
        assert np.all(p.std > 0) and np.all(p.std < self.max_std_m), p.std

    def test_repeated_measurements_differ_by_noise_only(self, instrument: LaserTracker) -> None:
        name = next(iter(self.true_positions()))
        a = instrument.measure(name, near=self._near(name))
        b = instrument.measure(name, near=self._near(name))
        assert np.linalg.norm(a.xyz - b.xyz) < 2 * self.tolerance_m
        assert b.time >= a.time

    def test_measure_many_keeps_order(self, instrument: LaserTracker) -> None:
        first, second = self._two_targets()
        pts = instrument.measure_many([(second, self._near(second)), (first, self._near(first))])
        assert [p.target for p in pts] == [second, first]
        truth = self.true_positions()
        assert np.linalg.norm(pts[0].xyz - truth[second]) < self.tolerance_m

    def test_beam_locked_is_bool(self, instrument: LaserTracker) -> None:
        name = next(iter(self.true_positions()))
        instrument.measure(name, near=self._near(name))
        assert instrument.beam_locked() is True

    def test_beam_break_raises_without_partial_result(self, instrument: LaserTracker) -> None:
        if not self.inject_fault("beam_break"):
            pytest.skip("back end cannot inject a beam break")
        first, second = self._two_targets()
        with pytest.raises(BeamBroken):
            instrument.measure(first, near=self._near(first))
        # nothing of the aborted measurement leaks into the next one
        p = instrument.measure(second, near=self._near(second))
        assert p.target == second
        assert np.linalg.norm(p.xyz - self.true_positions()[second]) < self.tolerance_m

    def test_stop_is_safe_when_idle(self, instrument: LaserTracker) -> None:
        instrument.stop()
        instrument.stop()
        instrument.safe()
        name = next(iter(self.true_positions()))
        assert instrument.measure(name, near=self._near(name)).target == name

    def test_bad_near_raises_our_error(self, instrument: LaserTracker) -> None:
        name = next(iter(self.true_positions()))
        with pytest.raises(BenchError):
            instrument.measure(name, near=[np.nan, 0.0, 1.0])
        with pytest.raises(BenchError):
            instrument.measure(name, near=[1.0, 2.0])
