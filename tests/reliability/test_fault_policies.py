"""The fault-policy proxy: each fault kind handled as the bench file's policy says, logged."""

from __future__ import annotations

import pytest

from drivers.errors import BeamBroken, ProtectiveStop, RadiometerOverflow, TransportError
from sequences.faults import FaultInjector, OperatorNeeded, PolicyProxy

from .helpers import Flaky, drop, proxy, timeout


def beam() -> BeamBroken:
    return BeamBroken("beam lost", instrument="tracker")


def test_beam_break_is_re_measured_up_to_the_retries() -> None:
    inner = Flaky([beam(), beam(), beam()], value="point")
    p, rec, _ = proxy(inner, "tracker", beam_break_retries=3)
    assert p.measure("S0-1", near=None) == "point"
    assert inner.names().count("work") == 4
    assert rec.kinds("fault") == ["beam_break"] * 3
    assert rec.kinds("fault_recovered") == ["beam_break"] * 3  # each break was recovered


def test_beam_break_beyond_the_retries_asks_for_the_operator() -> None:
    inner = Flaky([beam()] * 3)
    p, rec, _ = proxy(inner, "tracker", beam_break_retries=2)
    with pytest.raises(OperatorNeeded) as err:
        p.measure("S3-2")
    assert err.value.kind == "beam_break" and err.value.instrument == "tracker"
    assert "S3-2" in str(err.value) and "resume" in str(err.value)
    assert inner.names().count("work") == 3
    assert rec.events[-1][1]["action"] == "pause for the operator"


def test_protective_stop_pauses_or_faults_as_configured() -> None:
    stop = ProtectiveStop("PROTECTIVE_STOP", instrument="robot")
    p, rec, _ = proxy(Flaky([stop]), "robot")
    with pytest.raises(OperatorNeeded) as err:
        p.move_to("pose")
    assert err.value.kind == "protective_stop"
    p2, _, _ = proxy(Flaky([stop]), "robot", protective_stop="fault")
    with pytest.raises(ProtectiveStop):
        p2.move_to("pose")
    assert rec.kinds("fault") == ["protective_stop"]


def test_dropped_connection_reconnects_with_backoff_and_replays_the_setup() -> None:
    inner = Flaky([drop(), timeout()], value=1.5)
    p, rec, clock = proxy(inner, reconnect_attempts=3, reconnect_backoff_s=(0.5, 2.0))
    p.configure(range_a=2e-6, nplc=1.0)
    assert p.read(5) == 1.5
    assert clock.monotonic() == pytest.approx(0.5 + 2.0)
    # close, connect, configure again after each failure
    assert inner.names() == ["configure", "work", "close", "connect", "configure", "work",
                             "close", "connect", "configure", "work"]
    assert rec.kinds("fault") == ["connection", "timeout"]
    assert sorted(rec.kinds("fault_recovered")) == ["connection", "timeout"]


def test_reconnection_gives_up_after_the_attempts() -> None:
    inner = Flaky([drop()] * 5)
    p, rec, clock = proxy(inner, reconnect_attempts=2, reconnect_backoff_s=(1.0,))
    with pytest.raises(TransportError):
        p.read(1)
    assert inner.names().count("work") == 3
    assert clock.monotonic() == pytest.approx(2.0)  # the last backoff repeats
    assert rec.events[-1][1]["action"] == "give up: fault"


def test_overflow_ranges_up_then_faults_at_the_top_range() -> None:
    over = RadiometerOverflow("overflow", instrument="radiometer")
    inner = Flaky([over, over], value=3.0)
    p, rec, _ = proxy(inner)
    p.configure(range_a=2e-6, nplc=1.0)
    assert p.read(1) == 3.0
    ranges = [c[2]["range_a"] for c in inner.calls if c[0] == "configure"]
    assert ranges == [2e-6, 2e-5, 2e-4]
    assert rec.kinds("fault_recovered") == ["overflow", "overflow"]
    top = Flaky([over])
    p, _, _ = proxy(top)
    p.configure(range_a=2e-2)
    with pytest.raises(RadiometerOverflow):
        p.read(1)
    p, _, _ = proxy(Flaky([over]), overflow="fault")
    with pytest.raises(RadiometerOverflow):
        p.read(1)


def test_auto_range_overflow_is_read_again_once() -> None:
    over = RadiometerOverflow("overflow", instrument="radiometer")
    p, _, _ = proxy(Flaky([over], value=2.0))
    assert p.read(1) == 2.0
    p, _, _ = proxy(Flaky([over, over]))
    with pytest.raises(RadiometerOverflow):
        p.read(1)


def test_safing_calls_pass_straight_through_and_are_never_injected() -> None:
    inner = Flaky([])
    p, rec, clock = proxy(inner)
    p.injector = FaultInjector({"drop": 1.0, "slow": 1.0}, seed=1)
    p.stop()
    p.safe()
    p.close()
    assert inner.names() == ["stop", "safe", "close"]
    assert rec.events == []
    with pytest.raises(TransportError):  # every other call is
        PolicyProxy("radiometer", Flaky([]), p.policy, clock=clock,
                    injector=FaultInjector({"drop": 1.0}, seed=1)).read(1)


def test_injector_refuses_unknown_kinds_and_is_reproducible() -> None:
    from drivers.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="unknown fault kind"):
        FaultInjector({"meteor": 0.1})

    def draws(seed: int) -> list[bool]:
        inj = FaultInjector({"beam_break": 0.5}, seed=seed)
        return [inj._hit("beam_break") for _ in range(50)]

    assert draws(4) == draws(4) and draws(4) != draws(5)
