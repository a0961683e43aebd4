"""Safety limits wired: parsed at bench load (errors name file, line, field), the dry run of a
crafted sequence refuses it with the field named before anything moves, the run refuses it
before connecting, and the per-move guard and the correction bound stop a run at run time."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bsdf_instrument.config import load_bench, load_sequence
from bsdf_instrument.dryrun import nominal_characterisation
from bsdf_instrument.planning import plan_fields
from drivers.errors import ConfigurationError, LimitViolation
from sequences.runner import execute, prepare_new
from sim.resources import bench_path

TWIN = Path(bench_path("csl-config1"))
CRAFTED = """\
name: crafted
sample: {id: CRAFT-1}
phases:
  - characterise: {}
  - acquire:
      fields:
        - [0, 0, 30, 180]
        - [30, 0, 80, 0]      # the flange swings out along S1 x, beyond the crafted reach
        - [80, 0, 80, 180]    # beta 50 -> 160 with the previous pose held: arm over the holder
      samples: 2
      calibration: none
"""


def _bench_with_reach(tmp_path: Path, x_max: float) -> Path:
    text = TWIN.read_text().replace("box_s1_m: {min: [0.5, -0.4, 0.3], max: [1.5, 0.6, 1.5]}",
                                    f"box_s1_m: {{min: [0.5, -0.4, 0.3], max: [{x_max}, 0.6, "
                                    "1.5]}")
    assert f"max: [{x_max}, 0.6, 1.5]" in text
    path = tmp_path / "bench.yaml"
    path.write_text(text)
    return path


@pytest.fixture
def crafted(tmp_path: Path) -> tuple[Path, Path]:
    seq = tmp_path / "crafted.yaml"
    seq.write_text(CRAFTED)
    # the reach is set between field 1's flange x and every other pose's (home, park, fields)
    bench = load_bench(TWIN)
    fields = load_sequence(seq).phases[1].fields
    x = plan_fields(nominal_characterisation(bench.geometry), fields).flange_translation_s1[:, 0]
    others = max(float(np.delete(x, 1).max()), float(bench.geometry.home.origin[0]))
    assert x[1] > others + 0.05
    return _bench_with_reach(tmp_path, round((float(x[1]) + others) / 2, 3)), seq


def test_dry_run_names_the_out_of_reach_and_the_keep_out_fields(crafted, cli) -> None:
    bench, seq = crafted
    rc, out, err = cli("run", seq, "--bench", bench, "--dry-run")
    assert rc == 1, out + err
    lines = [ln for ln in out.splitlines() if "VIOLATION" in ln]
    ws = [ln for ln in lines if "[workspace_box]" in ln]
    ko = [ln for ln in lines if "[keep_out]" in ln]
    # each names the step and its line in the sequence file (docs/sequencer.md, "Preflight")
    assert len(ws) == 1 and (f"{seq}:8: phases[1] acquire, field 1 (θi, φi, θs, φs) = "
                             "(30, 0, 80, 0) deg") in ws[0]
    assert "x = 1.1 m > 1.05 m" in ws[0]
    assert ko and (f"{seq}:9: phases[1] acquire, field 2 (θi, φi, θs, φs) = "
                   "(80, 0, 80, 180) deg") in ko[0]
    assert "from β = 50 to 160 deg" in ko[0]
    rc, out, _ = cli("run", seq, "--bench", bench, "--dry-run", "--json")
    report = json.loads(out)
    assert rc == 1 and report["ok"] is False
    kinds = {(v["kind"], v["index"]) for v in report["violations"]}
    assert ("workspace_box", 1) in kinds and ("keep_out", 2) in kinds
    assert all(v["phase"] == "acquire" for v in report["violations"])


def test_the_run_is_refused_before_anything_is_connected(crafted, tmp_path: Path) -> None:
    bench, seq = crafted
    with pytest.raises(LimitViolation, match=r"phases\[1\] acquire, field 1 ") as err:
        prepare_new(seq, bench, tmp_path / "run", seed=1)
    assert "nothing was moved" in str(err.value)
    assert not (tmp_path / "run").exists()  # no run folder, no instrument built


# the shipped sequences are clean on both twin benches, every limit configured: one dry run
# each in test_joint_checks.test_shipped_sequences_pass_the_joint_checks_on_the_shipped_twin_benches


def test_limits_errors_name_file_line_and_field(tmp_path: Path) -> None:
    path = tmp_path / "b.yaml"
    path.write_text(f"extends: {TWIN}\nlimits:\n  stage:\n    beta_min_deg: -170\n"
                    "    beta_maxx_deg: 175\n")
    with pytest.raises(ConfigurationError) as err:
        load_bench(path)
    e = err.value
    assert (e.file, e.line, e.field) == (str(path), 5, "limits.stage.beta_maxx_deg")
    assert "did you mean 'beta_max_deg'" in str(e)
    path.write_text(f"extends: {TWIN}\nlimits:\n  keep_out: {{arm_inner_radius_m: 0.1, "
                    "arm_outer_radius_m: .nan, clearance_m: 0.03}\n")
    with pytest.raises(ConfigurationError, match="arm_outer_radius_m") as err:
        load_bench(path)
    assert err.value.line == 3


def test_fault_policy_errors_name_the_field(tmp_path: Path) -> None:
    path = tmp_path / "b.yaml"
    path.write_text(f"extends: {TWIN}\ninstruments:\n  tracker: {{driver: sim, faults: "
                    "{beam_break_retries: -1}}\n")
    with pytest.raises(ConfigurationError) as err:
        load_bench(path)
    assert err.value.field == "instruments.tracker.faults.beam_break_retries"
    assert err.value.line == 3


def _tight(tmp_path: Path, old: str, new: str) -> Path:
    text = TWIN.read_text()
    assert old in text
    p = tmp_path / "tight.yaml"
    p.write_text(text.replace(old, new))
    return p


def test_correction_above_the_bound_faults_before_the_corrected_move(tmp_path: Path) -> None:
    bench = _tight(tmp_path, "max_rotation_arcsec: 3600", "max_rotation_arcsec: 60")
    prepared = prepare_new("demo", bench, tmp_path / "run", seed=3)
    robot = prepared.sequencer.instruments["robot"]
    out = execute(prepared, console=None)
    assert out.state == "faulted"
    assert "exceeds the plausible 60 arcsec" in (out.error or "")
    assert "calibrate field 0" in (out.error or "")
    # the corrected move was not made: home, then field 0's theoretical pose only
    assert np.allclose(robot.current_pose().translation,
                       plan_fields(prepared.sequencer.context.characterisation,
                                   prepared.sequence.phases[1].fields[:1]).pose(0)[1])


def test_the_guard_refuses_a_move_the_preflight_did_not_see(tmp_path: Path) -> None:
    """Resuming under a bench whose stage limit is tighter than a stored plan: the move is
    refused at run time by the per-move guard (nothing moves past it)."""
    from sequences.phases.common import MotionGuard
    from sequences.phases.context import RunContext

    bench = load_bench(_tight(tmp_path, "stage: {beta_min_deg: -175, beta_max_deg: 175}",
                              "stage: {beta_min_deg: -175, beta_max_deg: 100}"))
    guard = MotionGuard(bench.safety_limits, bench.geometry, beta=0.0)
    ctx = RunContext(bench, None, None, {}, None, None, None, lambda: None, None)
    guard.check_stage(ctx, math.radians(90))
    with pytest.raises(LimitViolation, match="above the stage soft limit 100"):
        guard.check_stage(ctx, math.radians(120))
    g = bench.geometry
    guard.check_robot(ctx, g.home.rotation, g.home.origin)
    with pytest.raises(LimitViolation, match="outside the workspace box"):
        guard.check_robot(ctx, g.home.rotation, g.home.origin + np.array([0, 0, 1.0]))
