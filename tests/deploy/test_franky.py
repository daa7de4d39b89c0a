"""The real-arm backends (FrankyArm, FrankaHand) against franky-sim's libfranka-protocol simulator on loopback.

The arm runs the default `ImpedanceGains` (the gains tuned in the MuJoCo twin carry over unchanged). The
simulator's FR3 has joint friction (frictionloss ~1 Nm on the big joints), which bounds the steady-state error.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from polyumi.host.deploy.client import InProcessSource
from polyumi.host.deploy.controller import ImpedanceGains
from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig
from polyumi.host.deploy.loop import DeployConfig, run_episode
from polyumi.host.deploy.safety import SafetyConfig
from polyumi.host.deploy.types import Arm, ArmState, Gripper, SensorFrame, StateMonitor, StopReason, Trajectory
from polyumi.host.errors import RobotError, SafetyStop
from polyumi.learning.data.features import ACTION_HORIZON, RATE_HZ, RawObservation, action_chunk
from polyumi.learning.geometry import axis_angle_matrix, rotation_angle

pytest.importorskip("franky", reason="the FR3 backend needs franky-control: pip install franky-control")
pytest.importorskip("franky_sim", reason="the FR3 tests need franky-sim's simulator: pip install franky-sim")

from polyumi.host.deploy.franka_hand import FrankaHand
from polyumi.host.deploy.franky_arm import HOME_TOLERANCE_RAD, FrankyArm, tracker_gains

from .franky_support import SimServer, franky_sim_server

NOBODY = "127.254.254.254"  # a loopback address nothing listens on: connecting is refused at once


# Functions, not the properties: mypy would keep a narrowed property across the calls that change it.
def running(arm: FrankyArm) -> bool:
    return arm.running


def stopped(arm: FrankyArm) -> StopReason | None:
    return arm.stopped


def tripped(arm: FrankyArm) -> StopReason | None:
    return arm.tripped


def current_monitor(arm: FrankyArm) -> StateMonitor | None:
    return arm.monitor


@pytest.fixture(scope="module")
def server() -> Iterator[SimServer]:
    with franky_sim_server(reflex=True) as srv:
        yield srv


@pytest.fixture
def arm(server: SimServer) -> Iterator[FrankyArm]:
    with FrankyArm(server.host, realtime=False) as a:
        yield a


def test_libfranka_leaves_the_callers_thread_as_it_was(server: SimServer) -> None:
    """libfranka makes the thread that connects SCHED_FIFO 99 where it may (root here): the arm puts it back;
    only the feeder, the 1 kHz loop, runs real-time (conftest also checks every test for the test thread)."""
    import os

    from polyumi.host.deploy.franky_arm import keep_thread_scheduling

    before = os.sched_getscheduler(0)
    with FrankyArm(server.host, realtime=False) as arm:
        arm.hold()
        arm.wait_until(arm.now() + 0.1)
        assert os.sched_getscheduler(0) == before
        real_time = (os.SCHED_FIFO, os.SCHED_RR)  # (a library's SCHED_BATCH disk thread is not)
        rt = {int(t) for t in os.listdir("/proc/self/task") if os.sched_getscheduler(int(t)) in real_time}
        feeder = arm._thread
        assert feeder is not None and rt <= {feeder.native_id}, rt
    assert os.sched_getscheduler(0) == before
    try:
        with keep_thread_scheduling():
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))  # what libfranka does
    except PermissionError:
        pytest.skip("this user may not run real-time: libfranka cannot change the thread either")
    assert os.sched_getscheduler(0) == before


def test_gains_map_onto_frankys_tracker() -> None:
    ours = ImpedanceGains(translational_stiffness=[800.0, 900.0, 1000.0], rotational_stiffness=50.0,
                          translational_clip=0.03, rotational_clip=0.25, nullspace_stiffness=5.0,
                          damping_ratio=1.0, rotational_damping_ratio=1.0)
    g = tracker_gains(ours)
    assert g.stiffness.tolist() == [800.0, 900.0, 1000.0, 50.0, 50.0, 50.0]
    assert g.damping is None  # ζ = 1 for both: franky tracks the critical 2·sqrt(k) itself
    default = tracker_gains(ImpedanceGains())
    assert default.damping is not None
    np.testing.assert_allclose(default.damping, ImpedanceGains().damping)  # the vector, ζ per axis group
    assert g.max_delta_tau == pytest.approx(1.0)  # the FR3's 1000 Nm/s = libfranka's 1 Nm per 1 ms cycle
    assert g.translational_error_clip.tolist() == [0.03] * 3
    assert g.rotational_error_clip.tolist() == [0.25] * 3
    assert g.posture_stiffness.tolist() == [5.0] * 7
    np.testing.assert_array_equal(g.posture_damping, ours.nullspace_damping)
    soft = tracker_gains(ImpedanceGains(damping_ratio=0.7, rotational_damping_ratio=0.7, max_torque_rate=500.0))
    assert soft.damping is not None
    np.testing.assert_allclose(soft.damping, 2 * 0.7 * np.sqrt(soft.stiffness))
    assert soft.max_delta_tau == pytest.approx(0.5)


def test_connection_refused_is_a_robot_error() -> None:
    t0 = time.monotonic()
    with pytest.raises(RobotError, match=r"cannot connect.*FCI"):
        FrankyArm(NOBODY, realtime=False)
    with pytest.raises(RobotError, match=r"Franka Hand .*cannot connect"):
        FrankaHand(NOBODY)
    assert time.monotonic() - t0 < 5.0


def test_reaches_a_target(arm: FrankyArm) -> None:
    assert isinstance(arm, Arm)
    start = arm.state()
    assert start.q.shape == (7,) and start.external_wrench.shape == (6,)
    assert np.all(start.q > start.joint_lower) and np.all(start.q < start.joint_upper)
    target = start.tcp_pose.copy()
    target[:3, 3] += [0.03, -0.02, -0.02]  # 4.1 cm
    target[:3, :3] = axis_angle_matrix([0.0, 0.0, 1.0], 0.15) @ target[:3, :3]
    now = arm.now()
    arm.set_trajectory(Trajectory(times=np.array([now + 0.4]), poses=target[None]))
    assert running(arm)
    seen: list[ArmState] = []

    def monitor(state: ArmState) -> StopReason | None:
        seen.append(state)
        return None

    arm.wait_until(now + 1.8, monitor=monitor)
    end = arm.state()
    position_error = float(np.linalg.norm(end.tcp_pose[:3, 3] - target[:3, 3]))
    rotation_error = float(rotation_angle(end.tcp_pose[:3, :3].T @ target[:3, :3]))
    # Where friction stops the arm depends on the path it took: ~1 Nm of frictionloss on a big joint holds
    # ~2 N at the TCP, ~1 mm against 2000 N/m. Measured 1.8 mm on an idle machine, 3.1 mm once on a loaded one.
    assert position_error < 0.005, f"{position_error * 1e3:.2f} mm from the target"
    assert rotation_error < 0.02, f"{rotation_error:.4f} rad from the target"
    # The monitor saw a stream of fresh states (2 ms polls) and the path did not overshoot wildly.
    times = np.array([s.t for s in seen])
    assert len(seen) > 100 and np.all(np.diff(times) > 0)
    travel = np.array([s.tcp_pose[:3, 3] - start.tcp_pose[:3, 3] for s in seen])
    along = travel @ (target[:3, 3] - start.tcp_pose[:3, 3]) / 0.041**2
    assert along.max() < 1.15 and along[-1] > 0.9
    assert np.linalg.norm(end.tcp_twist[:3]) < 0.01  # at rest
    assert arm.ticks > 500  # the feeder kept updating the reference

    arm.stop(StopReason.DONE)
    assert not running(arm) and stopped(arm) is StopReason.DONE
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.5]), poses=start.tcp_pose[None]))
    assert not running(arm)  # ignored after stop() until reset(), like SimArm
    arm.reset()
    arm.hold()
    assert running(arm) and stopped(arm) is None
    arm.wait_until(arm.now() + 0.2)
    drift = float(np.linalg.norm(arm.state().tcp_pose[:3, 3] - end.tcp_pose[:3, 3]))
    assert drift < 0.002, f"holding drifted {drift * 1e3:.2f} mm"


def test_monitor_stops_the_arm_and_until_returns_early(arm: FrankyArm) -> None:
    arm.hold()
    t0 = arm.now()
    arm.wait_until(t0 + 5.0, until=lambda: arm.now() > t0 + 0.1)
    assert arm.now() - t0 < 2.0  # returned on `until`, long before the 5 s deadline
    calls = [0]

    def monitor(state: ArmState) -> StopReason | None:
        calls[0] += 1
        return StopReason.EXTERNAL_FORCE if calls[0] >= 20 else None

    with pytest.raises(SafetyStop) as info:
        arm.wait_until(arm.now() + 5.0, monitor=monitor)
    assert info.value.reason == StopReason.EXTERNAL_FORCE
    assert calls[0] == 20 and stopped(arm) is StopReason.EXTERNAL_FORCE and not running(arm)
    arm.stop(StopReason.DONE)  # idempotent: the first reason stays
    assert stopped(arm) is StopReason.EXTERNAL_FORCE


def test_monitor_runs_in_the_feeder_between_waits(arm: FrankyArm) -> None:
    """The loop is busy elsewhere (here: a plain sleep, not wait_until) when the monitor trips: the feeder holds
    the arm at once, and the next command raises SafetyStop."""
    arm.hold()
    start = arm.state().tcp_pose
    direction = np.array([0.0, 1.0, 0.0])
    trip: list[ArmState] = []
    calls = [0]

    def monitor(state: ArmState) -> StopReason | None:
        calls[0] += 1
        if float((state.tcp_pose[:3, 3] - start[:3, 3]) @ direction) > 0.01:
            trip.append(state)
            return StopReason.WORKSPACE
        return None

    now = arm.now()
    arm.wait_until(now + 5.0, monitor=monitor, until=lambda: calls[0] > 10)  # installs it; it stays the
    assert current_monitor(arm) is monitor and calls[0] > 10  # current monitor after returning
    target = start.copy()
    target[:3, 3] += 0.06 * direction  # 6 cm in 0.5 s: it trips at 1 cm, ~0.1 s in, moving at ~0.12 m/s
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.5]), poses=target[None]))
    samples: list[ArmState] = []
    t_end = time.monotonic() + 0.8
    while time.monotonic() < t_end + 5 and (time.monotonic() < t_end or not trip  # NOT in wait_until:
                                            or samples[-1].t < trip[0].t + 0.3):  # only the feeder watches
        samples.append(arm.state())
        time.sleep(0.005)
    assert len(trip) == 1 and tripped(arm) is StopReason.WORKSPACE
    assert running(arm)  # the feeder holds with the tracker; stopping it is the loop's next call
    trip_t, trip_p = trip[0].t, trip[0].tcp_pose[:3, 3]
    after = [s for s in samples if s.t > trip_t]
    beyond = max(float((s.tcp_pose[:3, 3] - trip_p) @ direction) for s in after)
    braking = [float(np.linalg.norm(s.tcp_twist[:3])) for s in after if s.t <= trip_t + 0.3]
    # Measured at ~0.15 m/s: 5-6 mm past the trip point, at rest after 0.07-0.15 s (the tracker brakes it; it
    # then creeps back to the held pose at ~1 cm/s).
    assert beyond < 0.01, f"went {beyond * 1e3:.1f} mm past the trip point"
    assert braking and min(braking) < 0.01, f"not at rest within 0.3 s of the trip: {min(braking, default=0):.3f} m/s"
    assert np.linalg.norm(arm.state().tcp_pose[:3, 3] - trip_p) < 0.01
    with pytest.raises(SafetyStop, match="monitor stopped the FR3") as info:
        arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.5]), poses=target[None]))
    assert info.value.reason == StopReason.WORKSPACE
    assert stopped(arm) is StopReason.WORKSPACE and not running(arm)
    with pytest.raises(SafetyStop):  # sticky until reset()
        arm.wait_until(arm.now() + 0.1)
    with pytest.raises(SafetyStop):
        arm.hold()
    arm.reset()
    assert tripped(arm) is None and current_monitor(arm) is None
    arm.hold()
    arm.wait_until(arm.now() + 0.05)
    assert running(arm)


def test_home_reaches_a_joint_posture(arm: FrankyArm) -> None:
    q0 = arm.state().q
    arm.hold()  # home() ends a running tracker first
    arm.wait_until(arm.now() + 0.05)
    goal = q0 + np.array([0.15, 0.0, 0.0, 0.1, 0.0, 0.0, -0.1])
    t0 = time.monotonic()
    arm.home(goal)  # the default 10 % speed
    took = time.monotonic() - t0
    assert not running(arm)
    error = float(np.abs(arm.state().q - goal).max())
    assert error <= HOME_TOLERANCE_RAD, f"{error:.4f} rad from the posture"
    assert took < 6.0, f"homing took {took:.1f} s"
    # The tracker restarts on the next command, without reset(), from where homing ended.
    arm.hold()
    arm.wait_until(arm.now() + 0.1)
    assert running(arm) and float(np.abs(arm.state().q - goal).max()) < 0.01  # the hold kept it there
    arm.home(q0, speed_factor=0.4)  # back, for the next tests
    assert float(np.abs(arm.state().q - q0).max()) <= HOME_TOLERANCE_RAD
    with pytest.raises(RobotError, match="outside the FR3 limits"):
        arm.home(q0 + np.array([0, 0, 0, 3.0, 0, 0, 0]))
    with pytest.raises(RobotError, match="7 finite"):
        arm.home(q0[:6])
    with pytest.raises(RobotError, match="speed_factor"):
        arm.home(q0, speed_factor=0.0)


def test_reflex_becomes_a_robot_error_until_recovered(server: SimServer, arm: FrankyArm) -> None:
    arm.hold()
    arm.wait_until(arm.now() + 0.1)
    server.reflex()  # what a collision does to an FR3: libfranka aborts the motion
    with pytest.raises(RobotError, match=r"motion aborted by reflex.*cartesian_reflex"):
        arm.wait_until(arm.now() + 3.0)
    assert stopped(arm) is StopReason.ROBOT_ERROR and not running(arm)
    message = arm.error
    assert message is not None and "\n" not in message
    arm.reset()
    with pytest.raises(RobotError, match="reflex"):  # sticky: reset() does not clear a libfranka error
        arm.hold()
    arm.recover()  # libfranka's automatic error recovery
    assert arm.error is None
    arm.hold()
    arm.wait_until(arm.now() + 0.1)
    assert running(arm)


def test_connection_loss_becomes_a_robot_error() -> None:
    with franky_sim_server() as doomed:
        arm = FrankyArm(doomed.host, realtime=False)
        hand = FrankaHand(doomed.host)
        arm.hold()
        arm.wait_until(arm.now() + 0.2)
        doomed.kill()
        t0 = time.monotonic()
        with pytest.raises(RobotError, match=r"the impedance tracker stopped: NetworkException.*Timeout"):
            arm.wait_until(arm.now() + 10.0)
        assert time.monotonic() - t0 < 4.0  # libfranka's UDP timeout is 1 s
        assert stopped(arm) is StopReason.ROBOT_ERROR and arm.error is not None and not running(arm)
        with pytest.raises(RobotError):  # sticky until recover()
            arm.set_trajectory(Trajectory(times=np.array([arm.now() + 1.0]), poses=np.eye(4)[None]))
        arm.close()
        arm.close()
        deadline = time.monotonic() + 4.0
        while hand.error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(RobotError, match="connection lost"):
            hand.command(0.01)
        hand.close()


class _Blind:
    """Black frames and silence on the arm's clock: the loop's sensor side without a gripper stream."""

    def __init__(self, arm: FrankyArm) -> None:
        self.arm = arm

    def read(self) -> SensorFrame:
        return SensorFrame(t=self.arm.now(), wrist=np.zeros((240, 320, 3), np.uint8),
                           tactile=np.zeros((162, 288, 3), np.uint8), audio=np.zeros(1600, np.float32))


class _Reach:
    """A policy that heads for `start_pose` + `offset` at `speed` m/s and opens the hand to `width`."""

    def __init__(self, offset: np.ndarray, width: float, speed: float = 0.05) -> None:
        self.offset, self.width, self.speed = offset, width, speed

    def reset(self, seed: int | None = None) -> None:
        pass

    def predict(self, obs: RawObservation) -> np.ndarray:
        pose = np.asarray(obs.poses[-1])
        goal = np.asarray(obs.start_pose)[:3, 3] + self.offset
        gap = goal - pose[:3, 3]
        steps = np.arange(1, ACTION_HORIZON + 1) / RATE_HZ * self.speed
        future = np.repeat(pose[None], ACTION_HORIZON, axis=0)
        dist = float(np.linalg.norm(gap))
        future[:, :3, 3] += gap[None] * (np.minimum(steps, dist) / max(dist, 1e-9))[:, None]
        return action_chunk(future, np.full(ACTION_HORIZON, self.width), pose, obs.widths[-1])


def test_runs_an_episode_through_the_deploy_loop(server: SimServer, arm: FrankyArm) -> None:
    """The real-arm backends behind the same loop, executor and safety filter as the simulation."""
    offset = np.array([0.0, 0.03, -0.02])
    source = InProcessSource(_Reach(offset, width=0.06))
    with FrankaHand(server.host) as hand:
        start = arm.state().tcp_pose
        try:
            result = run_episode(arm, hand, _Blind(arm), source, ChunkExecutor(ExecutorConfig()), SafetyConfig(),
                                 config=DeployConfig(duration_s=2.0))
        finally:
            source.close()
        assert result.stop_reason is StopReason.DONE, result.detail
        assert result.chunks >= 5
        assert stopped(arm) is StopReason.DONE and not running(arm)
        moved = arm.state().tcp_pose[:3, 3] - start[:3, 3]
        assert np.linalg.norm(moved - offset) < 0.004, f"moved {np.round(moved * 1e3, 1)} mm"
        assert hand.wait_idle(5.0) and hand.width() == pytest.approx(0.06, abs=0.005)


def test_hand_is_event_based(server: SimServer) -> None:
    with FrankaHand(server.host, deadband_m=0.005) as hand:
        assert isinstance(hand, Gripper)
        assert hand.max_width == pytest.approx(0.08)
        took = []

        def command(width: float) -> None:
            t0 = time.monotonic()
            hand.command(width)
            took.append(time.monotonic() - t0)

        command(0.07)
        command(0.072)  # inside the deadband of the newest target: dropped
        for width in (0.02, 0.05, 0.03):  # while the first move runs: each replaces the pending one
            time.sleep(0.05)
            command(width)
        assert sum(took) < 0.5, took  # command() never blocks on the hand (waiting for these moves: > 2 s)
        assert hand.busy and hand.target == pytest.approx(0.03)
        assert hand.wait_idle(8.0)
        assert hand.width() == pytest.approx(0.03, abs=0.004)
        assert (hand.sent, hand.ignored, hand.superseded, hand.failed) == (2, 1, 2, 0)
        hand.command(0.5)  # clipped to the stroke
        assert hand.target == pytest.approx(hand.max_width)
        assert hand.wait_idle(8.0)
        assert hand.width() > 0.06
