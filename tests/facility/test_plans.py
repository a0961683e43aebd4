"""The BSDF field plan on the twin measures what the acquire phase measures for that field."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

EXTRA = "the bluesky extra is not installed (pip install '.[bluesky]')"
pytest.importorskip("bluesky", reason=EXTRA)
pytest.importorskip("ophyd_async", reason=EXTRA)

from bsdf_instrument.facility.devices import BenchSession  # noqa: E402
from bsdf_instrument.facility.plans import bsdf_field_plan  # noqa: E402
from bsdf_instrument.store import RunStore  # noqa: E402

from .facility_helpers import connected, documents  # noqa: E402

SEQUENCE = Path(__file__).with_name("field-run.yaml")


@pytest.fixture(scope="module")
def field_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A twin run: characterise, calibrate 3 fields, acquire 2 (one calibrated, one not)."""
    import contextlib
    import io

    from bsdf_instrument.cli.main import main

    out = tmp_path_factory.mktemp("facility") / "run"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", str(SEQUENCE), "--out", str(out), "--seed", "5", "--quiet"]) == 0
    return out


def test_field_plan_gives_the_acquire_phases_bsdf(RE, field_run) -> None:
    with RunStore.open(field_run, read_only=True) as store:
        points = store.points("acquire")
    assert len(points) == 2
    session = BenchSession.from_run(field_run)  # the run's bench, twin seed, table, frames
    session.connect()
    try:
        devices = connected(session)
        for p in points:
            field = [math.degrees(v) for v in (p.theta_i, p.phi_i, p.theta_s, p.phi_s)]
            result, docs = documents(RE, bsdf_field_plan(devices, field, samples=10,
                                                         dark_samples=20,
                                                         reference_samples=20))
            got = result.plan_result
            # the same planning path: the same β and the same error budget, bit for bit
            assert got.beta == p.beta
            assert got.orientation_error == p.orientation_error
            # the same BSDF within the two measurements' stated noise (another twin draw)
            z = (got.bsdf - p.bsdf) / math.hypot(got.bsdf_std, p.bsdf_std)
            assert abs(z) < 4, (field, got.bsdf, p.bsdf)
            assert got.bsdf_std == pytest.approx(p.bsdf_std, rel=0.5)
            assert got.true_bsdf == pytest.approx(p.true_bsdf, rel=1e-9)
            streams = {d["name"] for n, d in docs if n == "descriptor"}
            assert streams == {"dark", "reference", "primary", "bsdf"}
            bsdf_event = [d for n, d in docs if n == "event"][-1]
            assert bsdf_event["data"]["bsdf-bsdf"] == got.bsdf
            start = docs[0][1]
            assert start["plan_name"] == "bsdf_field_plan" and start["field_deg"] == field
            assert docs[-1][1]["exit_status"] == "success"
    finally:
        session.close()
