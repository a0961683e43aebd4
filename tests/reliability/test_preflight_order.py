"""The preflight checks acquire's moves in the order the phase will make them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.dryrun import nominal_characterisation
from sequences.preflight import preflight, sequence_commands
from sim.resources import packaged_bench

SEQUENCE = """\
name: order-check
sample: {{id: X, orientation_mark: notch}}
operator: test
phases:
  - characterise: {{}}
  - acquire:
      grid: {{theta_i_deg: [0, 30, 60], phi_i_deg: [0], theta_s_deg: [15, 45, 75],
             phi_s_deg: [0, 180]}}
      calibration: none
      order: {order}
"""


def _acquire_indices(tmp_path: Path, order: str) -> tuple[np.ndarray, object]:
    path = tmp_path / f"{order}.yaml"
    path.write_text(SEQUENCE.format(order=order))
    bench = load_bench(packaged_bench("csl-config1"))
    seq = load_sequence(path)
    char = nominal_characterisation(bench.geometry)
    _counts, chunks, early = sequence_commands(bench, seq, char)
    assert not early
    acquire = [c for c in chunks if c.fields is not None]
    assert len(acquire) == 1
    return acquire[0].index, preflight(bench, seq)


def test_file_order_is_checked_in_file_order(tmp_path: Path) -> None:
    idx, report = _acquire_indices(tmp_path, "file")
    np.testing.assert_array_equal(idx, np.arange(len(idx)))
    # in file order φs flips between 0 and 180 at every θs: the arm sweeps through the holder
    acquire = next(p for p in report.phases if p.name == "acquire")
    assert acquire.by_kind.get("keep_out", 0) > 0


def test_motion_order_is_checked_in_the_visiting_order(tmp_path: Path) -> None:
    idx, report = _acquire_indices(tmp_path, "motion")
    assert sorted(idx.tolist()) == list(range(len(idx)))
    assert idx.tolist() != list(range(len(idx)))
    assert report.ok, report.text()
