"""The sequencer's state machine with fake phases, store and instruments."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

import pytest
from seqfakes import FakePhaseSpec, FakeRobot, FakeSequence, FakeStage, FakeStore

from drivers.clock import ManualClock
from drivers.errors import CalibrationError
from sequences import logs
from sequences.machine import STATES, Sequencer, mermaid_diagram


def _states(store: FakeStore) -> list[str]:
    return [d["state"] for k, d in store.events if k == "state"]


def _make(steps, kinds=("characterise", "calibrate", "acquire")):
    store = FakeStore()
    robot, stage = FakeRobot(), FakeStage()
    seq = Sequencer(None, FakeSequence([FakePhaseSpec(k) for k in kinds]), store,
                    {"robot": robot, "stage": stage}, ManualClock(), steps=steps)
    return seq, store, robot, stage


def _noop(ctx, phase):
    ctx.checkpoint()


def test_a_run_goes_through_every_phase_then_safing_then_finished() -> None:
    order: list[str] = []

    def step(ctx, phase):
        order.append(phase.key)

    seq, store, robot, stage = _make({"characterise": step, "calibrate": step, "acquire": step},
                                     kinds=("characterise", "calibrate", "acquire", "acquire"))
    assert seq.run() == "finished"
    assert order == ["characterise", "calibrate", "acquire", "acquire-2"]
    assert _states(store) == ["connecting", "characterising", "calibrating", "acquiring",
                              "acquiring", "safing", "finished"]
    assert store.statuses[0] == "running" and store.statuses[-1] == "finished"
    assert robot.calls[:2] == ["connect", "power_on"] and "home" in stage.calls
    assert robot.calls[-1] == "close" and "stop" in robot.calls and "stop" in stage.calls


def test_pause_and_resume_from_another_thread_return_to_the_phase() -> None:
    done: list[int] = []
    at_two = threading.Event()
    go_on = threading.Event()

    def acquire(ctx, phase):
        for i in range(5):
            ctx.checkpoint()
            done.append(i)
            if i == 1:
                at_two.set()
                go_on.wait(5)

    seq, store, _, _ = _make({"acquire": acquire}, kinds=("acquire",))
    t = threading.Thread(target=seq.run)
    t.start()
    assert at_two.wait(5)
    seq.pause()
    go_on.set()
    for _ in range(500):
        if seq.state == "paused":
            break
        threading.Event().wait(0.01)
    assert seq.state == "paused" and done == [0, 1]
    seq.resume()
    t.join(5)
    assert not t.is_alive()
    assert done == [0, 1, 2, 3, 4] and seq.state == "finished"
    assert _states(store) == ["connecting", "acquiring", "paused", "acquiring", "safing",
                              "finished"]
    assert "paused" in store.statuses


def test_abort_during_a_move_stops_robot_and_stage_and_ends_aborted(tmp_path: Path) -> None:
    def acquire(ctx, phase):
        ctx.checkpoint()
        ctx.instruments["stage"].move_to(0.5, wait=False)
        ctx.instruments["robot"].move_to(ctx.instruments["robot"].pose)
        ctx.checkpoint()
        raise AssertionError("not reached")

    seq, store, robot, stage = _make({"acquire": acquire}, kinds=("acquire",))
    robot.hold = threading.Event()
    with logs.run_logging(tmp_path, "run-abort", console=None):
        t = logs.start_thread(seq.run)
        assert robot.in_move.wait(5)
        assert seq.state == "acquiring"
        seq.abort("test abort")
        t.join(5)
    assert not t.is_alive()
    assert seq.state == "aborted" and seq.error is None
    assert robot.stopped.is_set() and not robot.is_moving() and not stage.is_moving()
    assert _states(store)[-2:] == ["safing", "aborted"]
    assert store.statuses[-1] == "aborted"
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    safed = {d["instrument"]: d for d in lines if d["event"] == "safed"}
    assert safed["robot"]["moving"] is False and safed["stage"]["moving"] is False
    assert any(d["event"] == "state" and d["state"] == "safing" for d in lines)
    assert all(d["run_id"] == "run-abort" for d in lines)


def test_a_phase_error_faults_through_safing() -> None:
    def calibrate(ctx, phase):
        raise CalibrationError("did not converge")

    seq, store, robot, _ = _make({"characterise": _noop, "calibrate": calibrate,
                                  "acquire": _noop})
    assert seq.run() == "faulted"
    assert isinstance(seq.error, CalibrationError)
    assert _states(store)[-3:] == ["calibrating", "safing", "faulted"]
    assert "stop" in robot.calls
    assert store.statuses[-1] == "faulted"


def test_keyboard_interrupt_in_a_phase_aborts_through_safing() -> None:
    def acquire(ctx, phase):
        raise KeyboardInterrupt

    seq, store, _, _ = _make({"acquire": acquire}, kinds=("acquire",))
    assert seq.run() == "aborted"
    assert _states(store)[-2:] == ["safing", "aborted"]


def test_abort_while_paused_ends_aborted() -> None:
    started = threading.Event()

    def acquire(ctx, phase):
        started.set()
        while True:
            ctx.checkpoint()
            threading.Event().wait(0.005)

    seq, store, _, _ = _make({"acquire": acquire}, kinds=("acquire",))
    seq.pause()
    t = threading.Thread(target=seq.run)
    t.start()
    # the first checkpoint (before connecting) happens in idle: pausing there is not possible,
    # the pause takes effect in the phase
    assert started.wait(5)
    for _ in range(500):
        if seq.state == "paused":
            break
        threading.Event().wait(0.01)
    assert seq.state == "paused"
    seq.abort()
    t.join(5)
    assert seq.state == "aborted"
    assert _states(store)[-3:] == ["paused", "safing", "aborted"]


def test_unknown_phase_kind_is_a_configuration_error() -> None:
    from drivers.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="no step for phase kind 'polish'"):
        _make({"acquire": _noop}, kinds=("polish",))


def test_mermaid_diagram_names_every_state_and_the_exits_through_safing() -> None:
    text = mermaid_diagram()
    assert text.splitlines()[0] == "---" and "stateDiagram-v2" in text
    for state in STATES:
        assert f'state "{state}" as {state}' in text
    for outcome in ("finished", "aborted", "faulted"):
        assert f"safing --> {outcome}: settle [outcome_{outcome}]" in text
    assert "acquiring --> safing: finish" in text and "paused --> safing: abort" in text
    assert "Class " not in text  # mermaid's keyword is lower case


def test_log_lines_from_foreign_threads_carry_the_run_id(tmp_path: Path) -> None:
    with logs.run_logging(tmp_path, "run-x", console=None):
        log = logs.get_logger("t")
        with logs.bound(phase="acquire", field=3, instrument="robot"):
            log.info("inside", value=__import__("numpy").float64(1.5), path=tmp_path)
        t = threading.Thread(target=lambda: logging.getLogger("pyvisa.x").warning("raw %s", 1))
        t.start()
        t.join()
        logs.start_thread(lambda: log.info("from_thread")).join()
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [d["event"] for d in lines] == ["inside", "raw 1", "from_thread"]
    for d in lines:
        assert d["run_id"] == "run-x"
        assert {"timestamp", "level", "phase", "field", "instrument"} <= set(d)
    assert lines[0]["phase"] == "acquire" and lines[0]["field"] == 3
    assert lines[0]["value"] == 1.5 and lines[0]["path"] == str(tmp_path)
