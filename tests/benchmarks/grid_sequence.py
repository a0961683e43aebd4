"""The θi × θs grid sequence the memory and preflight benchmarks measure (one writer, so both
time the same kind of run): a characterise phase, then an acquire over θi 0–60°, θs 15–75°,
φs 180°, one reading, no calibration."""

from __future__ import annotations

from pathlib import Path


def write_grid_sequence(folder: str | Path, n_ti: int, n_ts: int, name: str) -> Path:
    """``folder/seq.yaml``: ``n_ti`` × ``n_ts`` fields; returns its path."""
    seq = Path(folder) / "seq.yaml"
    seq.write_text(f"""name: {name}
sample: {{id: X}}
phases:
  - characterise: {{}}
  - acquire:
      grid: {{theta_i_deg: {{start: 0, stop: 60, step: {60 / (n_ti - 1)!r}}},
             theta_s_deg: {{start: 15, stop: 75, step: {60 / (n_ts - 1)!r}}}, phi_s_deg: [180]}}
      calibration: none
      samples: 1
""")
    return seq
