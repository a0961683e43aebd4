"""Pieces of the phases that need no bench: the characterisation file, the neighbour term of the
control error, the progress bar, the scaled clock."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bsdf_instrument.compensation import CompensationTable
from drivers.clock import ScaledClock
from drivers.errors import ConfigurationError
from sequences.phases.acquire import neighbour_error_rad
from sequences.phases.vectors import load_characterisation_file
from sequences.progress import ProgressBar, format_duration

GOOD = """\
incident_s0: [-2.0, 0.0, 0.0]
observation_s0:
  betas_deg: [10, 20, 30]
  vectors: [[-1, 0.17, 0], [-1, 0.36, 0], [-1, 0.58, 0]]
"""


def test_characterisation_file_is_read_in_s0_and_normalised(tmp_path: Path) -> None:
    p = tmp_path / "vectors.yaml"
    p.write_text(GOOD)
    v = load_characterisation_file(p)
    np.testing.assert_allclose(v.incident_s0, [-1, 0, 0])
    np.testing.assert_allclose(np.linalg.norm(v.observation_s0, axis=1), 1)
    np.testing.assert_allclose(v.betas, np.radians([10, 20, 30]))


@pytest.mark.parametrize(("text", "field"), [
    (GOOD.replace("incident_s0", "incidnet_s0"), "incidnet_s0"),
    (GOOD.replace("[10, 20, 30]", "[10, 30, 20]"), "observation_s0.betas_deg"),
    (GOOD.replace(", [-1, 0.58, 0]]", "]"), "observation_s0.vectors"),
    (GOOD.replace("[-2.0, 0.0, 0.0]", "[0, 0, 0]"), "incident_s0"),
])
def test_bad_characterisation_file_names_the_field(tmp_path: Path, text: str, field: str) -> None:
    p = tmp_path / "vectors.yaml"
    p.write_text(text)
    with pytest.raises(ConfigurationError) as err:
        load_characterisation_file(p)
    assert err.value.field == field and str(p) in str(err.value)


def test_neighbour_term_grows_with_distance_to_the_nearest_calibrated_field() -> None:
    fields = np.radians([[0, 0, 30, 180], [40, 0, 30, 180]])
    step = 200 * math.pi / 180 / 3600  # corrections differ by 200" between the two fields
    r = np.stack([np.eye(3), Rotation.from_rotvec([step, 0, 0]).as_matrix()])
    table = CompensationTable(fields, r, np.zeros((2, 3)))
    query = np.radians([[0, 0, 30, 180], [10, 0, 30, 180], [20, 0, 30, 180]])
    extra, rate = neighbour_error_rad(table, query)
    assert extra[0] == pytest.approx(0, abs=1e-12)
    assert 0 < extra[1] < extra[2] <= step * 0.6
    assert rate > 0
    zeros, _ = neighbour_error_rad(None, query)
    assert np.all(zeros == 0)


def test_progress_bar_prints_tenths_off_a_terminal_with_an_eta() -> None:
    t = [0.0]
    out = io.StringIO()
    bar = ProgressBar("acquire", 20, stream=out, now=lambda: t[0], done=5)
    for _ in range(15):
        t[0] += 2.0
        bar.advance()
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("[acquire]") and "5/20" in lines[0] and "ETA --:--" in lines[0]
    assert lines[-1].endswith("20/20 100% ETA 0:00") and len(lines) <= 11
    assert format_duration(3725) == "1:02:05" and format_duration(65) == "1:05"


def test_scaled_clock_advances_virtual_time_exactly() -> None:
    c = ScaledClock(1e-4, epoch=1000.0)
    c.sleep(2.5)
    c.sleep(-1)
    assert c.monotonic() == 2.5 and c.time() == 1002.5
    with pytest.raises(ValueError, match="positive"):
        ScaledClock(0)
