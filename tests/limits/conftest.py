"""Fixtures of the safety tests (the synthetic bench is in bench.py)."""

from __future__ import annotations

import pytest

from bsdf_instrument.dryrun import nominal_characterisation
from bsdf_instrument.geometry import BenchGeometry
from bsdf_instrument.limits import SafetyLimits
from bsdf_instrument.planning import Characterisation

from .bench import LIMITS_FILE, make_geometry


@pytest.fixture
def geometry() -> BenchGeometry:
    return make_geometry()


@pytest.fixture
def char(geometry: BenchGeometry) -> Characterisation:
    return nominal_characterisation(geometry)


@pytest.fixture
def limits() -> SafetyLimits:
    return SafetyLimits.from_dict(LIMITS_FILE, file="bench.yaml")
