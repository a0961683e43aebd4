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
    # the twin's source drifts by 1e-4 per hour, the bench's stated rate: each measured slope
    # is the twin's within its 3σ, and none is taken for a source less stable than stated
    for d in drifts:
        assert abs(d["rate_rel_per_h"] - 1e-4) <= 3 * d["rate_u_rel_per_h"]
    assert not [e for e in events if e["event"] == "source_drift_above_stated"]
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

    warning = info


def test_the_drift_is_bounded_then_measured_and_corrected(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Before a second reference u(S_src) carries the stated rate (rectangular, unknown sign)
    and S_src is the reference; after it S_src follows the measured slope, u(S_src) carries
    the slope's uncertainty and, until a third reference shows how steady the slope is, the
    larger of the stated and the measured rate; after the third, the change of the slope."""
    clock, log = _Clock(), _Log()
    ctx = type("Ctx", (), {"clock": clock, "log": log})()
    # S_src rises by 2e-4 over the first hour between references, by 3e-4 over the second
    readings = iter([1.0, 1.0 + 2e-4, (1.0 + 2e-4) * (1.0 + 3e-4)])

    def fake_reference(ctx: object, phase: object) -> dict[str, float]:
        return {"s_src": next(readings), "s_src_std": 1e-6, "at": clock.t}

    monkeypatch.setattr(acquire, "reference_and_dark", fake_reference)
    src = acquire.SourceReference(ctx, None, every_s=3600.0, stated_rel_per_h=1e-4)
    src.measure()
    assert src.s_src() == (1.0, pytest.approx(1e-6))
    clock.t = 1800.0
    assert not src.due()
    value, std = src.s_src()
    assert value == 1.0  # nothing measured the drift yet: the reference as it is
    assert std == pytest.approx(math.hypot(1e-6, 1e-4 * 0.5 / math.sqrt(3)))
    clock.t = 3600.0
    assert src.due()
    src.measure()
    slope = 2e-4 / 3600.0
    assert src.slope == pytest.approx(slope)
    assert src.rate == pytest.approx(slope)  # the measured rate exceeds the stated one
    assert [e for e, _ in log.events] == ["source_drift", "source_drift_above_stated"]
    assert src.renewals == 1
    clock.t = 3600.0 + 900.0
    s1 = 1.0 + 2e-4
    value, std = src.s_src()
    assert value == pytest.approx(s1 * (1.0 + slope * 900.0), rel=1e-12)
    u_slope = math.hypot(1e-6, 1e-6) / (s1 * 3600.0)
    assert std == pytest.approx(math.hypot(1e-6, s1 * u_slope * 900.0,
                                           s1 * slope * 900.0 / math.sqrt(3)))
    clock.t = 7200.0
    src.measure()
    slope2 = 3e-4 / 3600.0
    assert src.slope == pytest.approx(slope2)
    assert src.slope_change == pytest.approx(slope2 - slope)
    clock.t = 7200.0 + 900.0
    s2 = s1 * (1.0 + 3e-4)
    value, std = src.s_src()
    assert value == pytest.approx(s2 * (1.0 + slope2 * 900.0), rel=1e-12)
    assert std == pytest.approx(math.hypot(1e-6, s2 * math.hypot(1e-6, 1e-6) / (s2 * 3600.0)
                                           * 900.0, s2 * (slope2 - slope) * 900.0
                                           / math.sqrt(3)))


def test_the_angle_term_follows_the_measured_profile() -> None:
    """u(BSDF)'s angle sensitivity: the paper's eq. 5 (Lambertian) until a neighbour on the
    series is measured, then the measured θs slope (a flat, Lambertian profile keeps only the
    cos θi term)."""
    from bsdf_instrument.uncertainty import ANGLE_LAMBERTIAN, ANGLE_MEASURED

    rad = math.radians
    flat, lobe = acquire.ProfileSlope(), acquire.ProfileSlope()
    first = [rad(40), 0.0, rad(30), rad(180)]
    eq5 = math.hypot(math.tan(rad(40)), math.tan(rad(30)))
    assert flat.sensitivity(first, 0.3) == pytest.approx((eq5, ANGLE_LAMBERTIAN))
    assert lobe.sensitivity(first, 0.3) == pytest.approx((eq5, ANGLE_LAMBERTIAN))
    nxt = [rad(40), 0.0, rad(35), rad(180)]
    assert flat.sensitivity(nxt, 0.3) == pytest.approx((math.tan(rad(40)), ANGLE_MEASURED))
    slope = math.log(0.6 / 0.3) / rad(5)
    assert lobe.sensitivity(nxt, 0.6)[0] == pytest.approx(
        math.hypot(math.tan(rad(40)), math.sqrt(2) * slope))
    other_series = [rad(40), 0.0, rad(40), rad(90)]  # another φs: no neighbour yet
    assert flat.sensitivity(other_series, 0.3)[1] == ANGLE_LAMBERTIAN
    far = [rad(40), 0.0, rad(60), rad(180)]  # 25° from the last one: not local
    assert flat.sensitivity(far, 0.3)[1] == ANGLE_LAMBERTIAN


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


def test_a_slope_within_the_references_noise_is_not_corrected_for(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Two references that differ by less than twice their combined noise have not measured
    a drift: S_src stays the last reference and u(S_src) the bound at the larger rate."""
    clock, log = _Clock(), _Log()
    ctx = type("Ctx", (), {"clock": clock, "log": log})()
    readings = iter([1.0, 1.0 + 1e-6])  # 1e-6 apart, each with 1σ = 1e-6

    def fake_reference(ctx: object, phase: object) -> dict[str, float]:
        return {"s_src": next(readings), "s_src_std": 1e-6, "at": clock.t}

    monkeypatch.setattr(acquire, "reference_and_dark", fake_reference)
    src = acquire.SourceReference(ctx, None, every_s=60.0, stated_rel_per_h=1e-4)
    src.measure()
    clock.t = 60.0
    src.measure()
    clock.t = 90.0
    value, std = src.s_src()
    assert value == 1.0 + 1e-6
    assert std == pytest.approx(math.hypot(1e-6, (1.0 + 1e-6) * src.rate * 30 / math.sqrt(3)))
    assert src.rate == pytest.approx(max(1e-4 / 3600, 1e-6 / (1.0 + 1e-6) / 60))
    assert [e for e, _ in log.events] == ["source_drift"]
