"""Unit conversions for the edges of the model (CLI, reports, configuration).

Everything inside the model is SI: metres and radians. Arcseconds and degrees appear only where a
human reads or types a number, and pass through these helpers.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

ARCSEC: float = math.pi / (180.0 * 3600.0)
"""Radians per arcsecond (≈ 4.8481e-6)."""

DEGREE: float = math.pi / 180.0
"""Radians per degree."""


def _scalar_or_array(x: np.ndarray) -> float | np.ndarray:
    return float(x) if x.ndim == 0 else x


def arcsec(rad: ArrayLike) -> float | np.ndarray:
    """Radians → arcseconds."""
    return _scalar_or_array(np.asarray(rad, dtype=float) / ARCSEC)


def from_arcsec(a: ArrayLike) -> float | np.ndarray:
    """Arcseconds → radians."""
    return _scalar_or_array(np.asarray(a, dtype=float) * ARCSEC)


def deg(rad: ArrayLike) -> float | np.ndarray:
    """Radians → degrees."""
    return _scalar_or_array(np.asarray(rad, dtype=float) / DEGREE)


def from_deg(d: ArrayLike) -> float | np.ndarray:
    """Degrees → radians."""
    return _scalar_or_array(np.asarray(d, dtype=float) * DEGREE)
