"""The four roles as ophyd-async devices: a bluesky scan on the twin reports the twin's values,
and every move through a device passes the run's motion guard."""

from __future__ import annotations

import math

import numpy as np
import pytest

EXTRA = "the bluesky extra is not installed (pip install '.[bluesky]')"
pytest.importorskip("bluesky", reason=EXTRA)
pytest.importorskip("ophyd_async", reason=EXTRA)

import bluesky.plan_stubs as bps  # noqa: E402
import bluesky.plans as bp  # noqa: E402
from bluesky.run_engine import call_in_bluesky_event_loop  # noqa: E402
from bluesky.utils import FailedStatus  # noqa: E402

from bsdf_instrument.facility.devices import BenchSession, FlangeTarget  # noqa: E402
from drivers.errors import LimitViolation  # noqa: E402

from .facility_helpers import connected, documents  # noqa: E402

SEED = 11


@pytest.fixture
def session():  # type: ignore[no-untyped-def]
    s = BenchSession.from_bench(None, seed=SEED)  # the twin, csl-config1
    s.connect()
    yield s
    s.close()


def test_scan_over_the_stage_yields_the_twins_readings(RE, session) -> None:
    devices = connected(session)
    _, docs = documents(RE, bp.scan([devices.radiometer], devices.stage, -20.0, 20.0, 5))
    names = [n for n, _ in docs]
    assert names[0] == "start" and names[1] == "descriptor" and names[-1] == "stop"
    assert names.count("event") == 5
    start, stop = docs[0][1], docs[-1][1]
    assert start["plan_name"] == "scan" and list(start["motors"]) == ["stage"]
    assert stop["exit_status"] == "success" and stop["num_events"] == {"primary": 5}
    keys = docs[1][1]["data_keys"]
    assert keys["stage-beta"]["units"] == "deg" and keys["radiometer-current"]["units"] == "A"
    events = [d for n, d in docs if n == "event"]

    # the same twin (same seed) driven through its back ends directly, in the same order
    twin = BenchSession.from_bench(None, seed=SEED)
    twin.connect()
    try:
        stage, radiometer = twin.instrument("stage"), twin.instrument("radiometer")
        radiometer.configure(range_a=None, nplc=1.0)  # staging: acquire's set-up
        radiometer.zero_correct()
        for ev, beta in zip(events, np.linspace(-20.0, 20.0, 5), strict=True):
            stage.move_to(math.radians(beta))
            r = radiometer.read(10)
            assert ev["data"]["stage-beta"] == math.degrees(stage.position())
            assert ev["data"]["radiometer-current"] == r.mean
            assert ev["data"]["radiometer-current_sem"] == r.std / math.sqrt(r.n)
            assert ev["data"]["radiometer-bench_time"] == r.time
    finally:
        twin.close()


def test_a_stage_move_outside_the_limits_is_refused_by_the_guard(RE, session) -> None:
    devices = connected(session)
    RE(bps.mv(devices.stage, 30.0))
    limit = math.degrees(session.bench.safety_limits.beta_max_rad)  # 175 deg on csl-config1
    target = limit + 3.0  # within the twin stage's own travel (185 deg): only our guard refuses
    with pytest.raises(FailedStatus) as info:
        RE(bps.mv(devices.stage, target))
    assert isinstance(info.value.__cause__, LimitViolation)
    assert "stage soft limit" in str(info.value.__cause__)
    assert math.degrees(session.twin.beta_cmd) == pytest.approx(30.0, abs=1e-12)  # not moved

    async def awaited() -> None:  # the status itself fails with our error
        await devices.stage.set(target)

    with pytest.raises(LimitViolation):
        call_in_bluesky_event_loop(awaited())


def test_a_robot_move_outside_the_workspace_or_correction_bound_is_refused(
        RE, session) -> None:
    devices = connected(session)
    before = session.twin.flange_cmd
    home = session.bench.geometry.home
    box = session.bench.safety_limits.workspace_box_s1
    outside = np.array(home.origin, float).copy()
    outside[0] = float(box.hi[0]) + 0.05
    with pytest.raises(FailedStatus) as info:
        RE(bps.mv(devices.robot, FlangeTarget(home.rotation, outside)))
    assert isinstance(info.value.__cause__, LimitViolation)
    big = (np.eye(3), np.array([0.05, 0.0, 0.0]))  # 50 mm: beyond the 10 mm bound
    with pytest.raises(FailedStatus) as info:
        RE(bps.mv(devices.robot, FlangeTarget(home.rotation, home.origin, big)))
    assert "correction" in str(info.value.__cause__)
    after = session.twin.flange_cmd
    np.testing.assert_array_equal(after.origin, before.origin)
    np.testing.assert_array_equal(after.rotation, before.rotation)


def test_robot_moves_and_reads_back_through_the_device(RE, session) -> None:
    devices = connected(session)
    home = session.bench.geometry.home
    target = np.array(home.origin, float) + np.array([0.0, 0.0, 0.05])
    RE(bps.mv(devices.robot, FlangeTarget(home.rotation, target)))
    reading = RE(bps.rd(devices.robot.translation)).plan_result
    np.testing.assert_allclose(reading, target, atol=1e-12)
    np.testing.assert_allclose(session.twin.flange_cmd.origin, target, atol=1e-12)


def test_tracker_reads_the_sample_smrs(RE, session) -> None:
    devices = connected(session)
    _, docs = documents(RE, bp.count([devices.tracker]))
    event = next(d for n, d in docs if n == "event")
    twin = session.twin
    sigma = twin.params.tracker.sigma_m
    for target in devices.tracker.targets:
        got = np.asarray(event["data"][f"tracker-{target.replace('-', '_')}"])
        assert np.all(np.abs(got - twin.smr_true_t(target)) < 6 * sigma), target
    assert event["data"]["tracker-sigma"] == pytest.approx(sigma)


def test_devices_work_over_the_emulators_with_the_real_drivers(RE) -> None:
    """The same devices over the ESP301 and Keithley emulators (the twin behind them) with
    the project's real drivers: the scan reads the twin, the guard still refuses."""
    from bsdf_instrument.config import load_bench
    from drivers.clock import ManualClock
    from drivers.esp301 import ESP301Stage
    from drivers.keithley6485 import Keithley6485
    from sequences.runner import bench_file
    from sim.emulators.esp301 import make_stage_emulator
    from sim.emulators.keithley import make_radiometer_emulator
    from sim.twin.physics import Twin
    from sim.twin.profile import shipped_profiles
    from sim.twin.rehearsal import rehearsal_models

    clock = ManualClock()
    twin = Twin.from_profile(shipped_profiles()[0], clock=clock)
    models = rehearsal_models(twin)
    bench = load_bench(bench_file("csl-config1"))  # its limits: the stage's ±175 deg
    with make_stage_emulator(port=0, clock=clock, model=models["stage"]) as s_emu, \
            make_radiometer_emulator(port=0, clock=clock, model=models["radiometer"]) as r_emu:
        instruments = {
            "stage": ESP301Stage("stage", s_emu.visa_address, clock=clock, timeout_s=2.0),
            "radiometer": Keithley6485("radiometer", r_emu.visa_address, clock=clock,
                                       timeout_s=2.0)}
        session = BenchSession(bench, instruments, clock=clock)
        session.connect()
        try:
            devices = connected(session)
            assert devices.robot is None and devices.tracker is None
            _, docs = documents(RE, bp.scan([devices.radiometer], devices.stage, 10, 30, 3))
            events = [d for n, d in docs if n == "event"]
            assert [e["data"]["stage-beta"] for e in events] == pytest.approx(
                [10, 20, 30], abs=1e-3)
            assert math.degrees(twin.beta_cmd) == pytest.approx(30.0, abs=1e-3)
            expect = twin.detector_current() + twin.params.radiometer.dark_a
            assert events[-1]["data"]["radiometer-current"] == pytest.approx(expect, rel=0.02)
            with pytest.raises(FailedStatus) as info:
                RE(bps.mv(devices.stage, 178.0))
            assert isinstance(info.value.__cause__, LimitViolation)
            assert math.degrees(twin.beta_cmd) == pytest.approx(30.0, abs=1e-3)
        finally:
            session.close()
