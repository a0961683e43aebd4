"""The acquisition renews its source reference (``reference.every_min``) and carries the drift
since it in u(S_src): on the twin, whose source drifts linearly, a run with a short interval
measures the reference several times, each point's stated uncertainty covers the drift, and
the rate the references measured is the twin's."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import pytest
import yaml

from bsdf_instrument.store import RunStore
from sequences import runner
from sequences.phases import acquire


def _demo(tmp_path: Path, **reference: float) -> Path:
    d = yaml.safe_load(runner.sequence_file("demo").read_text(encoding="utf-8"))
    for ph in d["phases"]:
        if "acquire" in ph:
            ph["acquire"]["reference"] = {**ph["acquire"].get("reference", {}), **reference}
    seq = tmp_path / "demo-reref.yaml"
    seq.write_text(yaml.safe_dump(d), encoding="utf-8")
    return seq


def test_the_reference_is_renewed_and_the_drift_enters_the_uncertainty(tmp_path: Path) -> None:
    out = tmp_path / "run"
    outcome = runner.execute(runner.prepare_new(_demo(tmp_path, every_min=0.1), "csl-config1",
                                                out, seed=2), console=io.StringIO())
    events = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    refs = [e for e in events if e["event"] == "reference"]
    drifts = [e for e in events if e["event"] == "source_drift"]
    assert len(refs) >= 3 and len(drifts) == len(refs) - 1
    assert outcome.summary["references_renewed"]["acquire"] == len(drifts)
    # the twin's source drifts by 1e-4 per hour; the stated rate is the bench's, 1e-4 too, and
    # a measured one that is larger takes over
    assert all(d["rate_rel_per_h"] >= 1e-4 for d in drifts)
    with RunStore.open(out, read_only=True) as store:
        pts = store.points()
    s_src = {p.s_src for p in pts}
    assert len(s_src) >= 2  # points divided by the reference renewed before them
    within = [abs(p.bsdf - p.true_bsdf) <= 2 * p.bsdf_std for p in pts]
    assert sum(within) / len(within) >= 0.9


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t


class _Log:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def info(self, event: str, **kw: float) -> None:
        self.events.append((event, kw))


def test_the_drift_term_grows_with_the_time_since_the_reference(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock, log = _Clock(), _Log()
    ctx = type("Ctx", (), {"clock": clock, "log": log})()
    readings = iter([1.0, 1.0 + 2e-4])  # S_src rises by 2e-4 over the hour between references

    def fake_reference(ctx: object, phase: object) -> dict[str, float]:
        return {"s_src": next(readings), "s_src_std": 1e-6, "at": clock.t}

    monkeypatch.setattr(acquire, "reference_and_dark", fake_reference)
    src = acquire.SourceReference(ctx, None, every_s=3600.0, stated_rel_per_h=1e-4)
    src.measure()
    assert src.s_src_std() == pytest.approx(1e-6)
    clock.t = 1800.0
    assert not src.due()
    assert src.s_src_std() == pytest.approx(math.hypot(1e-6, 1e-4 * 0.5 / math.sqrt(3)))
    clock.t = 3600.0
    assert src.due()
    src.measure()
    assert src.rate * 3600 == pytest.approx(2e-4 / (1 + 2e-4))  # measured exceeds stated
    assert log.events[-1][0] == "source_drift" and src.renewals == 1
    clock.t = 3600.0 + 900.0
    assert src.s_src_std() == pytest.approx(
        math.hypot(1e-6, (1 + 2e-4) * src.rate * 900 / math.sqrt(3)))


def test_the_angle_term_follows_the_measured_profile() -> None:
    """u(BSDF)'s angle term: the paper's eq. 5 until a neighbour on the series is measured,
    then the measured θs slope (a flat, Lambertian profile keeps only the cos θi term)."""
    rad = math.radians
    d = 20 * math.pi / 180 / 3600
    flat, lobe = acquire.ProfileSlope(), acquire.ProfileSlope()
    first = [rad(40), 0.0, rad(30), rad(180)]
    assert flat.relative_error(first, 0.3, d, fallback=0.123) == 0.123
    assert lobe.relative_error(first, 0.3, d, fallback=0.123) == 0.123
    nxt = [rad(40), 0.0, rad(35), rad(180)]
    assert flat.relative_error(nxt, 0.3, d, 0.123) == pytest.approx(math.tan(rad(40)) * d)
    slope = math.log(0.6 / 0.3) / rad(5)
    assert lobe.relative_error(nxt, 0.6, d, 0.123) == pytest.approx(
        math.hypot(math.tan(rad(40)) * d, math.sqrt(2) * slope * d))
    other_series = [rad(40), 0.0, rad(40), rad(90)]  # another φs: no neighbour yet
    assert flat.relative_error(other_series, 0.3, d, 0.5) == 0.5
    far = [rad(40), 0.0, rad(60), rad(180)]  # 25° from the last one: not local
    assert flat.relative_error(far, 0.3, d, 0.5) == 0.5


def test_closed_loop_points_carry_their_achieved_angles(tmp_path: Path) -> None:
    """With ``fine_control: closed_loop`` each point stores the angles its kept S3 measurement
    shows (the CSV's achieved_* columns), within a few tens of arcsec of the commanded ones;
    with table fine control nothing is measured at the point and they stay empty."""
    import csv

    from bsdf_instrument.exports import export_csv

    d = yaml.safe_load(runner.sequence_file("demo").read_text(encoding="utf-8"))
    for ph in d["phases"]:
        if "acquire" in ph:
            ph["acquire"]["fine_control"] = "closed_loop"
    seq = tmp_path / "demo-loop.yaml"
    seq.write_text(yaml.safe_dump(d), encoding="utf-8")
    out = tmp_path / "loop"
    runner.execute(runner.prepare_new(seq, "csl-config1", out, seed=5), console=io.StringIO())
    with RunStore.open(out, read_only=True) as store:
        pts = store.points()
        rows = list(csv.DictReader(export_csv(store).open(encoding="utf-8")))
    assert pts and all(p.achieved is not None for p in pts)
    arcsec = math.pi / 180 / 3600
    for p in pts:
        assert abs(p.achieved[0] - p.theta_i) < 60 * arcsec  # θi: the loop's tolerance and noise
        assert abs(p.achieved[2] - p.theta_s) < 60 * arcsec
    assert {r["achieved_theta_i_deg"] != "" for r in rows} == {True}
    table = tmp_path / "table"
    runner.execute(runner.prepare_new(runner.sequence_file("demo"), "csl-config1", table,
                                      seed=5), console=io.StringIO())
    with RunStore.open(table, read_only=True) as store:
        assert all(p.achieved is None for p in store.points())
