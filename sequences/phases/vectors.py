"""V_incident and V_observation(β) in S0 (paper §4.2): from the twin's theodolite, or a file.

On the real bench these vectors come from the theodolite campaign done when the bench is aligned,
written to the bench's ``characterisation_file`` (YAML, S0 coordinates, angles in degrees)::

    incident_s0: [-1.0, 0.0, 0.0]          # from the sample towards the source
    observation_s0:
      betas_deg: [10, 20, 30, ...]           # stage angles of the table (at least 3, increasing)
      vectors: [[x, y, z], ...]              # centre → detector at each angle

The detector-SMR circle fit is then done at the file's angles, so α(β) and the axis share one
set of stage angles. On the twin (``sim`` drivers) the twin's theodolite model is used instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from drivers.errors import ConfigurationError
from sequences.phases.context import RunContext

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class Vectors:
    betas: Arr  # (K,) rad
    incident_s0: Arr  # (3,)
    observation_s0: Arr  # (K, 3)
    source: str


def _unit_rows(value: Any, shape_last: int, file: str, field: str) -> Arr:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigurationError("expected numbers", file=file, field=field, value=value) from None
    if a.shape[-1:] != (shape_last,) or not np.all(np.isfinite(a)):
        raise ConfigurationError(f"expected {shape_last}-vectors of finite numbers", file=file,
                                 field=field, value=value)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ConfigurationError("a direction vector is zero", file=file, field=field,
                                 value=value)
    return a / n


def load_characterisation_file(path: Path) -> Vectors:
    """Read and check a characterisation file (format in the module docstring)."""
    file = str(path)
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigurationError(f"cannot read the characterisation file: {exc}",
                                 file=file) from exc
    except yaml.YAMLError as exc:
        raise ConfigurationError(f"not valid YAML: {exc}", file=file) from exc
    if not isinstance(data, dict):
        raise ConfigurationError("expected a mapping with incident_s0 and observation_s0",
                                 file=file)
    for key in data:
        if key not in ("incident_s0", "observation_s0"):
            raise ConfigurationError("unknown key", file=file, field=str(key), value=data[key],
                                     hint="keys are incident_s0 and observation_s0")
    if "incident_s0" not in data or "observation_s0" not in data:
        raise ConfigurationError("needs incident_s0 and observation_s0", file=file)
    inc = _unit_rows(data["incident_s0"], 3, file, "incident_s0")
    obs = data["observation_s0"]
    if not isinstance(obs, dict) or set(obs) != {"betas_deg", "vectors"}:
        raise ConfigurationError("expected {betas_deg: [...], vectors: [[x, y, z], ...]}",
                                 file=file, field="observation_s0", value=obs)
    betas = np.radians(np.asarray(obs["betas_deg"], float))
    vecs = _unit_rows(obs["vectors"], 3, file, "observation_s0.vectors")
    if betas.ndim != 1 or betas.size < 3 or np.any(np.diff(betas) <= 0):
        raise ConfigurationError("needs at least 3 increasing stage angles", file=file,
                                 field="observation_s0.betas_deg", value=obs["betas_deg"])
    if vecs.shape != (betas.size, 3):
        raise ConfigurationError(f"needs one vector per angle ({betas.size})", file=file,
                                 field="observation_s0.vectors", value=obs["vectors"])
    return Vectors(betas, inc, vecs, f"file {file}")


def theodolite_vectors(ctx: RunContext, betas: Arr) -> Vectors:
    """The vectors for this bench: the twin's theodolite at ``betas``, or the bench's file."""
    twin = ctx.twin
    if twin is not None and hasattr(twin, "theodolite_vectors"):
        inc, obs = twin.theodolite_vectors(betas)
        return Vectors(np.asarray(betas, float), np.asarray(inc, float),
                       np.asarray(obs, float), "twin theodolite")
    path = ctx.bench.characterisation_file
    if path is None:
        raise ConfigurationError(
            "no V_incident / V_observation(β) for this bench", file=str(ctx.bench.path),
            field="characterisation_file",
            hint="name the theodolite characterisation file (docs/sequencer.md shows its format)")
    return load_characterisation_file(Path(path))
