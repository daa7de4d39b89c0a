"""The Cartesian impedance law (pure numpy) and the simulated FR3 tracking with it (docs/controller.md bounds)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from polyumi.host.deploy.controller import (
    FR3_TORQUE_LIMITS,
    CartesianImpedance,
    DynamicsSample,
    ImpedanceGains,
    rotation_error,
)
from polyumi.host.deploy.types import Arm, Gripper, StopReason, Trajectory
from polyumi.host.errors import DeployError, SafetyStop
from polyumi.learning.geometry import axis_angle_matrix, make_pose, random_rotations

if TYPE_CHECKING:
    from polyumi.host.sim.robot import SimArm
    from polyumi.host.sim.scene import Scene

# The tracking bounds documented in docs/controller.md (default gains, MuJoCo twin with the FR3's joint friction).
STEP_SETTLE_S = 0.8  # a 5 cm step settles within 4 mm after this long
STEP_BAND_M = 0.004
STEP_OVERSHOOT_M = 0.001  # the step never passes the target (measured: it stops 1.3-2.4 mm short)
STEP_FINAL_M = 0.0035  # friction leaves 1.8-3.0 mm after 1 s
CIRCLE_RMS_M = 0.0055  # r = 5 cm circle at 0.16 m/s, ±0.3 rad of yaw, 10 Hz waypoints
CIRCLE_ROT_RMS_RAD = math.radians(1.0)
LINE_RMS_M = 0.005  # 0.1 m/s straight line


# -- the law on synthetic dynamics -----------------------------------------------------------------------------
def _sample(seed: int = 0) -> DynamicsSample:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(7, 7))
    s = DynamicsSample.zeros()
    s.mass[:] = a @ a.T + 7 * np.eye(7)  # symmetric positive definite
    s.jacobian[:] = rng.normal(size=(6, 7))
    s.q[:] = rng.normal(scale=0.5, size=7)
    s.tcp_pose[:] = make_pose(random_rotations(rng, 1)[0], [0.4, 0.0, 0.3])
    return s


def _free_gains(**kw: float) -> ImpedanceGains:
    """No rate limit / saturation in the way, unless asked."""
    base: dict[str, float] = {"max_torque_rate": 1e9, "torque_limits": 1e9, "nullspace_stiffness": 0.0,
                              "nullspace_damping": 0.0}
    base.update(kw)
    return ImpedanceGains(**base)


def test_gains_validate_and_broadcast() -> None:
    g = ImpedanceGains(translational_stiffness=400.0, rotational_stiffness=[10.0, 20.0, 30.0])
    np.testing.assert_allclose(g.stiffness, [400, 400, 400, 10, 20, 30])
    np.testing.assert_allclose(g.damping, 2 * np.repeat([2.0, 1.0], 3) * np.sqrt(g.stiffness))
    soft = ImpedanceGains(damping_ratio=0.7, rotational_damping_ratio=0.5)
    np.testing.assert_allclose(soft.damping, 2 * np.repeat([0.7, 0.5], 3) * np.sqrt(soft.stiffness))
    np.testing.assert_allclose(ImpedanceGains().torque_limits, FR3_TORQUE_LIMITS)
    with pytest.raises(DeployError, match="translational_stiffness"):
        ImpedanceGains(translational_stiffness=[1.0, 2.0])
    with pytest.raises(DeployError, match="non-negative"):
        ImpedanceGains(nullspace_stiffness=-1.0)
    with pytest.raises(DeployError, match="clips"):
        ImpedanceGains(translational_clip=0.0)
    with pytest.raises(DeployError, match="max_torque_rate"):
        ImpedanceGains(max_torque_rate=0.0)
    with pytest.raises(DeployError, match="rotational_damping_ratio"):
        ImpedanceGains(rotational_damping_ratio=-1.0)
    with pytest.raises(DeployError, match="posture_q"):
        CartesianImpedance(g, posture_q=np.zeros(6))
    with pytest.raises(DeployError, match="jacobian"):
        DynamicsSample(q=np.zeros(7), dq=np.zeros(7), jacobian=np.zeros((3, 7)), mass=np.eye(7),
                       coriolis=np.zeros(7), tcp_pose=np.eye(4), tcp_twist=np.zeros(6))


def test_rotation_error_is_the_axis_angle_in_the_base_frame() -> None:
    rng = np.random.default_rng(1)
    for angle in (1e-8, 0.3, 2.0, math.pi - 1e-3, math.pi - 1e-7):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r = random_rotations(rng, 1)[0]
        target = axis_angle_matrix(axis, angle) @ r
        np.testing.assert_allclose(rotation_error(target, r), axis * angle, atol=1e-6)


def test_spring_and_damper_match_the_law_exactly() -> None:
    s = _sample()
    s.tcp_twist[:] = [0.1, -0.2, 0.05, 0.3, 0.0, -0.1]
    s.coriolis[:] = np.arange(7) * 0.1
    g = _free_gains()
    ctrl = CartesianImpedance(g, posture_q=s.q)
    target = s.tcp_pose.copy()
    target[:3, 3] += [0.004, -0.002, 0.001]
    target[:3, :3] = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), 0.05) @ target[:3, :3]
    tau = ctrl.torque(s, target)
    err = np.array([0.004, -0.002, 0.001, 0.0, 0.05, 0.0])
    wrench = g.stiffness * err - g.damping * s.tcp_twist
    np.testing.assert_allclose(tau, s.jacobian.T @ wrench + s.coriolis, atol=1e-9)
    # a target twist is velocity feedforward: tracking it exactly leaves only the spring
    tau_ff = CartesianImpedance(g, posture_q=s.q).torque(s, target, s.tcp_twist.copy())
    np.testing.assert_allclose(tau_ff, s.jacobian.T @ (g.stiffness * err) + s.coriolis, atol=1e-9)


def test_pose_error_is_clipped_per_axis() -> None:
    s = _sample(2)
    g = _free_gains()
    far = s.tcp_pose.copy()
    far[:3, 3] += [1.0, -0.004, 0.0]  # 1 m in x (clipped to 1 cm), 4 mm in y (kept)
    far[:3, :3] = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 1.5) @ far[:3, :3]  # clipped to 0.1 rad
    at_clip = s.tcp_pose.copy()
    at_clip[:3, 3] += [0.01, -0.004, 0.0]
    at_clip[:3, :3] = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.1) @ at_clip[:3, :3]
    c = CartesianImpedance(g, posture_q=s.q)
    np.testing.assert_allclose(c.pose_error(s, far), [0.01, -0.004, 0.0, 0.0, 0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(c.torque(s, far), CartesianImpedance(g, posture_q=s.q).torque(s, at_clip), atol=1e-9)
    # the commanded wrench is bounded by K·clip whatever the target does
    wrench = np.linalg.lstsq(s.jacobian.T, c.torque(s, far), rcond=None)[0]
    assert np.all(np.abs(wrench) <= g.stiffness * g.error_clip + 1e-6)


def test_torque_rate_limit_and_saturation() -> None:
    s = _sample(3)
    g = ImpedanceGains(translational_stiffness=1e5, rotational_stiffness=1e4)  # demands far beyond the limits
    ctrl = CartesianImpedance(g, posture_q=s.q)
    target = s.tcp_pose.copy()
    target[:3, 3] += 0.5
    prev = np.zeros(7)
    step = g.max_torque_rate * ctrl.dt  # 1 Nm per 1 ms tick
    for _ in range(300):
        tau = ctrl.torque(s, target).copy()
        assert np.all(np.abs(tau - prev) <= step + 1e-9)
        assert np.all(np.abs(tau) <= np.asarray(g.torque_limits) + 1e-9)
        prev = tau
    assert np.any(np.isclose(np.abs(prev), FR3_TORQUE_LIMITS))  # it did saturate
    ctrl.reset(np.full(7, 5.0))
    np.testing.assert_allclose(ctrl.last_torque, 5.0)
    assert np.all(np.abs(ctrl.torque(s, s.tcp_pose) - 5.0) <= step + 1e-9)


def test_nullspace_torque_does_not_accelerate_the_tcp() -> None:
    s = _sample(4)
    s.dq[:] = np.random.default_rng(5).normal(scale=0.2, size=7)
    s.tcp_twist[:] = s.jacobian @ s.dq
    g_ns = _free_gains(nullspace_stiffness=50.0, nullspace_damping=5.0)
    posture = s.q + 0.4
    tau_ns = CartesianImpedance(g_ns, posture_q=posture).torque(s, s.tcp_pose)
    tau_task = CartesianImpedance(_free_gains(), posture_q=posture).torque(s, s.tcp_pose)
    delta = tau_ns - tau_task  # the posture task's contribution
    assert np.linalg.norm(delta) > 1.0
    # dynamically consistent: its task-space acceleration J M⁻¹ τ is zero (up to the 1e-6 regularization of Λ)
    unprojected = np.asarray(g_ns.nullspace_stiffness) * (posture - s.q) - np.asarray(g_ns.nullspace_damping) * s.dq
    leak = np.linalg.norm(s.jacobian @ np.linalg.solve(s.mass, delta))
    assert leak < 1e-5 * np.linalg.norm(s.jacobian @ np.linalg.solve(s.mass, unprojected))


# -- the simulated arm -----------------------------------------------------------------------------------------
@pytest.fixture
def arm(scene: Scene) -> SimArm:
    from polyumi.host.sim.robot import SimArm

    scene.reset()
    return SimArm(scene)


def test_sim_arm_implements_the_protocols_and_dynamics_are_exact(arm: SimArm, scene: Scene) -> None:
    import mujoco

    assert isinstance(arm, Arm)
    assert isinstance(arm.gripper, Gripper)
    scene.data.qvel[scene.arm_dof_adr] = np.linspace(-0.5, 0.5, 7)
    arm.step(1)
    s = arm.state()
    coriolis = arm._sample.coriolis.copy()
    gravity = scene.model.opt.gravity.copy()
    scene.model.opt.gravity[:] = 0.0
    try:  # Coriolis = qfrc_bias without gravity, at the sampled state
        d = mujoco.MjData(scene.model)
        d.qpos[:] = scene.data.qpos
        d.qpos[scene.arm_qpos_adr] = s.q
        d.qvel[scene.arm_dof_adr] = s.dq
        mujoco.mj_forward(scene.model, d)
        np.testing.assert_allclose(coriolis, d.qfrc_bias[scene.arm_dof_adr], atol=1e-7)
    finally:
        scene.model.opt.gravity[:] = gravity
    assert s.tcp_pose.shape == (4, 4) and s.external_wrench.shape == (6,)
    np.testing.assert_allclose(s.tcp_twist, arm._sample.jacobian @ s.dq, atol=1e-12)


def test_gravity_is_compensated_outside_the_controller(scene: Scene) -> None:
    from polyumi.host.sim.robot import SimArm

    scene.reset()
    floating = SimArm(scene, ImpedanceGains(translational_stiffness=0.0, rotational_stiffness=0.0,
                                            nullspace_stiffness=0.0, nullspace_damping=0.0))
    p0 = floating.state().tcp_pose[:3, 3].copy()
    floating.step(500)
    assert np.linalg.norm(floating.state().tcp_pose[:3, 3] - p0) < 1e-4  # zero stiffness: it floats
    assert np.abs(floating.controller.last_torque).max() < 1e-6  # ... and the controller commanded nothing


def _settle(arm: SimArm, target: np.ndarray, ticks: int) -> np.ndarray:
    errors = np.empty((ticks, 3))
    for k in range(ticks):
        arm.step(1)
        errors[k] = arm.state().tcp_pose[:3, 3] - target[:3, 3]
    return errors


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_step_response_within_documented_bounds(scene: Scene, axis: int) -> None:
    from polyumi.host.sim.robot import SimArm

    scene.reset()
    arm = SimArm(scene, max_linear=math.inf, max_angular=math.inf)  # a true step, no retiming
    arm.step(50)
    target = arm.state().tcp_pose.copy()
    target[axis, 3] += 0.05
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.001]), poses=target[None]))
    errors = _settle(arm, target, 1000)
    norm = np.linalg.norm(errors, axis=1)
    settle_tick = int(STEP_SETTLE_S / arm.dt)
    assert norm[settle_tick:].max() < STEP_BAND_M, f"not settled: {norm[settle_tick:].max() * 1e3:.2f} mm"
    assert errors[:, axis].max() < STEP_OVERSHOOT_M, f"overshoot {errors[:, axis].max() * 1e3:.2f} mm"
    assert norm[-1] < STEP_FINAL_M
    assert np.abs(arm.controller.last_torque).max() < 20.0  # the clip keeps the push gentle


def test_speed_limited_step_reaches_the_target(arm: SimArm) -> None:
    start = arm.state().tcp_pose.copy()
    target = start.copy()
    target[1, 3] += 0.1
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.01]), poses=target[None]))
    commands = []
    for _ in range(800):
        arm.step(1)
        commands.append(arm.command_pose[:3, 3])
    speed = np.linalg.norm(np.diff(commands, axis=0), axis=1) / arm.dt
    assert speed.max() <= 0.25 + 1e-6  # the target ramps at 0.25 m/s (0.4 s for 0.1 m) instead of jumping
    assert np.linalg.norm(arm.state().tcp_pose[:3, 3] - target[:3, 3]) < STEP_FINAL_M


def _track(arm: SimArm, poses: np.ndarray, dt: float = 0.1, skip_s: float = 0.5) -> tuple[float, float]:
    t0 = arm.now() + 0.05
    times = t0 + dt * np.arange(len(poses))
    arm.set_trajectory(Trajectory(times=times, poses=poses))
    pos_err, rot_err = [], []
    while arm.now() < times[-1]:
        arm.step(1)
        if arm.now() > t0 + skip_s:
            s = arm.state()
            cmd = arm.command_pose
            pos_err.append(np.linalg.norm(s.tcp_pose[:3, 3] - cmd[:3, 3]))
            rot_err.append(np.linalg.norm(rotation_error(cmd[:3, :3], s.tcp_pose[:3, :3])))
    return float(np.sqrt(np.mean(np.square(pos_err)))), float(np.sqrt(np.mean(np.square(rot_err))))


def test_circle_tracking_rms_within_documented_bounds(arm: SimArm) -> None:
    arm.step(50)
    c = arm.state().tcp_pose.copy()
    t = np.arange(0.0, 2.5, 0.1)
    w = 2 * math.pi / 2.0  # r = 5 cm in 2 s: 0.157 m/s
    poses = np.repeat(c[None], len(t), axis=0)
    poses[:, 0, 3] += 0.05 * (np.cos(w * t) - 1)
    poses[:, 1, 3] += 0.05 * np.sin(w * t)
    poses[:, :3, :3] = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.3 * np.sin(w * t)) @ c[:3, :3]
    rms, rot_rms = _track(arm, poses)
    assert rms < CIRCLE_RMS_M, f"circle RMS {rms * 1e3:.2f} mm"
    assert rot_rms < CIRCLE_ROT_RMS_RAD, f"rotation RMS {math.degrees(rot_rms):.2f}°"


def test_line_tracking_rms_within_documented_bounds(arm: SimArm) -> None:
    arm.step(50)
    c = arm.state().tcp_pose.copy()
    t = np.arange(0.0, 2.0, 0.1)
    poses = np.repeat(c[None], len(t), axis=0)
    poses[:, 1, 3] += 0.1 * t  # 0.1 m/s sideways
    rms, _ = _track(arm, poses)
    assert rms < LINE_RMS_M, f"line RMS {rms * 1e3:.2f} mm"


def test_nullspace_posture_moves_the_joints_not_the_tcp(scene: Scene) -> None:
    from polyumi.host.sim.robot import SimArm

    home = np.asarray(scene.config.home_q)
    posture = home + np.array([0.3, 0.0, -0.3, 0.0, 0.0, 0.0, 0.0])
    scene.reset()
    arm = SimArm(scene, posture_q=posture)
    p0 = arm.state().tcp_pose[:3, 3].copy()
    e0 = np.linalg.norm(posture - arm.state().q)
    errors = _settle(arm, make_pose(np.eye(3), p0), 1000)
    assert np.linalg.norm(errors, axis=1).max() < 0.003
    assert np.linalg.norm(posture - arm.state().q) < 0.75 * e0  # the self-motion went toward the posture


def test_gripper_is_rate_limited_and_follows_trajectory_widths(arm: SimArm) -> None:
    g = arm.gripper
    assert g.width() == pytest.approx(0.09, abs=1e-3)
    g.command(0.03)
    arm.step(300)
    assert 0.05 < g.width() < 0.07  # 0.1 m/s: 3 cm in 0.3 s
    arm.step(500)
    assert g.width() == pytest.approx(0.03, abs=2e-3)
    g.command(5.0)  # clipped to the range
    assert g.target == pytest.approx(0.09)
    pose = arm.state().tcp_pose
    arm.set_trajectory(Trajectory(times=arm.now() + np.array([0.1, 0.2]), poses=np.stack([pose, pose]),
                                  widths=np.array([0.05, 0.05])))
    arm.step(800)
    assert g.width() == pytest.approx(0.05, abs=2e-3)


def test_gripper_streams_trajectory_widths_at_200hz(arm: SimArm) -> None:
    from polyumi.host.sim.robot import SimGripper

    g = arm.gripper
    assert SimGripper.follows_trajectory is True and g.follows_trajectory
    pose = arm.state().tcp_pose
    times = arm.now() + 0.1 * np.arange(1, 13)  # 10 Hz waypoints over 1.2 s, closing 0.09 → 0.035 m at 0.05 m/s
    widths = np.linspace(0.09, 0.035, len(times))
    arm.set_trajectory(Trajectory(times=times, poses=np.repeat(pose[None], len(times), axis=0), widths=widths))
    arm.step(150)
    targets, setpoints = [], []
    for _ in range(1000):  # one second inside the trajectory
        arm.step(1)
        targets.append(g.target)
        setpoints.append(float(arm.data.ctrl[arm.scene.gripper_actuator_id]))
    assert len(set(targets)) >= 150  # interpolated every 5 ms, not 10 Hz steps
    assert len(set(setpoints)) >= 150
    np.testing.assert_allclose(targets[-1], np.interp(arm.now(), times, widths), atol=0.05 * 0.005 + 1e-9)
    assert abs(g.width() - targets[-1]) < 0.003  # the fingers follow
    g.command(0.06)  # an explicit command ends the streaming
    arm.step(20)
    assert g.target == pytest.approx(0.06)


def test_mujoco_warnings_stop_the_arm_and_go_to_logging(arm: SimArm, scene: Scene, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    import mujoco

    from polyumi.host.errors import SimError
    from polyumi.host.sim.scene import route_mujoco_warnings

    monkeypatch.chdir(tmp_path)  # MuJoCo's default handler would write ./MUJOCO_LOG.TXT here
    route_mujoco_warnings()
    arm.step(10)
    scene.data.qvel[scene.arm_dof_adr[3]] = np.nan  # a diverged state: MuJoCo resets it and counts BADQVEL
    with caplog.at_level("WARNING"), pytest.raises(SimError, match="mjWARN_BADQVEL"):
        arm.step(5)
    assert arm.stopped is StopReason.ROBOT_ERROR
    assert any("MuJoCo" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    arm.reset()  # a plain reset zeroes the counters without an error
    arm.step(10)
    assert {arm.stopped} == {None}  # (a set: mypy keeps the narrowing from above)
    seen: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(seen.append)
    try:
        route_mujoco_warnings()  # an existing handler is kept
        assert mujoco.get_mju_user_warning() is not previous
    finally:
        mujoco.set_mju_user_warning(previous)


def test_wait_until_monitor_stops_and_until_returns_early(arm: SimArm) -> None:
    t_end = arm.now() + 0.2
    polls: list[float] = []

    def until() -> bool:
        polls.append(arm.now())
        return len(polls) > 20

    arm.wait_until(t_end, until=until)
    assert arm.now() < t_end
    arm.wait_until(t_end)
    assert arm.now() == pytest.approx(t_end, abs=arm.dt)
    with pytest.raises(SafetyStop, match="workspace"):
        arm.wait_until(arm.now() + 1.0, monitor=lambda s: StopReason.WORKSPACE if s.t > t_end + 0.05 else None)
    assert arm.stopped is StopReason.WORKSPACE
    held = arm.command_pose
    moved = held.copy()
    moved[0, 3] += 0.05
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.1]), poses=moved[None]))  # ignored: stopped
    arm.wait_until(arm.now() + 0.3)
    np.testing.assert_allclose(arm.command_pose, held)
    arm.reset()
    assert arm.stopped is None


def test_sim_runs_faster_than_real_time(arm: SimArm) -> None:
    arm.step(1000)
    assert arm.controller_ticks == 1000
    tick = arm.tick_times()
    ctrl = arm.controller_times()
    assert tick.shape == ctrl.shape == (1000,)
    assert np.all(ctrl <= tick)
    assert float(np.median(tick)) < 0.5e-3  # 1 ms of simulated time costs well under 1 ms


def test_realtime_paces_to_the_wall_clock_and_hold_tracks_the_measured_pose(scene: Scene) -> None:
    import time

    from polyumi.host.sim.robot import SimArm

    scene.reset()
    arm = SimArm(scene, realtime=True)
    target = arm.state().tcp_pose.copy()
    target[0, 3] += 0.02
    arm.set_trajectory(Trajectory(times=np.array([arm.now() + 0.05]), poses=target[None]))
    start = time.perf_counter()
    arm.wait_until(arm.now() + 0.15)
    assert time.perf_counter() - start > 0.12  # paced: not 10× faster than real time
    arm.hold()
    np.testing.assert_allclose(arm.command_pose, arm.state().tcp_pose)
    arm.close()
    with pytest.raises(DeployError, match="close"):
        arm.step(1)


def test_a_new_trajectory_starts_at_the_current_command_without_a_jump(arm: SimArm) -> None:
    c = arm.state().tcp_pose.copy()
    line = np.repeat(c[None], 5, axis=0)
    line[:, 1, 3] += 0.02 * np.arange(5)
    arm.set_trajectory(Trajectory(times=arm.now() + 0.1 * (1 + np.arange(5)), poses=line))
    commands = []
    for k in range(400):
        if k == 150:  # a new chunk mid-segment, its first target 3 cm away from the current command
            other = np.repeat(c[None], 3, axis=0)
            other[:, 0, 3] += 0.03
            arm.set_trajectory(Trajectory(times=arm.now() + np.array([0.05, 0.15, 0.25]), poses=other))
        arm.step(1)
        commands.append(arm.command_pose[:3, 3])
    step = np.linalg.norm(np.diff(commands, axis=0), axis=1)
    assert step.max() <= 0.25 * arm.dt + 1e-9  # continuous and within the speed limit
    np.testing.assert_allclose(commands[-1], c[:3, 3] + [0.03, 0.0, 0.0], atol=1e-9)
