"""Abort during a move on the twin; bad files; reusing (or refusing) an earlier calibration."""

from __future__ import annotations

import re
import threading
from pathlib import Path

import pytest
from conftest import DEMO, read_log

from bsdf_instrument.store import RunStore
from sequences import runner

ACQUIRE_ONLY = """\
name: reuse
sample: {{id: REUSE-001}}
phases:
{characterise}  - acquire:
      grid: {{theta_i_deg: [0, 45], theta_s_deg: [30, 60]}}
      calibration: {calibration}
"""


def test_abort_during_a_move_safes_robot_and_stage_and_keeps_the_data(tmp_path: Path) -> None:
    prepared = runner.prepare_new(DEMO, None, tmp_path / "run", seed=3)
    seq = prepared.sequencer
    robot = seq.instruments["robot"]
    stage = seq.instruments["stage"]
    moves = {"n": 0}

    def then_abort(original):  # type: ignore[no-untyped-def]
        def move(pose, **kw):  # type: ignore[no-untyped-def]
            if seq.state == "acquiring":
                moves["n"] += 1
                if moves["n"] == 6:  # mid-acquisition: the operator aborts while the arm moves
                    t = threading.Thread(target=seq.abort, args=("operator pressed abort",))
                    t.start()
                    t.join()
            return original(pose, **kw)
        return move

    # every robot move: alone (move_to) or with the stage (start_move)
    robot.move_to = then_abort(robot.move_to)  # type: ignore[method-assign]
    robot.start_move = then_abort(robot.start_move)  # type: ignore[method-assign]
    outcome = runner.execute(prepared, console=None)
    assert outcome.state == "aborted"
    assert not robot.is_moving() and not stage.is_moving()
    with RunStore.open(tmp_path / "run") as store:
        assert store.status == "aborted"
        kept = store.points("acquire")
        assert store.load_calibration() is not None
    assert 3 <= len(kept) < 16  # the points measured before the abort are kept
    lines = read_log(tmp_path / "run")
    events = [d["event"] for d in lines]
    assert events.index("aborting") < events.index("safing_started") < events.index("run_ended")
    safed = {d["instrument"]: d for d in lines if d["event"] == "safed"}
    assert safed["robot"]["moving"] is False and safed["stage"]["moving"] is False
    states = [d["state"] for d in lines if d["event"] == "state"]
    assert states[-2:] == ["safing", "aborted"]
    # and the aborted run can be finished
    again = runner.execute(runner.prepare_resume(tmp_path / "run"), console=None)
    assert again.state == "finished"
    with RunStore.open(tmp_path / "run") as store:
        assert len(store.points("acquire")) == 16


@pytest.mark.parametrize(("text", "field"), [
    (DEMO.read_text().replace("samples: 10 ", "sampels: 10 "), "sampels"),
    (DEMO.read_text().replace("tolerance_arcsec: 35", "tolerance_arcsec: -5"),
     "tolerance_arcsec"),
    (DEMO.read_text().replace("theta_i_deg: [0, 30, 45, 70]", "theta_i_deg: [0, 30, 95]"),
     "theta_i_deg"),
])
def test_bad_sequence_file_exits_2_with_one_line_naming_the_field(tmp_path: Path, cli,
                                                                  text: str, field: str) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    rc, _, err = cli("run", bad, "--out", tmp_path / "run")
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and field in err and "bad.yaml" in err
    assert not (tmp_path / "run").exists()


def test_bad_bench_file_exits_2_with_one_line_naming_the_field(tmp_path: Path, cli) -> None:
    bench = runner.bench_file(None).read_text().replace("radius_m: 0.5", "radius_m: -0.5")
    bad = tmp_path / "bench.yaml"
    bad.write_text(bench)
    rc, _, err = cli("run", DEMO, "--bench", bad, "--out", tmp_path / "run")
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "radius_m" in err and "bench.yaml" in err


def test_an_earlier_calibration_is_reused_and_a_mismatched_one_refused(tmp_path: Path,
                                                                        cli) -> None:
    cal = tmp_path / "cal"
    rc, out, _ = cli("run", "calibrate-only", "--out", cal, "--quiet")
    assert rc == 0, out
    # acquisition without its own characterisation: the table's is adopted
    seq = tmp_path / "reuse.yaml"
    seq.write_text(ACQUIRE_ONLY.format(characterise="", calibration=cal))
    rc, out, err = cli("run", seq, "--out", tmp_path / "reuse", "--quiet")
    assert rc == 0, out + err
    assert f"compensation table: run {cal}" in out
    with RunStore.open(tmp_path / "reuse") as store:
        assert len(store.points("acquire")) == 4
    # another bench configuration: refused before anything is created
    rc, out, err = cli("run", seq, "--bench", "csl-config2", "--out", tmp_path / "other")
    assert rc == 2 and "another bench configuration" in err
    assert re.search(re.escape(str(seq)) + r":\d+: phases\[0\]\.acquire\.calibration:", err), err
    assert not (tmp_path / "other").exists()
    # same bench file, but the bench itself changed (another as-built twin): stale
    seq2 = tmp_path / "stale.yaml"
    seq2.write_text(ACQUIRE_ONLY.format(characterise="  - characterise: {}\n",
                                        calibration=cal))
    rc, out, err = cli("run", seq2, "--out", tmp_path / "stale", "--seed", "99", "--quiet")
    assert rc == 1
    assert "stale" in out and "recalibrate" in out


def test_resume_keeps_relative_paths_of_the_original_files(tmp_path: Path, cli) -> None:
    """The run folder holds copies of the bench and sequence files; on resume their relative
    paths (a bench's ``extends``, a sequence's ``calibration`` of an earlier run) still start
    from where the originals were, not from the run folder."""
    shipped = Path(__file__).parents[2] / "sim" / "benches" / "csl-config1.yaml"
    benches = tmp_path / "benches"
    benches.mkdir()
    (benches / "base.yaml").write_text(shipped.read_text(encoding="utf-8"), encoding="utf-8")
    (benches / "child.yaml").write_text("extends: base.yaml\nname: child-bench\n")
    runs = tmp_path / "runs"
    assert cli("run", "calibrate-only", "--bench", benches / "child.yaml", "--out",
               runs / "cal", "--quiet")[0] == 0
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    (seqs / "acq.yaml").write_text(ACQUIRE_ONLY.format(characterise="",
                                                       calibration="../runs/cal"))
    prepared = runner.prepare_new(seqs / "acq.yaml", benches / "child.yaml", runs / "acq")
    seq = prepared.sequencer
    radiometer = seq.instruments["radiometer"]
    original, reads = radiometer.read, {"n": 0}

    def read_then_abort(*a, **kw):  # type: ignore[no-untyped-def]
        if seq.state == "acquiring":
            reads["n"] += 1
            if reads["n"] == 4:  # after reference, dark and two points
                seq.abort("operator pressed abort")
        return original(*a, **kw)

    radiometer.read = read_then_abort
    assert runner.execute(prepared, console=None).state == "aborted"
    rc, out, err = cli("resume", runs / "acq", "--quiet")
    assert rc == 0, out + err
    with RunStore.open(runs / "acq") as store:
        assert store.status == "finished" and len(store.points("acquire")) == 4
