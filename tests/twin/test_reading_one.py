"""One radiometer reading on the twin (``SimRadiometer.read(1)``) takes the Python-float path
(``Twin.radiometer_sample_1``): the same value, bit for bit, and the same draws as the
vectorised ``radiometer_samples`` it replaced for n = 1."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import RadiometerOverflow
from drivers.interfaces import Pose
from sim.twin import timing
from sim.twin.backends import SimRadiometer, SimRobot, SimStage
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles


def _twin() -> Twin:
    return Twin.from_profile(shipped_profiles()[0], {"sample.model": "lambertian_lobe"})


def _old_read(tw: Twin, range_a: float | None, nplc: float, zeroed: bool) -> float:
    """``read(1)`` as the back end computed it before: the samples array and its mean."""
    rng_a = range_a or tw.reading.auto_range(tw.detector_current())
    tw.clock.sleep(timing.radiometer_read_s(tw.params.radiometer, 1, nplc))
    values = tw.radiometer_samples(1, rng_a, nplc, zeroed)
    return float(values.mean())


@pytest.mark.parametrize("zeroed", [False, True])
@pytest.mark.parametrize("range_a", [None, 2e-4])
def test_one_reading_is_the_vectorised_one(zeroed: bool, range_a: float | None) -> None:
    """Two seeded twins driven alike; one reads through the back end, the other as before."""
    new, old = _twin(), _twin()
    rad = SimRadiometer("rad", twin=new)
    rad.configure(range_a=range_a, nplc=0.5)
    rad.zeroed = zeroed
    park = new.park_pose
    readings: dict[str, list[float]] = {"new": [], "old": []}

    def read(tw: Twin) -> None:
        if tw is new:
            got = rad.read(1)
            assert got.std == 0.0
            readings["new"].append(got.mean)
        else:
            readings["old"].append(_old_read(old, range_a, 0.5, zeroed))

    for tw in (new, old):
        robot = SimRobot("robot", twin=tw)
        robot.power_on()
        for beta in (0.0, 0.4, -0.9, 2.5):  # scatter, the detector behind the sample
            SimStage("stage", twin=tw).move_to(beta)
            for _ in range(3):
                read(tw)
        robot.move_to(Pose(park.rotation, park.origin))  # the direct beam
        SimStage("stage", twin=tw).move_to(0.0)
        read(tw)
    assert new.clock.monotonic() == old.clock.monotonic()
    assert readings["new"] == readings["old"] and len(readings["new"]) == 13
    assert readings["new"][-1] > 0.5 * new.params.source.signal_a
    for name in ("source", "radiometer", "robot_repeat"):  # no draw more, none fewer
        assert new.rng[name].random() == old.rng[name].random()


def test_one_reading_overflows_as_before() -> None:
    tw = _twin()
    rad = SimRadiometer("rad", twin=tw)
    rad.configure(range_a=min(tw.params.radiometer.ranges_a), nplc=1.0)
    tw.move_robot(tw.park_pose)
    tw.beta_cmd = 0.0  # the direct beam into the smallest range
    assert tw.detector_current() > tw.params.radiometer.overrange_rel * rad.range_a
    with pytest.raises(RadiometerOverflow, match="range"):
        rad.read(1)
    rad.configure(range_a=max(tw.params.radiometer.ranges_a), nplc=1.0)
    assert np.isfinite(rad.read(1).mean)
