"""Actions the phases share: measure SMRs (averaged, retried on beam breaks), move the robot and
the stage with a checkpoint around each move and the safety limits checked before each move
(:class:`MotionGuard`), and the park pose used for the source reference.

Per-move checks of a whole plan: :meth:`MotionGuard.verify_plan` checks every move of an ordered
plan at once (the same checks as the per-move guard, vectorised: pose, stage and the keep-out
sweep from the previous β with the new pose held — which contains the robot move's check at the
previous β — with the run's characterisation) and remembers the verified commands; a move then
passes the guard on an exact equality test when it is the verified command ``k`` *and* the
guard's state is the one verified (same characterisation and limits, stage at the verified
start angle, for a stage move the verified pose held). Any other move — not in the plan,
different pose or β, after a failed move, a resumed or recomputed plan — gets the full check
as before. Both keep-out computations are lower bounds of the true clearance (sampled points
inflated by their spacing), so either passing means the move is clear."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bsdf_instrument.frames import Frame
from bsdf_instrument.joint_checks import JOINT_NAMES
from bsdf_instrument.limits import (
    SafetyLimits,
    Violation,
    check_correction,
    check_joint_move_paths,
    check_joints,
    check_pose,
    check_speed,
    check_stage,
    overlap_clearance,
    raise_if,
    sweep_clearance,
)
from drivers.errors import BeamBroken, ConfigurationError, LimitViolation, MeasurementError
from drivers.interfaces import Pose
from sequences import logs
from sequences.phases.context import RunContext

Arr = NDArray[np.float64]
BEAM_RETRIES = 3
#: commands per vectorised keep-out check in :meth:`MotionGuard.verify_plan` (bounds its memory)
VERIFY_CHUNK = 256
#: where the sample goes for the source reference when the bench is not the twin: the home pose
#: shifted along S1's +z (the twin's default); a bench file cannot name it yet (see docs).
DEFAULT_PARK_SHIFT_M = (0.0, 0.0, 0.6)


@dataclass(frozen=True)
class SmrMeasurement:
    """Averaged tracker coordinates (N,3) of named SMRs and the per-coordinate 1σ of one shot."""

    names: tuple[str, ...]
    points: Arr
    sigma_m: float


def measure_smrs(ctx: RunContext, names: Sequence[str], near: Arr, samples: int) -> SmrMeasurement:
    """Measure each SMR ``samples`` times (pointing at ``near``) and average.

    A broken beam is retried up to :data:`BEAM_RETRIES` times per shot (a person walking through
    the beam is routine); after that the BeamBroken error stops the phase.
    """
    tracker = ctx.instrument("tracker")
    pts = np.empty((len(names), 3))
    stds: list[float] = []
    for k, name in enumerate(names):
        shots = []
        for _ in range(int(samples)):
            for attempt in range(BEAM_RETRIES + 1):
                ctx.checkpoint()
                try:
                    p = tracker.measure(name, near=near[k])
                    break
                except BeamBroken as exc:
                    if attempt == BEAM_RETRIES:
                        raise
                    ctx.log.warning("beam_broken_retry", instrument="tracker", smr=name,
                                    attempt=attempt + 1, error=str(exc))
            shots.append(np.asarray(p.xyz, float))
            stds.append(float(np.sqrt(np.mean(np.square(p.std)))))
        pts[k] = np.mean(shots, axis=0)
    if not np.all(np.isfinite(pts)):
        raise MeasurementError(f"non-finite SMR coordinates for {list(names)}",
                               instrument="tracker")
    one_shot = float(np.sqrt(np.mean(np.square(stds)))) if stds else 0.0
    sigma = max(one_shot / np.sqrt(samples), 1e-9)
    return SmrMeasurement(tuple(names), pts, sigma)


def measure_s3(ctx: RunContext, char: Any, geometry: Any, plan: Any, k: int,
               samples: int) -> Any:
    """The tracker's fit of S3 in S0 (a FrameFit), its SMRs aimed at where command ``k`` of
    ``plan`` puts them: what calibrate and closed-loop fine control measure after a move."""
    from bsdf_instrument.planning import s3_from_points

    layout = geometry.layouts["S3"]
    near = char.s0_in_tracker.compose(plan.commanded_s3(k)).to_parent(layout.coords)
    m = measure_smrs(ctx, layout.names, near, samples)
    return s3_from_points(char, geometry, m.points, m.sigma_m)


#: how far (deg, any joint) the controller's IK may lie from the planned joints: the nominal
#: model against a controller's calibrated kinematics and the bench's measured arm placement
#: differ by hundredths of a degree; another branch or turn differs by tens
CONTROLLER_IK_TOLERANCE_DEG = 2.0


#: violation kinds that belong to a move (from the previous command), not to a pose alone: a
#: different visiting order can avoid them (the keep-out of the stage turning with the previous
#: pose held or from the previous β, and the joint path from the previous pose: straight-line
#: reach, joint limits wound up along the way, singularities, joint excursion, the unwinding
#: joint move's sweep)
MOVE_KINDS = frozenset({"keep_out", "joint_path", "joint_limit", "singularity", "joint_move"})


@dataclass(frozen=True, eq=False)
class VerifiedPlan:
    """Moves checked in advance by :meth:`MotionGuard.verify_plan`, in motion order: command k
    is the robot moving to flange (``rotation[k]``, ``translation[k]``) with the stage at
    ``beta_from[k]``, then the stage turning from ``beta_from[k]`` to ``beta[k]`` with that pose
    held. The commands are compared bit for bit (``tobytes``), and so is the fine-control
    correction a robot command carries (``r_corr``/``t_corr``, None when the plan was verified
    without corrections: a move that carries one then gets the full check); ``ok[k]`` is False
    where the check found a violation (that move gets the full check, which raises)."""

    char: Any
    limits: SafetyLimits
    rotation: Arr
    translation: Arr
    beta_from: Arr
    beta: Arr
    ok: NDArray[np.bool_]
    r_corr: Arr | None = None
    t_corr: Arr | None = None
    #: the joints after each robot move, followed in joint space (None: no joint checks)
    joints: Arr | None = None
    #: which robot moves are unwinding joint moves (``move_joint`` to ``joints[k]``)
    joint_move: NDArray[np.bool_] | None = None
    #: per command, whether the robot move from the previous command's pose (``start`` for
    #: command 0) and the stage move may run at the same time: the keep-out of both moving
    #: together (:func:`~bsdf_instrument.limits.overlap_clearance`) passed (None: not checked)
    overlap: NDArray[np.bool_] | None = None
    #: the flange pose held when the plan was verified (command 0 moves from it)
    start: tuple[Arr, Arr] | None = None
    #: per command, the check refused its move, not its pose alone (a violation of
    #: :data:`MOVE_KINDS`): another visiting order may avoid it (None: not recorded)
    refused_moves: NDArray[np.bool_] | None = None

    def overlaps(self, k: int, flange: tuple[Arr, Arr] | None) -> bool:
        """Command k may move robot and stage together, the robot starting from ``flange``
        (the pose held now) — exactly the start it was verified from."""
        if self.overlap is None or not (0 <= k < len(self.ok)) or not self.overlap[k]:
            return False
        start = self.start if k == 0 else (self.rotation[k - 1], self.translation[k - 1])
        return bool(flange is not None and start is not None
                    and np.asarray(flange[0], float).tobytes() == start[0].tobytes()
                    and np.asarray(flange[1], float).tobytes() == start[1].tobytes())

    def matches(self, k: int, rotation: Arr, translation: Arr, beta_from: float,
                correction: tuple[Arr, Arr] | None = None) -> bool:
        """Command k clear, with exactly this pose (and this correction, when one is given)
        and the stage starting at ``beta_from``."""
        if not (0 <= k < len(self.ok) and self.ok[k] and beta_from == self.beta_from[k]
                and self.rotation[k].tobytes() == np.asarray(rotation, float).tobytes()
                and self.translation[k].tobytes() == np.asarray(translation, float).tobytes()):
            return False
        if correction is None:
            return True
        return bool(self.r_corr is not None and self.t_corr is not None
                    and self.r_corr[k].tobytes() == np.asarray(correction[0], float).tobytes()
                    and self.t_corr[k].tobytes() == np.asarray(correction[1], float).tobytes())


@dataclass
class MotionGuard:
    """The bench's safety limits applied to every move as it is commanded (after the preflight
    of the whole sequence): workspace and sample envelope of the robot target, stage soft limits,
    the detector-arm keep-out for the robot moving at the current β and for the stage turning
    with the current pose held, and the requested speed. A violation raises
    :class:`~drivers.errors.LimitViolation` and nothing moves (the run faults through safing).

    Poses are placed with the run's characterisation once measured, the nominal one before.
    """

    limits: SafetyLimits
    geometry: Any
    beta: float | None = None
    flange: tuple[Arr, Arr] | None = None
    #: the bench's arm (joint-space checks with ``limits.joints``) and its joints as the guard
    #: follows them (None: not known yet — the home joints fix the branch)
    arm: Any = None
    joints: Arr | None = None
    next_joints: Arr | None = field(default=None, repr=False)
    #: the checked move is an unwinding joint move to ``next_joints`` (not a straight line)
    next_joint_move: bool = field(default=False, repr=False)
    #: the joints the robot reported since its last move (None: not read since it moved): the
    #: next move's :func:`_sync_joints` takes them instead of asking again
    reported_joints: Arr | None = field(default=None, repr=False)
    #: whether the robot answers ``inverse_kinematics`` (None: not asked yet)
    controller_ik: bool | None = None
    checked: int = 0
    #: moves passed on the equality test with the verified plan (a subset of ``checked``)
    verified_moves: int = 0
    plan: VerifiedPlan | None = field(default=None, repr=False)
    _nominal: Any = field(default=None, repr=False)

    def char(self, ctx: RunContext) -> Any:
        if ctx.characterisation is not None:
            return ctx.characterisation
        if self._nominal is None:
            from bsdf_instrument.dryrun import nominal_characterisation

            self._nominal = nominal_characterisation(self.geometry)
        return self._nominal

    def _placed(self, ctx: RunContext, rotation: Arr, translation: Arr
                ) -> tuple[Any, Frame, Arr]:
        char = self.char(ctx)
        flange = Frame(np.asarray(rotation, float), np.asarray(translation, float), "S2", "S1")
        s3 = char.s1_in_s0.compose(flange).compose(char.tool)
        fo = char.s1_in_s0.to_parent(np.asarray(translation, float)[None])[0]
        return char, s3, fo

    def _keep_out(self, char: Any, s3: Frame, fo: Arr, b0: float, b1: float) -> list[Violation]:
        if self.limits.keep_out is None:
            return []
        c = float(sweep_clearance(self.limits, char, s3.rotation, s3.origin, fo, b0, b1)[0])
        if math.isfinite(c) and c >= 0:
            return []
        where = (f"at β = {math.degrees(b1):.4g} deg" if b0 == b1 else
                 f"while the stage turns from β = {math.degrees(b0):.4g} to "
                 f"{math.degrees(b1):.4g} deg")
        return [Violation("keep_out", f"keep-out: clearance {c:.4g} m (< 0) between the detector "
                                      f"arm and the sample or robot {where}", c, 0.0, "m")]

    def _refresh(self, ctx: RunContext) -> None:
        """Ask the instruments where they are when the guard does not know (run start, or after
        a move that failed part-way)."""
        if self.beta is None and "stage" in ctx.instruments:
            try:
                stage: Any = ctx.instruments["stage"]
                self.beta = float(stage.position())
            except Exception:  # unknown stays unknown; that check is then skipped
                self.beta = None
        if self.flange is None and "robot" in ctx.instruments:
            try:
                robot: Any = ctx.instruments["robot"]
                pose = robot.current_pose()
                self.flange = (np.asarray(pose.rotation, float),
                               np.asarray(pose.translation, float))
            except Exception:
                self.flange = None

    def verify_plan(self, ctx: RunContext, rotations: Arr, translations: Arr, betas: Arr,
                    corrections: tuple[Arr, Arr] | None = None) -> int:
        """Check the ordered moves (flange rotations (N,3,3), translations (N,3) S2 in S1, stage
        angles (N,) rad; each point: robot, then stage) from the guard's current β at once, and
        remember them (:class:`VerifiedPlan`). ``corrections`` (R_corr (N,3,3), T_corr (N,3)):
        the fine-control correction in each robot command, checked against the bound. Returns
        how many moves were verified clear; the others keep the full per-move check. Nothing
        when the bench has no geometry or the stage angle is unknown."""
        self.plan = None
        if self.geometry is None:
            return 0
        self._refresh(ctx)
        if self.beta is None:
            return 0
        char = self.char(ctx)
        # own read-only copies: what was verified cannot change under the equality test
        R, t, b = (np.array(a, dtype=float).reshape(shape) for a, shape in
                   ((rotations, (-1, 3, 3)), (translations, (-1, 3)), (betas, (-1,))))
        rc = tc = None
        if corrections is not None:
            rc = np.array(corrections[0], dtype=float).reshape(-1, 3, 3)
            tc = np.array(corrections[1], dtype=float).reshape(-1, 3)
        for a in (R, t, b, rc, tc):
            if a is not None:
                a.setflags(write=False)
        n = len(b)
        b_from = np.concatenate([[self.beta], b[:-1]]) if n else np.zeros(0)
        ok = np.isfinite(b) & np.isfinite(b_from)
        refused = np.zeros(n, dtype=bool)  # moves (not poses) the check refused
        R1, o1 = char.s1_in_s0.rotation, char.s1_in_s0.origin
        Rt, ot = char.tool.rotation, char.tool.origin
        for s in range(0, n, VERIFY_CHUNK):  # chunks bound the temporaries' memory
            sl = slice(s, min(n, s + VERIFY_CHUNK))
            idx = np.arange(sl.start, sl.stop)
            R2 = R1 @ R[sl]  # S3 placed exactly as the per-move check places it (_placed)
            s3_R, s3_o = R2 @ Rt, o1 + t[sl] @ R1.T + R2 @ ot
            found = (check_pose(self.limits, R[sl], t[sl], s3_R, s3_o, index=idx)
                     + check_stage(self.limits, b[sl], index=idx))
            if rc is not None and tc is not None:
                found += check_correction(self.limits, rc[sl], tc[sl], index=idx)
            for v in found:
                if v.index is None:  # pragma: no cover - every row is labelled
                    ok[sl] = False
                else:
                    ok[v.index] = False
            if self.limits.keep_out is None:
                continue
            good = ok[sl]  # pose k held while the stage turns from β_from[k] to β[k]
            c = sweep_clearance(self.limits, char, np.where(good[:, None, None], s3_R, np.eye(3)),
                                np.where(good[:, None], s3_o, 0.0),
                                np.where(good[:, None], t[sl] @ R1.T + o1, 0.0),
                                np.where(good, b_from[sl], 0.0), np.where(good, b[sl], 0.0))
            ok[sl] = good & np.isfinite(c) & (c >= 0)
            refused[sl] = good & ~ok[sl]
        joints = joint_move = None
        if self._joint_checked() and n:
            idx = np.arange(n)
            found, _, res = check_joints(self.limits, self.arm, R, t, index=idx,
                                         joints_start=self.joints)
            found += check_joint_move_paths(self.limits, char, self.arm, res, b_from,
                                            index=idx)
            for v in found:
                if v.index is not None:
                    ok[v.index] = False
                    refused[v.index] |= v.kind in MOVE_KINDS
            joints, joint_move = res.joints, res.joint_move
        overlap, start = self._overlap(char, R, t, b_from, b, ok, joint_move)
        self.plan = VerifiedPlan(char, self.limits, R, t, b_from, b, ok, rc, tc, joints,
                                 joint_move, overlap, start, refused)
        return int(ok.sum())

    def _overlap(self, char: Any, R: Arr, t: Arr, b_from: Arr, b: Arr, ok: NDArray[np.bool_],
                 joint_move: NDArray[np.bool_] | None
                 ) -> tuple[NDArray[np.bool_] | None, tuple[Arr, Arr] | None]:
        """Which verified commands may move the robot (straight, from the previous pose) and the
        stage at the same time: a keep-out is configured and the sweep of both together is
        clear (:func:`overlap_clearance`). Command 0 starts from the pose held now (none
        known: in sequence). An unwinding joint move always runs alone."""
        n = len(b)
        if self.limits.keep_out is None or n == 0:
            return None, None
        start = None if self.flange is None else (
            np.array(self.flange[0], float), np.array(self.flange[1], float))
        Ra = np.concatenate([(np.eye(3) if start is None else start[0])[None], R[:-1]])
        ta = np.concatenate([(np.zeros(3) if start is None else start[1])[None], t[:-1]])
        cand = ok.copy()
        cand[0] &= start is not None
        if joint_move is not None:
            cand &= ~np.asarray(joint_move, bool)
        overlap = np.zeros(n, dtype=bool)
        if cand.any():
            c = overlap_clearance(self.limits, char, Ra[cand], ta[cand], R[cand], t[cand],
                                  b_from[cand], b[cand])
            overlap[cand] = np.isfinite(c) & (c >= 0)
        overlap.setflags(write=False)
        return overlap, start

    def _joint_checked(self) -> bool:
        return self.arm is not None and self.limits.joints is not None

    def _check_joints(self, ctx: RunContext, rotation: Arr, translation: Arr,
                      home_turns: bool = False) -> tuple[list[Violation], Arr | None, bool]:
        """The move from the guard's joints to this flange pose, in joint space: a straight
        line, or an unwinding joint move (its path swept against the limits at the guard's β).
        Returns the violations, the joints after it and whether it is a joint move."""
        if not self._joint_checked():
            return [], None, False
        if self.joints is None and self.flange is not None:  # a pose held: start there
            found, _, res = check_joints(self.limits, self.arm, *self.flange)
            if not found:
                self.joints = res.joints[0]
        found, _, res = check_joints(self.limits, self.arm, rotation, translation,
                                     joints_start=self.joints, home_turns=home_turns)
        unwinding = bool(res.joint_move[0])
        if unwinding and self.geometry is not None:
            self._refresh(ctx)
            held = np.nan if self.beta is None else self.beta
            found += check_joint_move_paths(self.limits, self.char(ctx), self.arm, res,
                                            [held])
        return found, res.joints[0], unwinding

    def _verified(self, ctx: RunContext, k: int | None) -> VerifiedPlan | None:
        """The verified plan when command ``k`` of it is clear and still checked against the
        run's characterisation and these limits, else None."""
        plan = self.plan
        if k is None or plan is None or plan.limits is not self.limits or self.geometry is None:
            return None
        char = ctx.characterisation if ctx.characterisation is not None else self._nominal
        return plan if char is plan.char else None

    def check_robot(self, ctx: RunContext, rotation: Arr, translation: Arr, *,
                    planned: int | None = None,
                    correction: tuple[Arr, Arr] | None = None,
                    home_turns: bool = False) -> None:
        """Full check of moving the flange to (rotation, translation) at the current β, with
        the fine-control ``correction`` (R_corr, T_corr) it carries against the bound — or,
        when this is command ``planned`` of the verified plan from its verified β, the equality
        test only (the plan's corrections were checked with it)."""
        plan = self._verified(ctx, planned)
        if (plan is not None and planned is not None and self.beta is not None
                and plan.matches(planned, rotation, translation, self.beta, correction)):
            self.checked += 1
            self.verified_moves += 1
            self.next_joints = None if plan.joints is None else plan.joints[planned]
            self.next_joint_move = bool(plan.joint_move is not None
                                        and plan.joint_move[planned])
            return
        found = ([] if correction is None else
                 check_correction(self.limits, correction[0], correction[1]))
        joint_found, self.next_joints, self.next_joint_move = self._check_joints(
            ctx, rotation, translation, home_turns)
        found += joint_found
        if self.geometry is None:
            self.checked += 1
            raise_if(found)
            return
        self._refresh(ctx)
        char, s3, fo = self._placed(ctx, rotation, translation)
        found += check_pose(self.limits, rotation, translation, s3.rotation, s3.origin)
        if self.beta is not None:
            found += self._keep_out(char, s3, fo, self.beta, self.beta)
        self.checked += 1
        raise_if(found)

    def check_together(self, ctx: RunContext, rotation: Arr, translation: Arr, beta: float, *,
                       planned: int, correction: tuple[Arr, Arr] | None = None) -> bool:
        """Whether command ``planned`` may move the robot to (rotation, translation) and the
        stage to ``beta`` at the same time: it is that verified command (pose, correction,
        β, from its verified β and, for the robot, from its verified start pose) and the
        keep-out of both moving together passed (:attr:`VerifiedPlan.overlap`). True counts
        both moves checked; False checks nothing (the caller moves in sequence)."""
        plan = self._verified(ctx, planned)
        if (plan is None or self.beta is None
                or not plan.overlaps(planned, self.flange)
                or not plan.matches(planned, rotation, translation, self.beta, correction)
                or float(beta) != plan.beta[planned]):
            return False
        self.checked += 2
        self.verified_moves += 2
        self.next_joints = None if plan.joints is None else plan.joints[planned]
        self.next_joint_move = False  # an unwinding move is never overlapped
        return True

    def check_stage(self, ctx: RunContext, beta: float, *, planned: int | None = None) -> None:
        """Full check of turning the stage to ``beta`` with the current pose held — or, when
        this is command ``planned`` of the verified plan with its pose held and from its
        verified β, the equality test only."""
        plan = self._verified(ctx, planned)
        if (plan is not None and planned is not None and self.beta is not None
                and self.flange is not None and plan.matches(planned, *self.flange, self.beta)
                and float(beta) == plan.beta[planned]):
            self.checked += 1
            self.verified_moves += 1
            return
        found = check_stage(self.limits, beta)
        if self.geometry is not None:
            self._refresh(ctx)
        if self.geometry is not None and self.flange is not None and math.isfinite(beta):
            char, s3, fo = self._placed(ctx, *self.flange)
            start = beta if self.beta is None else self.beta
            found += self._keep_out(char, s3, fo, start, float(beta))
        self.checked += 1
        raise_if(found)


def guarded_limits(bench: Any) -> SafetyLimits | None:
    """The bench's safety limits, None when it has none at all (then no guard checks moves)."""
    limits = getattr(bench, "safety_limits", None)
    if not isinstance(limits, SafetyLimits) or limits == SafetyLimits():
        return None
    return limits


def motion_guard(ctx: RunContext) -> MotionGuard | None:
    """The run's guard (kept on the context), None when the bench has no limits at all."""
    guard = getattr(ctx, "guard", None)
    if guard is None:
        limits = guarded_limits(ctx.bench)
        if limits is None:
            return None
        guard = MotionGuard(limits, getattr(ctx.bench, "geometry", None),
                            arm=getattr(ctx.bench, "arm", None))
        ctx.guard = guard  # type: ignore[attr-defined]
    return guard if isinstance(guard, MotionGuard) else None


def await_commits(ctx: RunContext) -> None:
    """Before a motion command: wait until no point's commit is pending in the store's point
    writer (:class:`bsdf_instrument.store.PointWriter`) and report the committed points; a
    failed commit raises here, before anything moves. The commit runs meanwhile, beside the
    checks before the command (joint sync, the guard, the controller's IK): a crash costs no
    more moves than with the commit on the phase's path."""
    settle = getattr(getattr(ctx, "store", None), "settle_points", None)
    if settle is not None:
        settle()


def move_robot(ctx: RunContext, rotation: Arr, translation: Arr, *,
               speed: float | None = None, acceleration: float | None = None,
               planned: int | None = None, correction: tuple[Arr, Arr] | None = None,
               home_turns: bool = False) -> Pose:
    """Move the flange (S2 in S1) after the limit checks; checkpoint before and after (abort
    stops a long move). ``speed``/``acceleration`` (m/s, m/s²) are refused above the limits.
    ``planned``: this is command k of the guard's verified plan (see :class:`MotionGuard`).
    ``correction``: the fine-control (R_corr, T_corr) the command carries, checked against
    ``limits.correction`` (every phase that moves with a correction passes it).
    ``home_turns``: the flange is at (rotation, translation) already (the park); with joint
    checks, when a joint is a turn away from the home joints' turn, a joint move at this pose
    takes it back; otherwise nothing is sent."""
    robot = ctx.instrument("robot")
    ctx.checkpoint()
    guard = motion_guard(ctx)
    if guard is not None:
        raise_if(check_speed(guard.limits, speed, acceleration))
        _sync_joints(ctx, guard, robot)
        guard.check_robot(ctx, rotation, translation, planned=planned, correction=correction,
                          home_turns=home_turns)
    if home_turns and (guard is None or not guard.next_joint_move):
        # nothing wound (or no joint checks): the arm holds the pose, nothing is sent
        if guard is not None and guard.next_joints is not None:
            guard.joints = guard.next_joints
        return robot.current_pose()
    kwargs = {k: v for k, v in (("speed", speed), ("acceleration", acceleration)) if v is not None}
    with logs.bound(instrument="robot"):
        target_joints, unwinding = None, False
        from_joints = None
        if guard is not None:
            guard.flange = None  # unknown while moving: a failed move leaves no held pose
            guard.reported_joints = None
            from_joints = guard.joints
            target_joints, guard.joints = guard.next_joints, None
            unwinding = guard.next_joint_move and target_joints is not None
        pose = Pose(rotation, translation)
        if guard is not None and target_joints is not None and guard.controller_ik is not False:
            _ask_controller_ik(ctx, guard, robot, pose, target_joints)
        await_commits(ctx)  # no motion while a point is uncommitted
        ctx.log.debug("robot_move", joint_move=bool(unwinding))  # the count resume tests use
        if unwinding:  # a joint turned back a whole turn: movej, at the robot's joint speeds
            assert target_joints is not None
            ctx.log.info("unwinding_joint_move",
                         joints_deg=np.round(np.degrees(target_joints), 3).tolist(),
                         from_deg=None if from_joints is None else
                         np.round(np.degrees(from_joints), 3).tolist())
            actual = robot.move_joint(pose, near=target_joints)
        else:
            actual = robot.move_to(pose, **kwargs)
        if guard is not None:
            guard.flange = (np.asarray(rotation, float), np.asarray(translation, float))
            guard.joints = target_joints
    ctx.checkpoint()
    return actual


#: how far (deg, any joint) the arm's reported joints may lie from the guard's before the
#: guard takes the reported ones (the planner's bookkeeping against the controller's readback)
JOINT_SYNC_TOLERANCE_DEG = 1.0


def _sync_joints(ctx: RunContext, guard: MotionGuard, robot: Any) -> None:
    """Before a move is checked in joint space, the guard starts from the joints the robot
    reports, where it reports them: a process that resumes a run, a controller moved by hand or
    an arm that took another turn than planned leave the planner's bookkeeping wrong, and a
    straight move planned from the wrong turn can wind a joint past its limit. When they
    differ by more than :data:`JOINT_SYNC_TOLERANCE_DEG`, the verified plan (computed from the
    guard's joints) is dropped: the moves from here get the full check."""
    if not guard._joint_checked():
        return
    q = guard.reported_joints
    if q is None:
        try:
            q = _read_joints(robot)
        except Exception:  # a back end that does not report joints keeps the bookkeeping
            return
    if q is None:
        return
    if guard.joints is not None:
        off = float(np.degrees(np.max(np.abs(q - np.asarray(guard.joints, float)))))
        if off <= JOINT_SYNC_TOLERANCE_DEG:
            return
        ctx.log.warning("joints_differ_from_plan", instrument="robot", off_deg=round(off, 3),
                        reported_deg=np.round(np.degrees(q), 3).tolist(),
                        planned_deg=np.round(np.degrees(guard.joints), 3).tolist())
        guard.plan = None
    guard.joints = q


def _ask_controller_ik(ctx: RunContext, guard: MotionGuard, robot: Any, pose: Pose,
                       planned: Arr) -> None:
    """The robot controller's own IK of the target, nearest the planned joints, against the
    plan (the model's nominal kinematics and the bench's arm placement): no solution, or a
    joint more than :data:`CONTROLLER_IK_TOLERANCE_DEG` away (another branch or turn, or a
    wrong ``arm:`` section), refuses the move before it is sent. A back end that cannot be
    asked is not asked again."""
    try:
        q = robot.inverse_kinematics(pose, planned)
    except NotImplementedError as exc:
        guard.controller_ik = False
        ctx.log.info("controller_ik_unavailable", instrument="robot", reason=str(exc))
        return
    if guard.controller_ik is None:
        ctx.log.info("controller_ik_checked", instrument="robot")
    guard.controller_ik = True
    where = np.round(pose.translation, 4).tolist()
    if q is None:
        raise LimitViolation(
            f"the robot controller has no inverse kinematics solution for the flange pose "
            f"{where} m (S1) that the plan reaches on the model's arm; nothing was moved",
            instrument="robot", hint="check the bench file's arm: section (model, base_in_s1) "
                                     "against the robot's installation")
    diff = np.degrees(np.abs(np.asarray(q, float) - planned))
    j = int(np.argmax(diff))
    if diff[j] > CONTROLLER_IK_TOLERANCE_DEG:
        raise LimitViolation(
            f"the robot controller's IK for the flange pose {where} m (S1) differs from the "
            f"plan by {diff[j]:.3g} deg on the {JOINT_NAMES[j]} joint (tolerance "
            f"{CONTROLLER_IK_TOLERANCE_DEG:g} deg): another branch or turn than planned; "
            "nothing was moved", instrument="robot",
            hint="check the bench file's arm: section (base_in_s1, home_joints_deg) against "
                 "the robot's installation and its joints now")


def robot_joints(ctx: RunContext) -> tuple[float, ...] | None:
    """The arm's joints (rad) as the robot reports them, for the point being measured; None
    when its back end does not report joints or the read fails (the point is still taken: the
    joints are a record, not a measurement input)."""
    robot: Any = ctx.instrument("robot")
    try:
        q = _read_joints(robot)
    except Exception as exc:  # a failed read must not cost the point
        ctx.log.warning("robot_joints_unread", instrument="robot", error=str(exc))
        return None
    if q is None:
        return None
    guard = motion_guard(ctx)
    if guard is not None:  # the arm holds this pose until its next move: that move's sync
        guard.reported_joints = q
    return tuple(float(v) for v in q)


def _read_joints(robot: Any) -> Arr | None:
    """The robot's reported joints (6, rad), None when its back end reports none or not six
    finite values; a failed read raises."""
    q = robot.joints()
    if q is None:
        return None
    q = np.asarray(q, float)
    return q if q.shape == (6,) and np.all(np.isfinite(q)) else None


def move_stage(ctx: RunContext, beta: float, *, planned: int | None = None) -> float:
    """Turn the stage to ``beta`` (rad) after the limit checks, with a checkpoint around it.
    ``planned``: this is command k of the guard's verified plan (see :class:`MotionGuard`)."""
    stage = ctx.instrument("stage")
    ctx.checkpoint()
    guard = motion_guard(ctx)
    if guard is not None:
        guard.check_stage(ctx, float(beta), planned=planned)
    with logs.bound(instrument="stage"):
        if guard is not None:
            guard.beta = None
        await_commits(ctx)  # no motion while a point is uncommitted
        ctx.log.debug("stage_move", beta_deg=math.degrees(beta))
        got = float(stage.move_to(float(beta), wait=True))
        if guard is not None:
            guard.beta = float(beta)
    ctx.checkpoint()
    return got


def move_together(ctx: RunContext, rotation: Arr, translation: Arr, beta: float, *,
                  planned: int, correction: tuple[Arr, Arr] | None = None) -> float | None:
    """Move the robot (straight, to the flange pose) and the stage (to ``beta``) at the same
    time, when command ``planned`` of the guard's verified plan may
    (:meth:`MotionGuard.check_together`: the keep-out of both moving together, any timing)
    and the robot's back end starts a move without waiting (``concurrent_moves``). Returns
    the stage's settled β, or None when they may not — nothing was moved, the caller moves
    in sequence (:func:`move_robot`, then :func:`move_stage`).

    Safety: a fault in either move (a protective stop, a stage following error or limit, a
    timeout, an abort) stops both, then raises; the guard then knows neither pose nor β, so
    every later move gets the full check. The check covered every robot pose along the move
    with every stage angle along the sweep, so wherever either one stops, the other was clear."""
    robot, stage = ctx.instrument("robot"), ctx.instrument("stage")
    guard = motion_guard(ctx)
    if guard is None or not getattr(robot, "concurrent_moves", False):
        return None
    ctx.checkpoint()
    _sync_joints(ctx, guard, robot)  # a plan from joints the arm does not have is dropped
    if not guard.check_together(ctx, rotation, translation, beta, planned=planned,
                                correction=correction):
        return None
    target_joints = guard.next_joints
    guard.flange = guard.beta = None  # unknown while moving: a failed move leaves neither
    guard.joints = guard.reported_joints = None
    pose = Pose(rotation, translation)
    if target_joints is not None and guard.controller_ik is not False:
        with logs.bound(instrument="robot"):
            _ask_controller_ik(ctx, guard, robot, pose, target_joints)
    await_commits(ctx)  # no motion while a point is uncommitted
    # one record for both (the stage's target on the robot's): a log line per point less
    ctx.log.debug("robot_move", joint_move=False, overlapped=True, beta_deg=math.degrees(beta))
    try:
        with logs.bound(instrument="robot"):
            robot.start_move(pose)
        with logs.bound(instrument="stage"):
            stage.move_to(float(beta), wait=False)
        with logs.bound(instrument="robot"):
            robot.wait_move()
        with logs.bound(instrument="stage"):
            got = float(stage.wait())
    except BaseException:
        for inst in (robot, stage):
            with contextlib.suppress(Exception):
                inst.stop()
        raise
    guard.flange = (np.asarray(rotation, float), np.asarray(translation, float))
    guard.joints = target_joints
    guard.beta = float(beta)
    ctx.checkpoint()
    return got


def park_pose(ctx: RunContext) -> Frame:
    """The flange pose that takes the sample out of the beam (source reference, dark)."""
    twin_park = getattr(ctx.twin, "park_pose", None)
    if isinstance(twin_park, Frame):
        return twin_park
    geometry = ctx.bench.geometry
    if geometry is None:
        raise ConfigurationError("the bench has no geometry section", field="geometry")
    home = geometry.home
    park = geometry.extras.get("park_shift_m", DEFAULT_PARK_SHIFT_M)
    return Frame(home.rotation, home.origin + np.asarray(park, float), "S2", "S1")


def require_geometry(ctx: RunContext):  # type: ignore[no-untyped-def]
    if ctx.bench.geometry is None:
        raise ConfigurationError("this phase needs the bench geometry", file=str(ctx.bench.path),
                                 field="geometry", hint="add a geometry section to the bench file")
    return ctx.bench.geometry
