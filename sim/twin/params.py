"""Every physical parameter of the bench twin, named, documented and with its unit in its name.

A parameter is addressed by a dotted name ``<group>.<field>`` (``tracker.sigma_m``,
``robot.repeat_rot_arcsec``...). Profiles (the ``twin:`` section of a bench file) give values by
group; ``with_overrides({"tracker.sigma_m": 5e-6})`` returns a new set. Units are the suffix of the
name (``_m`` metres, ``_arcsec`` arcseconds, ``_deg`` degrees, ``_a`` amperes, ``_s`` seconds,
``_rel`` a fraction); everything is converted to SI where it is used, never here.

Random parts (as-built offsets, the robot's systematic error field, every noise) are drawn from
``seed`` through independent :class:`numpy.random.SeedSequence` streams, so changing one noise
does not reshuffle the others.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.errors import ConfigurationError


def _p(default: Any, unit: str, doc: str) -> Any:
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True)
class TrackerParams:
    """Laser tracker (paper §4.1: A = 10 µm interferometric, 20 µm time of flight)."""

    sigma_m: float = _p(10e-6, "m", "1σ per coordinate of each SMR measurement (A, IFM mode)")
    tof_sigma_m: float = _p(20e-6, "m", "1σ per coordinate in time-of-flight mode (A*)")
    beam_break_prob: float = _p(0.0, "1", "probability that one SMR measurement loses the beam")
    measure_time_s: float = _p(1.5, "s", "time to point, lock and average one SMR")


@dataclass(frozen=True)
class RobotParams:
    """Robot arm: smooth pose-dependent systematic error plus a non-repeatable error per move.

    The systematic error is a sum of ``systematic_terms`` sinusoids of the commanded flange pose
    (its rotation matrix entries and its position), with seeded amplitudes, wave vectors and
    phases, rescaled so the RMS of its components over the workspace (the flange poses of
    ``workspace_fields`` seeded BSDF fields with θ up to ``workspace_theta_max_deg``) equals
    ``systematic_rot_arcsec`` / ``systematic_pos_m``. It acts on the left (in S1 axes).
    """

    systematic_rot_arcsec: float = _p(390.0, "arcsec",
                                      "RMS of the systematic rotation error components over the "
                                      "workspace (paper Table 2: ~390\")")
    systematic_pos_m: float = _p(300e-6, "m", "RMS of the systematic translation error components")
    systematic_terms: int = _p(8, "1", "number of sinusoids in the systematic error field")
    systematic_wavenumber: float = _p(1.5, "1/rad",
                                      "typical wave number of the field per unit of rotation "
                                      "(a few cycles over the workspace: smooth)")
    systematic_wavenumber_per_m: float = _p(2.0, "1/m", "typical wave number per metre of travel")
    repeat_rot_arcsec: float = _p(7.7, "arcsec",
                                  "1σ of each component of the non-repeatable rotation drawn at "
                                  "every move (chosen from Table 2, see docs/twin.md)")
    repeat_pos_m: float = _p(20e-6, "m", "1σ of each component of the non-repeatable translation")
    angular_speed_deg_s: float = _p(20.0, "deg/s", "wrist angular speed (time model)")
    linear_speed_m_s: float = _p(0.25, "m/s", "tool linear speed (time model)")
    settle_s: float = _p(1.0, "s", "settling time after each move")
    workspace_fields: int = _p(2048, "1", "number of seeded fields defining the workspace")
    workspace_theta_max_deg: float = _p(75.0, "deg", "largest θi, θs of the workspace fields")
    park_translation_m: tuple[float, float, float] = _p(
        (0.0, 0.0, 0.6), "m", "flange park pose offset from home in S1 (sample out of the beam)")
    park_tolerance_m: float = _p(0.05, "m", "a flange within this of the park pose is 'parked'")


@dataclass(frozen=True)
class FramesParams:
    """As-built offsets of the frames from their nominal placements (1σ per component)."""

    s0_rot_arcsec: float = _p(600.0, "arcsec", "S0 in the tracker vs the approximate nominal")
    s0_pos_m: float = _p(5e-3, "m", "S0 origin in the tracker vs nominal")
    s1_rot_arcsec: float = _p(120.0, "arcsec", "robot base S1 in S0 vs nominal")
    s1_pos_m: float = _p(1e-3, "m", "robot base S1 origin vs nominal")
    tool_rot_arcsec: float = _p(60.0, "arcsec", "sample S3 on the flange (tool) vs nominal")
    tool_pos_m: float = _p(5e-4, "m", "sample S3 origin on the flange vs nominal")
    smr_layout_sigma_m: float = _p(0.0, "m",
                                   "1σ per coordinate of each SMR's true position vs its nominal "
                                   "layout coordinate (0: SMRs define their frame exactly)")


@dataclass(frozen=True)
class DetectorParams:
    """Detector block on its rotation stage."""

    axis_tilt_arcsec: float = _p(30.0, "arcsec", "tilt of the true rotation axis vs nominal")
    wobble_arcsec: float = _p(5.0, "arcsec",
                              "amplitude of the block's tilt out of the rotation plane, varying "
                              "as sin(β + wobble_phase_deg)")
    wobble_phase_deg: float = _p(30.0, "deg", "phase of the wobble")
    centre_offset_m: float = _p(1e-4, "m", "1σ per component of the true centre vs nominal")
    beta_offset_arcsec: float = _p(20.0, "arcsec", "stage encoder zero vs the true β = 0")
    distance_m: float = _p(0.8, "m", "distance from the rotation centre to the pin-hole")
    acceptance_deg: float = _p(0.5, "deg", "half-angle within which the detector sees the beam")
    speed_deg_s: float = _p(10.0, "deg/s", "stage speed (time model)")
    settle_s: float = _p(0.2, "s", "stage settling time")


@dataclass(frozen=True)
class TheodoliteParams:
    """Theodolite used to characterise V_incident and V_observation(β) (paper §4.2)."""

    sigma_arcsec: float = _p(3.0, "arcsec", "ε_theo, 1σ of each pointing/autocollimation angle")
    distance_m: float = _p(2.0, "m", "theodolite to the rotation-centre SMR (l)")
    mirror_distance_m: float = _p(2.0, "m", "SMR to its image through the mirror (L)")


@dataclass(frozen=True)
class SourceParams:
    """Quasi-collimated source, as the radiometer sees it through the detector pupil."""

    signal_a: float = _p(1e-4, "A", "S_src: detector current looking straight into the beam")
    noise_rel: float = _p(1e-5, "1", "1σ relative fluctuation of the source per reading")
    drift_rel_per_h: float = _p(1e-4, "1/h", "linear relative drift of the source power")
    incident_tilt_arcsec: float = _p(20.0, "arcsec",
                                     "1σ per component of the true beam direction vs nominal")


@dataclass(frozen=True)
class SampleParams:
    """The sample (diffuser) and its SMRs."""

    smr_spacing_m: float = _p(0.6, "m",
                              "spacing L of the sample SMRs: side of the square (or legs of the "
                              "right triangle) they sit on")
    smr_layout: str = _p("square", "",
                         "'square' (4 SMRs at the corners of an L×L square) or 'triangle' "
                         "(origin, +X and +Y at L: the paper's three-point construction)")
    model: str = _p("lambertian", "", "'lambertian' (ρ/π) or 'lambertian_lobe' (plus a lobe)")
    reflectance: float = _p(0.98, "1", "ρ of the Lambertian part")
    lobe_peak_sr: float = _p(0.5, "1/sr", "peak BSDF of the specular lobe")
    lobe_width_deg: float = _p(10.0, "deg", "1σ angular width of the lobe about the mirror dir.")


@dataclass(frozen=True)
class RadiometerParams:
    """Picoammeter reading the detector (Keithley 6485-like ranges)."""

    ranges_a: tuple[float, ...] = _p((2e-9, 2e-8, 2e-7, 2e-6, 2e-5, 2e-4, 2e-3, 2e-2), "A",
                                     "full-scale current ranges")
    overrange_rel: float = _p(1.05, "1", "a reading above this fraction of its range overflows")
    noise_floor_a: float = _p(2e-14, "A", "1σ input noise at NPLC 1, independent of range")
    noise_of_range_rel: float = _p(2e-6, "1", "1σ noise per reading at NPLC 1, of the range")
    dark_a: float = _p(5e-13, "A", "detector dark current (in every reading)")
    offset_a: float = _p(2e-12, "A", "input offset removed by zero correction")
    line_frequency_hz: float = _p(50.0, "Hz", "power-line frequency (integration time model)")
    overhead_s: float = _p(0.01, "s", "per-reading overhead")


_GROUPS: dict[str, type] = {
    "tracker": TrackerParams,
    "robot": RobotParams,
    "frames": FramesParams,
    "detector": DetectorParams,
    "theodolite": TheodoliteParams,
    "source": SourceParams,
    "sample": SampleParams,
    "radiometer": RadiometerParams,
}


@dataclass(frozen=True)
class TwinParams:
    """All groups plus the master ``seed``."""

    seed: int = 20190624
    tracker: TrackerParams = field(default_factory=TrackerParams)
    robot: RobotParams = field(default_factory=RobotParams)
    frames: FramesParams = field(default_factory=FramesParams)
    detector: DetectorParams = field(default_factory=DetectorParams)
    theodolite: TheodoliteParams = field(default_factory=TheodoliteParams)
    source: SourceParams = field(default_factory=SourceParams)
    sample: SampleParams = field(default_factory=SampleParams)
    radiometer: RadiometerParams = field(default_factory=RadiometerParams)

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, *, file: str | None = None) -> TwinParams:
        """From a profile's ``twin:`` section: ``{seed: 1, tracker: {sigma_m: 1e-5}, ...}``."""
        flat: dict[str, Any] = {}
        for key, value in (data or {}).items():
            if key == "seed":
                flat["seed"] = value
            elif key in _GROUPS:
                if not isinstance(value, Mapping):
                    raise ConfigurationError("must be a mapping of parameters", file=file,
                                             field=f"twin.{key}", value=value)
                for sub, v in value.items():
                    flat[f"{key}.{sub}"] = v
            else:
                raise ConfigurationError(
                    "unknown twin parameter group", file=file, field=f"twin.{key}", value=key,
                    hint=f"groups are seed, {', '.join(_GROUPS)}")
        return cls().with_overrides(flat, file=file)

    def with_overrides(self, overrides: Mapping[str, Any], *, file: str | None = None
                       ) -> TwinParams:
        """A copy with dotted-name values replaced (``{"tracker.sigma_m": 5e-6}``)."""
        groups = {name: getattr(self, name) for name in _GROUPS}
        seed = self.seed
        for key, raw in overrides.items():
            if key == "seed":
                seed = _coerce(int, raw, key, file)
                if seed < 0:
                    raise ConfigurationError("the twin seed must be a non-negative integer",
                                             file=file, field="twin.seed", value=raw)
                continue
            group, _, name = key.partition(".")
            if group not in _GROUPS or not name:
                raise ConfigurationError("unknown twin parameter", file=file, field=key,
                                         value=raw, hint="see `bsdf-bench validate --help` or "
                                         "docs/twin.md for the names")
            fields = {f.name: f for f in dataclasses.fields(_GROUPS[group])}
            if name not in fields:
                raise ConfigurationError(
                    f"unknown parameter of twin group {group!r}", file=file, field=key,
                    value=raw, hint=f"known: {', '.join(fields)}")
            default = getattr(_GROUPS[group](), name)
            value = _coerce(type(default), raw, key, file)
            groups[group] = dataclasses.replace(groups[group], **{name: value})
        out = TwinParams(seed=seed, **groups)
        out.check(file=file)
        return out

    def check(self, *, file: str | None = None) -> None:
        """Refuse physically meaningless values (negative noise, probabilities outside [0, 1])."""
        for name, value, unit, _ in self.describe():
            if isinstance(value, float) and value < 0 and name != "seed":
                raise ConfigurationError(f"must be >= 0 {unit}", file=file, field=name,
                                         value=value)
            if isinstance(value, int) and not isinstance(value, bool) and name != "seed" \
                    and value < 1:
                raise ConfigurationError("must be an integer >= 1", file=file, field=name,
                                         value=value)
        park = self.robot.park_translation_m
        if len(park) != 3:
            raise ConfigurationError("must be 3 numbers [x, y, z] m", file=file,
                                     field="robot.park_translation_m", value=list(park))
        ranges = self.radiometer.ranges_a
        if not ranges or any(not r > 0 for r in ranges) or any(
                b <= a for a, b in itertools.pairwise(ranges)):
            raise ConfigurationError("must be positive ranges in increasing order (A)", file=file,
                                     field="radiometer.ranges_a", value=list(ranges))
        prob = self.tracker.beam_break_prob
        if not 0.0 <= prob < 1.0:
            raise ConfigurationError("must be in [0, 1)", file=file,
                                     field="tracker.beam_break_prob", value=prob)
        for name, val in (("sample.smr_spacing_m", self.sample.smr_spacing_m),
                          ("tracker.measure_time_s", self.tracker.measure_time_s + 1.0),
                          ("detector.distance_m", self.detector.distance_m),
                          ("source.signal_a", self.source.signal_a)):
            if not val > 0:
                raise ConfigurationError("must be > 0", file=file, field=name, value=val)
        if self.sample.smr_layout not in ("square", "triangle"):
            raise ConfigurationError("must be 'square' or 'triangle'", file=file,
                                     field="sample.smr_layout", value=self.sample.smr_layout)
        if self.sample.model not in ("lambertian", "lambertian_lobe"):
            raise ConfigurationError("must be 'lambertian' or 'lambertian_lobe'", file=file,
                                     field="sample.model", value=self.sample.model)

    # -- documentation -------------------------------------------------------------------------
    def describe(self) -> Iterator[tuple[str, Any, str, str]]:
        """(dotted name, value, unit, meaning) of every parameter."""
        yield "seed", self.seed, "", "master seed of every random stream of the twin"
        for group in _GROUPS:
            obj = getattr(self, group)
            for f in dataclasses.fields(obj):
                yield f"{group}.{f.name}", getattr(obj, f.name), f.metadata["unit"], \
                    f.metadata["doc"]


def parameter_names() -> list[str]:
    """Every dotted parameter name."""
    return [name for name, *_ in TwinParams().describe()]


def _coerce(kind: type, raw: Any, key: str, file: str | None) -> Any:
    """Parse ``raw`` (from YAML or a ``--set KEY=VALUE`` string) as ``kind``."""
    try:
        if kind is tuple:
            if isinstance(raw, str):
                raw = [p for p in raw.strip("[]() ").split(",") if p.strip()]
            return tuple(float(v) for v in raw)
        if kind is bool:
            if isinstance(raw, str):
                return raw.strip().lower() in ("1", "true", "yes", "on")
            return bool(raw)
        if kind is int:
            if isinstance(raw, float) and not raw.is_integer():
                raise ValueError(raw)
            return int(float(raw)) if isinstance(raw, str) else int(raw)
        if kind is float:
            v = float(raw)
            if v != v or v in (float("inf"), float("-inf")):
                raise ValueError(raw)
            return v
        return str(raw)
    except (TypeError, ValueError) as exc:
        raise ConfigurationError(f"expected a {kind.__name__}, got {raw!r}", file=file, field=key,
                                 value=raw) from exc
