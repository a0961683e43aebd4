"""The orientation-error statistics: one definition each, and the name shown with it.

An orientation error of the sample is a small rotation, stored as its rotation vector resolved
on S0's axes (:func:`bsdf_instrument.rotations.orientation_error`, ``(K, 3)`` rad for K fields).
Two numbers summarise K of them, and they differ by √3 for the same errors, so every place that
shows one (console summary, plots, CSV, JSON) names it with the label defined here:

* :data:`COMPONENT_RMS`: the RMS of the 3K components about S0's axes (the paper's Table 2
  statistic; the calibration summary, acquire's control error);
* :data:`GEODESIC_RMS`: the RMS over fields of the geodesic angle |ω| (the angle of each error
  rotation, what a tolerance in ``tolerance_arcsec`` is compared with). Since
  |ω|² = ωx² + ωy² + ωz², ``geodesic_rms = √3 · component_rms`` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .units import ARCSEC


@dataclass(frozen=True)
class Statistic:
    """A named statistic: ``key`` for JSON, ``label`` for people, ``short`` for tight places."""

    key: str
    label: str
    short: str


COMPONENT_RMS = Statistic("component_rms", "RMS of the components about S0's axes",
                          "RMS per S0 component")
GEODESIC = Statistic("geodesic", "geodesic angle", "geodesic angle")
GEODESIC_RMS = Statistic("geodesic_rms", "RMS of the geodesic angles", "RMS geodesic angle")


def _components(errors_s0: ArrayLike) -> np.ndarray:
    e = np.asarray(errors_s0, float)
    return e.reshape(-1, 3) if e.size else np.empty((0, 3))


def geodesic_angles(errors_s0: ArrayLike) -> np.ndarray:
    """Per field, the angle |ω| (rad) of the error rotation ``(K, 3)`` → ``(K,)``."""
    return np.linalg.norm(_components(errors_s0), axis=1)


def component_rms(errors_s0: ArrayLike) -> float:
    """:data:`COMPONENT_RMS` of ``(K, 3)`` errors, rad; NaN without errors."""
    e = _components(errors_s0)
    return float(np.sqrt(np.mean(np.square(e)))) if e.size else float("nan")


def geodesic_rms(errors_s0: ArrayLike) -> float:
    """:data:`GEODESIC_RMS` of ``(K, 3)`` errors, rad; NaN without errors."""
    a = geodesic_angles(errors_s0)
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else float("nan")


def component_rms_arcsec(errors_s0: ArrayLike) -> float:
    """:func:`component_rms` in arcsec."""
    return component_rms(errors_s0) / ARCSEC


def geodesic_rms_arcsec(errors_s0: ArrayLike) -> float:
    """:func:`geodesic_rms` in arcsec."""
    return geodesic_rms(errors_s0) / ARCSEC
