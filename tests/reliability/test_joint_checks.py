"""Issue 12 part 3: the robot's moves checked in joint space (reach, branch, singularity
margins, joint limits, joint excursion) by ``--dry-run``, ``run`` and the per-move guard.

The crafted bench extends the shipped twin with its UR10e moved to (0.4, −0.5, 0.1) m in S1 on
IK branch 4 (found by a search over placements) and ``limits.joints`` enabled; the crafted
sequence's fields then include one out of reach, one reachable only on another branch (a flip)
and one within the elbow-singularity margin, among good ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from bsdf_instrument import kinematics as K
from bsdf_instrument.config import load_bench
from bsdf_instrument.joint_checks import JointLimits, joint_path_checks
from bsdf_instrument.limits import SafetyLimits
from drivers.errors import LimitViolation
from sequences import runner
from sequences.phases.common import MotionGuard

SHIPPED = runner.bench_file("csl-config1")
JOINTS = {"singularity": {"wrist_min_sin": 0.1, "elbow_min_sin": 0.1, "shoulder_min_m": 0.05},
          "max_joint_move_deg": 200, "limit_margin_deg": 5, "path_samples": 8}
GOOD = [[60, -60, 40, -30], [40, 150, 40, -150]]
OUT_OF_REACH = [30, -180, 60, 150]
FLIP = [50, 90, 70, 0]
NEAR_SINGULAR = [50, -30, 60, 150]  # |sin q5| = 0.005 on the crafted placement


def bench_with(tmp_path: Path, *, arm: dict | None = None, joints: dict | None = JOINTS) -> Path:
    data = yaml.safe_load(SHIPPED.read_text(encoding="utf-8"))
    if arm is not None:
        data["arm"].update(arm)
    if joints is not None:
        data["limits"]["joints"] = joints
    path = tmp_path / "bench.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


CRAFTED_ARM = {"base_in_s1": {"rotvec_deg": [0, 0, 0], "translation_m": [0.4, -0.5, 0.1]},
               "home_joints_deg": [-140.33, -57.61, 87.67, -152.62, 122.98, -139.55]}


def sequence(tmp_path: Path, fields: list[list[float]]) -> Path:
    path = tmp_path / "crafted.yaml"
    path.write_text("name: crafted\nsample: {id: CRAFTED}\nphases:\n  - characterise: {}\n"
                    f"  - acquire:\n      fields: {json.dumps(fields)}\n"
                    "      calibration: none\n      order: file\n", encoding="utf-8")
    return path


def test_dry_run_and_run_refuse_reach_flip_and_singularity_naming_each(tmp_path: Path,
                                                                      cli) -> None:
    bench = bench_with(tmp_path, arm=CRAFTED_ARM)
    seq = sequence(tmp_path, [*GOOD, OUT_OF_REACH, FLIP, NEAR_SINGULAR])
    rc, out, _ = cli("run", seq, "--bench", bench, "--dry-run", "--json")
    assert rc == 1
    report = json.loads(out)
    by_field = {}
    for v in report["violations"]:
        if v["phase"] == "acquire" and v["index"] is not None:
            by_field.setdefault(v["index"], set()).add(v["kind"])
    assert "joint_reach" in by_field[2]
    assert "branch_flip" in by_field[3]
    assert "singularity" in by_field[4]
    assert 0 not in by_field and 1 not in by_field  # the good fields are clean
    sing = next(v for v in report["violations"] if v["kind"] == "singularity")
    assert "wrist singularity" in sing["message"] and "(50, -30, 60, 150)" in sing["message"]
    rc, _, err = cli("run", seq, "--bench", bench, "--out", tmp_path / "run")
    assert rc == 1 and "nothing was moved" in err
    assert not (tmp_path / "run").exists()


def test_the_good_fields_alone_pass(tmp_path: Path, cli) -> None:
    bench = bench_with(tmp_path, arm=CRAFTED_ARM)
    rc, out, _ = cli("run", sequence(tmp_path, GOOD), "--bench", bench, "--dry-run", "--json")
    assert rc == 0, json.loads(out)["violations"][:2]


@pytest.mark.parametrize("bench", ["csl-config1", "csl-config2"])
@pytest.mark.parametrize("name", ["demo", "calibrate-only", "full-bsdf"])
def test_shipped_sequences_pass_the_joint_checks_on_the_shipped_twin_benches(cli, name: str,
                                                                             bench: str) -> None:
    """The shipped benches as they are (``limits.joints`` enabled on the twin's UR10e): clean,
    every limit configured (the joint-space margins included), and the joint margins kept.
    (Also test_limits_wired's check that the shipped sequences are clean: one dry run each.)"""
    assert load_bench(runner.bench_file(bench)).safety_limits.joints is not None
    rc, out, _ = cli("run", name, "--bench", bench, "--dry-run", "--json")
    report = json.loads(out)
    assert rc == 0 and report["ok"], (bench, name, report["violations"][:2])
    assert report["unchecked"] == []
    assert report["margins"]["singularity_wrist"] > 0.5  # |sin q5| ≥ 0.6 on every path
    assert report["margins"]["joint_limit"] > 0


def _joint_moves(report: dict) -> dict[str, int]:
    return {p["name"]: p["n_joint_moves"] for p in report["phases"]}


def test_full_bsdf_needs_an_unwinding_joint_move_and_gets_one(tmp_path: Path, cli) -> None:
    """A finding of the joint checks: visiting the full-bsdf azimuths with straight (movel)
    moves, whose slerp always takes the short way round, turns wrist 3 further and further past
    its ±360° limit. Without unwinding that is a ``joint_limit`` violation on wrist 3; with it
    (the default) the dry run plans a joint move that takes wrist 3 a turn back, and passes."""
    rc, out, _ = cli("run", "full-bsdf", "--bench",
                     bench_with(tmp_path, joints={**JOINTS, "unwind": False}), "--dry-run",
                     "--json")
    report = json.loads(out)
    assert rc == 1
    limit = [v for v in report["violations"] if v["kind"] == "joint_limit"]
    assert limit and all("wrist 3 joint" in v["message"] for v in limit)
    assert _joint_moves(report)["acquire"] == 0
    rc, out, _ = cli("run", "full-bsdf", "--bench", bench_with(tmp_path), "--dry-run", "--json")
    report = json.loads(out)
    assert rc == 0, report["violations"][:2]
    assert _joint_moves(report)["acquire"] >= 1


def test_a_run_makes_the_planned_unwinding_moves_and_no_other(tmp_path: Path, cli) -> None:
    """The sequencer executes what the dry run planned: full-bsdf on the twin completes, with
    as many ``unwinding_joint_move`` events (move_joint calls) as the dry run counted; the twin's
    movel itself refuses a move past a joint limit, so a missed unwinding would fault the run."""
    rc, out, _ = cli("run", "full-bsdf", "--dry-run", "--json")
    planned = sum(_joint_moves(json.loads(out)).values())
    assert planned >= 1
    rc, out, err = cli("run", "full-bsdf", "--out", tmp_path / "run", "--quiet")
    assert rc == 0, err
    events = [json.loads(line) for line in
              (tmp_path / "run" / "log.jsonl").read_text(encoding="utf-8").splitlines()]
    moves = [e for e in events if e["event"] == "unwinding_joint_move"]
    assert len(moves) == planned
    wrist3 = [e["joints_deg"][5] - e["from_deg"][5] for e in moves]
    assert all(abs(abs(d) - 360) < 180 for d in wrist3)  # about a turn back


def test_the_unwinding_move_path_is_checked_against_the_envelope() -> None:
    """A joint move's flange path is a curve: a point between its two ends can leave the
    workspace that both ends are inside. ``check_joint_move_paths`` sweeps it."""
    from bsdf_instrument.joint_checks import JointPathResult
    from bsdf_instrument.limits import Box, check_joint_move_paths

    bench = load_bench(SHIPPED)
    setup = bench.arm
    q0 = setup.home_joints.copy()
    q1 = q0 + np.radians([120, 0, 0, 0, 0, 0])  # base turns 120°: the flange swings round
    ends = np.stack([setup.from_base(*K.forward(setup.model, q))[1] for q in (q0, q1)])
    box = Box(tuple(ends.min(0) - 0.01), tuple(ends.max(0) + 0.01))
    limits = SafetyLimits(workspace_box_s1=box, joints=JointLimits(path_samples=8))
    n = 1
    res = JointPathResult(q1[None], *(np.ones(n, bool),) * 3, np.array([-1]), np.zeros(n),
                          *(np.ones(n),) * 3, np.array([0]), np.ones(n),
                          np.array([True]), q0[None])
    from bsdf_instrument.dryrun import nominal_characterisation

    char = nominal_characterisation(bench.geometry)
    found = check_joint_move_paths(limits, char, setup, res, [0.0], index=[7])
    assert [v.kind for v in found] == ["workspace_box"]
    assert "field 7" in found[0].message or "step 7" in found[0].message
    assert "unwinding joint move" in found[0].message
    straight = dataclasses.replace(res, joint_move=np.array([False]))
    assert check_joint_move_paths(limits, char, setup, straight, [0.0], index=[7]) == []


def test_joint_path_checks_follow_the_branch_and_the_turns() -> None:
    """Unit level: straight moves between FK poses of known joints are followed continuously on
    the start branch; a pose out of reach is flagged, and the joints hold through it."""
    setup = K.ArmSetup(K.arm("UR10e"), home_joints=np.radians([0, -90, 90, -90, -90, 0]))
    q = setup.home_joints + np.radians([[10, 5, -5, 5, 5, 170], [20, 10, -10, 10, 10, 340]])
    R, t = setup.from_base(*K.forward(setup.model, q))
    far = np.array([3.0, 0.0, 0.5])
    Rs = np.concatenate([R, R[-1:]])
    ts = np.concatenate([t, far[None]])
    res = joint_path_checks(setup, JointLimits(path_samples=16), Rs, ts, setup.home_joints)
    assert np.allclose(res.joints[:2], q, atol=1e-9)  # 340° on wrist 3: followed, not wrapped
    assert list(res.reach) == [True, True, False]
    assert np.isfinite(res.joints[2]).all()  # the last reachable point of the line is held
    assert math.degrees(res.move_rad[1]) == pytest.approx(170.0, abs=1e-6)


def test_the_guard_refuses_a_move_out_of_reach_before_it_is_sent() -> None:
    bench = load_bench(SHIPPED)
    limits = SafetyLimits(joints=JointLimits())
    guard = MotionGuard(limits, None, arm=bench.arm)
    ctx = SimpleNamespace(characterisation=None, instruments={})
    home = bench.geometry.home
    guard.check_robot(ctx, home.rotation, home.origin)  # type: ignore[arg-type]
    assert guard.next_joints is not None
    with pytest.raises(LimitViolation, match="out of the UR10e's reach"):
        guard.check_robot(ctx, home.rotation,  # type: ignore[arg-type]
                          home.origin + np.array([3.0, 0, 0]))


def test_a_straight_move_past_a_joint_limit_becomes_an_unwinding_joint_move() -> None:
    """Wrist 3 turned +150° per move from home: 150°, 300°, then 450° would pass the 355° limit
    (360° less the 5° margin), so the third move is a joint move to 90° and the fourth goes on
    straight from there (240°). With ``unwind`` False the third is a limit excess instead."""
    setup = K.ArmSetup(K.arm("UR10e"), home_joints=np.radians([0, -90, 90, -90, -90, 0]))
    turns = np.radians([150, 300, 450, 600])
    q = np.repeat(setup.home_joints[None], 4, axis=0)
    q[:, 5] += turns
    R, t = setup.from_base(*K.forward(setup.model, q))
    jl = JointLimits(limit_margin_rad=math.radians(5), path_samples=12)
    res = joint_path_checks(setup, jl, R, t, setup.home_joints)
    assert list(res.joint_move) == [False, False, True, False]
    assert np.degrees(res.joints[:, 5]) == pytest.approx([150, 300, 90, 240], abs=1e-6)
    assert (res.limit_excess_rad <= 0).all()
    assert np.allclose(res.start[2], res.joints[1]) and np.allclose(res.start[3], res.joints[2])
    stuck = joint_path_checks(setup, JointLimits(limit_margin_rad=math.radians(5),
                                                 path_samples=12, unwind=False),
                              R, t, setup.home_joints)
    assert not stuck.joint_move.any()
    assert math.degrees(stuck.limit_excess_rad[2]) == pytest.approx(450 - 355, abs=1e-6)
    assert stuck.limit_joint[2] == 5


def _guarded_twin(limits: SafetyLimits):  # type: ignore[no-untyped-def]
    """A twin robot, powered, behind a MotionGuard with the shipped bench's arm, and a minimal
    run context that move_robot can use."""
    from types import SimpleNamespace

    from drivers.clock import ManualClock
    from sim.twin.backends import SimRobot
    from sim.twin.physics import Twin
    from sim.twin.profile import shipped_profiles

    bench = load_bench(SHIPPED)
    tw = Twin.from_profile(shipped_profiles()[0], clock=ManualClock())
    robot = SimRobot("robot", twin=tw)
    robot.connect()
    robot.power_on()
    logged: list[tuple[str, dict]] = []
    log = SimpleNamespace(info=lambda e, **kw: logged.append((e, kw)),
                          warning=lambda e, **kw: logged.append((e, kw)),
                          debug=lambda e, **kw: None)
    ctx = SimpleNamespace(characterisation=None, instruments={"robot": robot},
                          instrument=lambda role: robot, checkpoint=lambda: None, log=log,
                          bench=SimpleNamespace(safety_limits=limits, geometry=None,
                                                arm=bench.arm))
    return tw, robot, ctx, logged


def test_the_controllers_ik_is_asked_and_a_disagreement_refuses_the_move() -> None:
    """Before each move the guard asks the robot's own IK (nearest the planned joints): the
    twin's agrees and the move is made; a controller whose answer is another turn of a joint, or
    none, refuses the move before anything is sent."""
    from sequences.phases.common import move_robot

    tw, robot, ctx, _ = _guarded_twin(SafetyLimits(joints=JointLimits()))
    home = tw.flange_cmd
    target = home.origin + np.array([0.0, 0.05, 0.0])
    move_robot(ctx, home.rotation, target)  # type: ignore[arg-type]
    assert ctx.guard.controller_ik is True and np.allclose(tw.flange_cmd.origin, target)
    asked = robot.inverse_kinematics
    robot.inverse_kinematics = lambda pose, near: asked(pose, near) + np.r_[0, 0, 0, 0, 0,
                                                                            2 * np.pi]
    with pytest.raises(LimitViolation, match=r"wrist 3 joint.*another branch or turn"):
        move_robot(ctx, home.rotation, home.origin)  # type: ignore[arg-type]
    robot.inverse_kinematics = lambda pose, near: None
    with pytest.raises(LimitViolation, match="controller has no inverse kinematics"):
        move_robot(ctx, home.rotation, home.origin)  # type: ignore[arg-type]
    assert np.allclose(tw.flange_cmd.origin, target)  # nothing moved


def test_every_stored_point_carries_the_arms_joints(tmp_path: Path, cli) -> None:
    """The joint vector the robot reports after each move is stored with the point (and
    exported): on the arm's branch, inside its limits, one per move."""
    from bsdf_instrument.store import RunStore

    rc, _, err = cli("run", "demo", "--out", tmp_path / "run", "--quiet")
    assert rc == 0, err
    store = RunStore.open(tmp_path / "run", read_only=True)
    pts = store.points()
    store.close()
    arm = load_bench(SHIPPED).arm
    q = np.array([p.joints for p in pts], float)
    assert q.shape == (len(pts), 6) and len(pts) > 0
    assert (K.branch(arm.model, q) == arm.branch).all()
    assert ((q >= arm.model.lower) & (q <= arm.model.upper)).all()
    assert len({tuple(np.round(r, 6)) for r in q}) == len(pts)  # a move per point
    rc, _, err = cli("export", tmp_path / "run", "--format", "csv")
    assert rc == 0, err
    rows = (tmp_path / "run" / "exports" / "acquire.csv").read_text(encoding="utf-8").splitlines()
    header = rows[0].split(",")
    col = header.index("joint_6_deg")
    assert float(rows[1].split(",")[col]) == pytest.approx(math.degrees(q[0, 5]))


def test_a_straight_move_just_under_the_threshold_has_its_unwinding_checked_too() -> None:
    """A straight move ending within 2° under the unwinding threshold (355° here) may unwind in
    the run instead (a measured characterisation shifts joints by tenths of a degree): the plan
    keeps it straight and records the joint move it may become, whose path the dry run sweeps;
    a move further from the threshold has none."""
    setup = K.ArmSetup(K.arm("UR10e"), home_joints=np.radians([0, -90, 90, -90, -90, 0]))
    for end_deg, expect in ((354.0, True), (350.0, False)):
        q = np.repeat(setup.home_joints[None], 3, axis=0)
        q[:, 5] += np.radians([150, 300, end_deg])
        R, t = setup.from_base(*K.forward(setup.model, q))
        res = joint_path_checks(setup, JointLimits(limit_margin_rad=math.radians(5),
                                                   path_samples=12), R, t, setup.home_joints)
        assert not res.joint_move.any()
        has = np.isfinite(res.alternative).all(axis=1)
        assert list(has) == [False, False, expect]
        if expect:
            assert math.degrees(res.alternative[2, 5]) == pytest.approx(end_deg - 360, abs=1e-6)
            k, path = res.joint_move_samples(12, alternatives=True)
            assert list(k) == [2] and path.shape == (1, 12, 6)


def test_the_guard_takes_the_joints_the_robot_reports_before_a_move() -> None:
    """A resumed process planned its first moves from the home turns while the arm had taken
    the other turn of wrist 3 (found by the full-bsdf resume soak: a movel refused 2° from the
    limit). Before each move the guard now starts from the reported joints; a turn's
    difference drops the verified plan and is logged, a small one is the model's and kept."""
    from sequences.phases.common import JOINT_SYNC_TOLERANCE_DEG, _sync_joints

    logged: list[tuple[str, dict]] = []
    log = SimpleNamespace(warning=lambda e, **kw: logged.append((e, kw)))
    ctx = SimpleNamespace(log=log)
    planned = np.radians([87.6, -95.4, -91.9, 187.4, 87.8, 135.2])
    wound = planned + np.radians([0, 0, 0, 0, 0, -360.0])
    guard = SimpleNamespace(_joint_checked=lambda: True, joints=planned.copy(), plan="verified",
                            reported_joints=None)
    _sync_joints(ctx, guard, SimpleNamespace(joints=lambda: wound))
    assert np.allclose(guard.joints, wound) and guard.plan is None
    assert logged and logged[0][0] == "joints_differ_from_plan" and logged[0][1]["off_deg"] == 360
    near = wound + np.radians(0.5 * JOINT_SYNC_TOLERANCE_DEG)
    guard.plan = "verified"
    _sync_joints(ctx, guard, SimpleNamespace(joints=lambda: near))
    assert np.allclose(guard.joints, wound) and guard.plan == "verified" and len(logged) == 1

    def unread() -> None:
        raise RuntimeError("no joint readback")

    _sync_joints(ctx, guard, SimpleNamespace(joints=unread))  # the bookkeeping stands
    assert np.allclose(guard.joints, wound) and guard.plan == "verified"
    guard.joints = None  # nothing known yet: the reported joints, no warning
    _sync_joints(ctx, guard, SimpleNamespace(joints=lambda: planned))
    assert np.allclose(guard.joints, planned) and len(logged) == 1


def test_the_joints_are_read_once_per_robot_pose(tmp_path: Path, cli,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The point's joint record and the next move's sync read the same pose: the sync takes
    the record's reading (``MotionGuard.reported_joints``), so a demo run asks the robot for
    its joints once per move it checks (the moves it makes, and the park's turn check, which
    sends nothing when nothing is wound), not once per move and again per point."""
    import json

    from sim.twin.backends import SimRobot

    calls = [0]
    read = SimRobot.joints

    def counting(self: SimRobot) -> object:
        calls[0] += 1
        return read(self)

    monkeypatch.setattr(SimRobot, "joints", counting)
    rc, _, err = cli("run", "demo", "--out", tmp_path / "run", "--quiet")
    assert rc == 0, err
    events = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    moves = sum(e["event"] == "robot_move" for e in events)
    points = sum(e["event"] == "point_stored" for e in events)
    parks = sum(e["event"] == "reference" for e in events)
    assert points == 16 and 0 < calls[0] <= moves + parks + 1, (calls[0], moves, points)
