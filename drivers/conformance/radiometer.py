"""Contract tests every Radiometer back end must pass.

Subclass :class:`RadiometerConformance`, provide an ``instrument`` fixture that yields a connected
radiometer, and override :meth:`RadiometerConformance.inject_fault` for ``"overflow"`` (the next
reading overflows its range); return False to skip.
"""

from __future__ import annotations

import math

import pytest

from drivers.errors import BenchError, RadiometerOverflow
from drivers.interfaces import Identity, InstrumentStatus, Radiometer, RadiometerReading


class RadiometerConformance:
    """The Radiometer contract: amperes, n samples, std >= 0, overflow as our error."""

    #: sample counts exercised by read(n)
    read_counts: tuple[int, ...] = (1, 7)

    def inject_fault(self, kind: str) -> bool:
        """Arm ``kind`` for the next reading; False when this back end cannot."""
        return False

    def test_identify(self, instrument: Radiometer) -> None:
        ident = instrument.identify()
        assert isinstance(ident, Identity)
        assert ident.vendor and ident.model

    def test_status(self, instrument: Radiometer) -> None:
        status = instrument.status()
        assert isinstance(status, InstrumentStatus)
        assert status.ok

    def test_read_n_samples(self, instrument: Radiometer) -> None:
        for n in self.read_counts:
            reading = instrument.read(n)
            assert isinstance(reading, RadiometerReading)
            assert reading.n == n
            assert math.isfinite(reading.mean)
            assert reading.std >= 0.0
            assert reading.overflow is False
            assert math.isfinite(reading.time)

    def test_configure_fixed_range_then_auto(self, instrument: Radiometer) -> None:
        instrument.configure(range_a=2e-3, nplc=1.0)
        assert instrument.read(self.read_counts[0]).range_a == pytest.approx(2e-3)
        instrument.configure(range_a=None, nplc=0.5)
        assert instrument.read(self.read_counts[0]).range_a is None

    def test_configure_rejects_impossible_values(self, instrument: Radiometer) -> None:
        with pytest.raises(BenchError):
            instrument.configure(range_a=5.0)
        with pytest.raises(BenchError):
            instrument.configure(range_a=None, nplc=-1.0)

    def test_zero_correct_then_read(self, instrument: Radiometer) -> None:
        instrument.zero_correct()
        reading = instrument.read(self.read_counts[0])
        assert math.isfinite(reading.mean)

    def test_read_needs_a_positive_count(self, instrument: Radiometer) -> None:
        with pytest.raises(BenchError):
            instrument.read(0)

    def test_overflow_raises_radiometer_overflow(self, instrument: Radiometer) -> None:
        if not self.inject_fault("overflow"):
            pytest.skip("back end cannot inject an overflow")
        with pytest.raises(RadiometerOverflow):
            instrument.read(self.read_counts[-1])
