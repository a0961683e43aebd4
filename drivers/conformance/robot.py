"""The RobotController contract, run against every robot back end.

Subclass :class:`RobotConformance` in a test module, provide a fixture ``instrument`` (a
connected back end, powered or not) and, if the back end can, override :meth:`inject_fault`.
Fault kinds:

- ``"protective_stop"``: the NEXT ``move_to`` is interrupted by a protective stop shortly after
  it starts (the arm stops where it is; safety mode PROTECTIVE_STOP until ``reset_fault``).

Moves are small (2 cm, ~1°) around the pose the robot is at, so any reachable start works.
Tolerances are class attributes a subclass may tighten to its driver's settings.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.errors import BenchError, MotionError, ProtectiveStop
from drivers.interfaces import Identity, InstrumentStatus, Pose, RobotController


class RobotConformance:
    """Contract tests; not collected by itself (no ``Test`` prefix)."""

    #: how close the settled pose must be to the target (m, rad)
    position_tolerance: float = 1e-3
    angle_tolerance: float = 2e-3
    #: wall-clock seconds a protective stop may take to surface as ProtectiveStop
    stop_latency_s: float = 5.0

    def inject_fault(self, kind: str) -> bool:
        """Arm fault ``kind`` on the back end; False if this back end cannot."""
        return False

    @staticmethod
    def offset(pose: Pose, dxyz: tuple[float, float, float], drotvec: tuple[float, float, float]
               ) -> Pose:
        """``pose`` translated by ``dxyz`` (m, base frame) and rotated by ``drotvec`` (tool)."""
        rot = Rotation.from_matrix(pose.rotation) * Rotation.from_rotvec(drotvec)
        return Pose(rot.as_matrix(), pose.translation + np.asarray(dxyz))

    def _ready(self, robot: RobotController) -> Pose:
        robot.power_on()
        return robot.current_pose()

    def _assert_close(self, actual: Pose, target: Pose) -> None:
        dp, da = actual.distance_to(target)
        assert dp <= self.position_tolerance, f"settled {dp * 1e3:.4f} mm from the target"
        assert da <= self.angle_tolerance, f"settled {math.degrees(da) * 3600:.2f} arcsec off"

    # -- identity and state ---------------------------------------------------------------
    def test_identify(self, instrument: RobotController) -> None:
        ident = instrument.identify()
        assert isinstance(ident, Identity)
        assert ident.vendor and ident.model
        assert instrument.connected

    def test_power_on_is_idempotent(self, instrument: RobotController) -> None:
        instrument.power_on()
        instrument.power_on()
        assert instrument.fault() is None
        assert isinstance(instrument.status(), InstrumentStatus)
        assert instrument.status().ok

    def test_current_pose_is_si(self, instrument: RobotController) -> None:
        pose = self._ready(instrument)
        assert isinstance(pose, Pose)
        assert np.allclose(pose.rotation @ pose.rotation.T, np.eye(3), atol=1e-9)
        assert 0.0 < float(np.linalg.norm(pose.translation)) < 5.0, "translation not in metres?"

    # -- motion ---------------------------------------------------------------------------
    def test_move_to_returns_settled_pose_within_tolerance(
        self, instrument: RobotController
    ) -> None:
        start = self._ready(instrument)
        target = self.offset(start, (0.02, -0.01, 0.015), (0.0, 0.01, 0.015))
        settled = instrument.move_to(target, speed=0.25, acceleration=2.0, timeout=10.0)
        assert isinstance(settled, Pose)
        self._assert_close(settled, target)
        self._assert_close(instrument.current_pose(), target)
        assert instrument.is_moving() is False

    def test_stop_is_safe_at_rest(self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        instrument.stop()
        instrument.safe()
        assert instrument.fault() is None
        self._assert_close(instrument.current_pose(), start)

    def test_bad_speed_is_our_error_and_moves_nothing(self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        target = self.offset(start, (0.01, 0.0, 0.0), (0.0, 0.0, 0.0))
        with pytest.raises(BenchError):
            instrument.move_to(target, speed=float("nan"))
        self._assert_close(instrument.current_pose(), start)

    def test_protective_stop_then_reset(self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        if not self.inject_fault("protective_stop"):
            pytest.skip("back end cannot inject a protective stop")
        far = self.offset(start, (0.2, 0.0, 0.0), (0.0, 0.0, 0.0))
        t0 = time.monotonic()
        with pytest.raises(ProtectiveStop) as info:
            instrument.move_to(far, speed=0.05, acceleration=1.0, timeout=30.0)
        assert time.monotonic() - t0 < self.stop_latency_s
        assert "PROTECTIVE_STOP" in str(info.value)
        assert instrument.fault() == "PROTECTIVE_STOP"
        stopped = instrument.current_pose()
        assert stopped.distance_to(far)[0] > 0.1, "the arm did not stop where it was"
        instrument.reset_fault()
        assert instrument.fault() is None
        back = instrument.move_to(start, speed=0.25, acceleration=2.0, timeout=10.0)
        self._assert_close(back, start)

    # -- started moves (the acquire phase overlaps them with the stage) --------------------
    def test_start_move_then_wait_move_settles(self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        target = self.offset(start, (0.03, 0.0, -0.01), (0.0, 0.0, 0.01))
        instrument.start_move(target, speed=0.05, acceleration=1.0, timeout=30.0)
        if instrument.concurrent_moves:  # it returned while the arm moves: not there yet
            assert instrument.current_pose().distance_to(target)[0] > 1e-3
        settled = instrument.wait_move()
        self._assert_close(settled, target)
        self._assert_close(instrument.current_pose(), target)
        assert instrument.is_moving() is False
        back = instrument.move_to(start, speed=0.25, acceleration=2.0, timeout=10.0)
        self._assert_close(back, start)

    def test_wait_move_without_a_started_move_is_our_error(
        self, instrument: RobotController
    ) -> None:
        self._ready(instrument)
        with pytest.raises(BenchError):
            instrument.wait_move()

    def test_protective_stop_in_a_started_move_surfaces_at_wait(
        self, instrument: RobotController
    ) -> None:
        start = self._ready(instrument)
        if not self.inject_fault("protective_stop"):
            pytest.skip("back end cannot inject a protective stop")
        far = self.offset(start, (0.2, 0.0, 0.0), (0.0, 0.0, 0.0))
        t0 = time.monotonic()
        with pytest.raises(ProtectiveStop):
            instrument.start_move(far, speed=0.05, acceleration=1.0, timeout=30.0)
            instrument.wait_move()
        assert time.monotonic() - t0 < self.stop_latency_s
        assert instrument.fault() == "PROTECTIVE_STOP"
        instrument.reset_fault()
        back = instrument.move_to(start, speed=0.25, acceleration=2.0, timeout=10.0)
        self._assert_close(back, start)

    # -- joints (back ends that have them) ------------------------------------------------
    def test_joints_and_controller_ik_agree_at_the_current_pose(
            self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        q = instrument.joints()
        if q is None:
            pytest.skip("back end reports no joints")
        q = np.asarray(q, float)
        assert q.shape == (6,) and np.all(np.isfinite(q))
        try:
            solution = instrument.inverse_kinematics(start, q)
        except NotImplementedError:
            return  # the controller cannot be asked: nothing more to agree on
        assert solution is not None, "no IK solution at the pose the arm is at"
        assert np.max(np.abs(np.asarray(solution) - q)) < 1e-3

    def test_move_joint_lands_on_the_pose_near_the_given_joints(
            self, instrument: RobotController) -> None:
        start = self._ready(instrument)
        q = instrument.joints()
        if q is None:
            pytest.skip("back end reports no joints")
        target = self.offset(start, (0.02, 0.0, 0.0), (0.0, 0.0, math.radians(1.0)))
        try:
            settled = instrument.move_joint(target, near=q, timeout=30.0)
        except MotionError as exc:
            if "no joint-interpolated moves" in str(exc):
                pytest.skip("back end has no joint moves")
            raise
        self._assert_close(settled, target)
        after = np.asarray(instrument.joints(), float)
        assert np.max(np.abs(after - np.asarray(q))) < math.pi  # the same turns as near
        with pytest.raises(BenchError):
            instrument.move_joint(start, near=[0.0] * 5)
