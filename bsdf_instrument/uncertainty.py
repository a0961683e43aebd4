"""The uncertainty budget of one measured point (GUM, JCGM 100:2008, sec. 5.1).

Eq. 1 as a measurement model of the point's input quantities,

    BSDF = (S_meas − S_dark) / (S_src · G · Ω_det · cos θi) · (1 + c_θ·δθ),

with S_meas the mean detector reading at the point, S_dark the dark reading (also taken off the
source reading, so S_src depends on it), S_src the source reference at the point's time (its
reading noise and its drift since the reference are two components of one quantity), G the
detector's relative gain between the point's and the reference's readings (1; its standard
uncertainty is the bench's stated nonlinearity/range-change figure), Ω_det the detector solid
angle and δθ the field-angle error (0, standard uncertainty the acquisition's eq. 19 error)
through the relative sensitivity c_θ of the measured profile.

Each :class:`Component` names its input quantity, its standard uncertainty u(x), the sensitivity
coefficient c = ∂BSDF/∂x and the contribution |c|·u(x); the inputs are uncorrelated (the one
shared input, the dark reading, enters through its exact sensitivity to both signals), so the
combined standard uncertainty is the root-sum-square of the contributions (GUM eq. 10), and the
expanded uncertainty is U = k·u_c with the coverage factor :data:`COVERAGE_K` (k = 2, ≈ 95 % for
a normal distribution).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

#: the coverage factor of the expanded uncertainty every export and report states
COVERAGE_K = 2.0
#: the components in the order they are stored, exported and shown: (key, name, quantity, unit)
COMPONENTS = (
    ("signal", "signal noise", "S_meas", "A"),
    ("dark", "dark", "S_dark", "A"),
    ("source_reference", "source reference", "S_src", "A"),
    ("source_drift", "source drift since the reference", "S_src", "A"),
    ("omega_det", "detector solid angle Ω_det", "Ω_det", "sr"),
    ("detector_linearity", "detector nonlinearity / range change", "G", "1"),
    ("angle", "field-angle error through the profile slope", "δθ", "rad"),
)
KEYS = tuple(c[0] for c in COMPONENTS)
#: how the angle term's sensitivity was found (:attr:`PointBudget.angle_model`)
ANGLE_MEASURED = "measured profile slope"
ANGLE_LAMBERTIAN = "Lambertian eq. 5 (no measured neighbour)"


@dataclass(frozen=True)
class Component:
    """One input quantity of eq. 1: its value x, standard uncertainty u(x) (both in ``unit``)
    and sensitivity coefficient c = ∂BSDF/∂x (sr⁻¹ per ``unit``)."""

    key: str
    value: float
    u: float
    sensitivity: float

    @property
    def contribution(self) -> float:
        """|c|·u(x), sr⁻¹: this input's share of u(BSDF) before the root-sum-square."""
        return abs(self.sensitivity) * self.u

    @property
    def name(self) -> str:
        return _META[self.key][0]

    @property
    def quantity(self) -> str:
        return _META[self.key][1]

    @property
    def unit(self) -> str:
        return _META[self.key][2]


_META = {k: (name, q, unit) for k, name, q, unit in COMPONENTS}


@dataclass(frozen=True)
class PointBudget:
    """A point's BSDF (sr⁻¹), its components and how they combine (module docstring)."""

    bsdf: float
    components: tuple[Component, ...]
    angle_model: str = ANGLE_MEASURED
    k: float = COVERAGE_K

    @property
    def u_c(self) -> float:
        """Combined standard uncertainty (sr⁻¹): root-sum-square of the contributions."""
        return math.sqrt(sum(c.contribution ** 2 for c in self.components))

    @property
    def expanded(self) -> float:
        """U = k·u_c (sr⁻¹)."""
        return self.k * self.u_c

    def component(self, key: str) -> Component:
        for c in self.components:
            if c.key == key:
                return c
        raise KeyError(key)

    def shares(self) -> dict[str, float]:
        """Each component's share of u_c² (they sum to 1; all 0 when u_c is 0)."""
        total = self.u_c ** 2
        return {c.key: (c.contribution ** 2 / total if total > 0 else 0.0)
                for c in self.components}

    def to_json(self) -> str:
        """The stored form (the points' ``budget`` column)."""
        return json.dumps({"k": self.k, "angle_model": self.angle_model,
                           "components": {c.key: [c.value, c.u, c.sensitivity]
                                          for c in self.components}},
                          separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str, bsdf: float) -> PointBudget:
        d: dict[str, Any] = json.loads(text)
        comps = tuple(Component(k, float(v[0]), float(v[1]), float(v[2]))
                      for k, v in d["components"].items())
        return cls(float(bsdf), comps, str(d.get("angle_model", ANGLE_MEASURED)),
                   float(d.get("k", COVERAGE_K)))


def point_budget(*, s_meas: float, u_meas: float, s_dark: float, u_dark: float,
                 s_src: float, s_src_reference: float, u_src_reference: float,
                 u_src_drift: float, omega_det: float, u_omega_rel: float, theta_i: float,
                 u_linearity_rel: float, u_angle: float, angle_sensitivity_rel: float,
                 angle_model: str = ANGLE_MEASURED) -> PointBudget:
    """The budget of one point (module docstring). Signals in A; ``s_src`` is the source
    reference at the point's time (drift-corrected), ``s_src_reference`` the reference's own
    S_src − dark it was derived from (for the dark's sensitivity through S_src);
    ``angle_sensitivity_rel`` is |∂ln BSDF/∂θ| (rad⁻¹) with ``u_angle`` (rad)."""
    if not (math.isfinite(omega_det) and omega_det > 0):
        raise ValueError(f"omega_det must be positive, got {omega_det!r} sr")
    if not (math.isfinite(theta_i) and 0 <= theta_i < math.pi / 2):
        raise ValueError(f"theta_i must be in [0, 90) deg, got {math.degrees(theta_i)!r} deg")
    if s_src == 0 or s_src_reference == 0:
        raise ValueError("the source reference signal S_src is zero: measure the source first")
    scale = 1.0 / (s_src * omega_det * math.cos(theta_i))  # ∂BSDF/∂S_meas
    value = (s_meas - s_dark) * scale
    comps = (
        Component("signal", s_meas, u_meas, scale),
        # S_dark comes off the point's reading and off the source reading the reference is
        Component("dark", s_dark, u_dark, -scale + value / s_src_reference),
        Component("source_reference", s_src, u_src_reference, -value / s_src),
        Component("source_drift", s_src, u_src_drift, -value / s_src),
        Component("omega_det", omega_det, u_omega_rel * omega_det, -value / omega_det),
        Component("detector_linearity", 1.0, u_linearity_rel, value),
        Component("angle", 0.0, u_angle, abs(value) * angle_sensitivity_rel),
    )
    return PointBudget(value, comps, angle_model)
