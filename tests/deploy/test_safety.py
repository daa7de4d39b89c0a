"""The safety rules on their own: the trajectory filter, the state monitor and the stale-chunk watchdog."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

import numpy as np
import pytest

from polyumi.host.deploy.safety import (
    FINGERTIP_Z,
    SafetyConfig,
    SafetyFilter,
    SensorWatchdog,
    Watchdog,
    WatchdogState,
    ee_points_from_scene,
    monitor,
)
from polyumi.host.deploy.types import ArmState, StopReason, Trajectory
from polyumi.host.errors import DeployError, SafetyStop
from polyumi.learning.geometry import axis_angle_matrix, make_pose

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Scene

DOWN = np.diag([1.0, -1.0, -1.0])


def pose(x: float, y: float = 0.0, z: float = 0.3, rot: np.ndarray = DOWN) -> np.ndarray:
    return make_pose(rot, [x, y, z])


def line(xs: list[float], z: float = 0.3, t0: float = 0.0) -> Trajectory:
    return Trajectory(times=t0 + 0.1 * (np.arange(len(xs)) + 1.0), poses=np.stack([pose(x, z=z) for x in xs]),
                      widths=np.full(len(xs), 0.04))


def state(p: np.ndarray | None = None, *, t: float = 0.0, twist: np.ndarray | None = None,
          q: np.ndarray | None = None, force: float = 0.0) -> ArmState:
    wrench = np.zeros(6)
    wrench[2] = force
    return ArmState(t=t, tcp_pose=pose(0.45) if p is None else p, tcp_twist=np.zeros(6) if twist is None else twist,
                    q=np.zeros(7) if q is None else q, dq=np.zeros(7), external_wrench=wrench,
                    joint_lower=np.full(7, -2.0), joint_upper=np.full(7, 2.0))


def test_a_clean_trajectory_passes_unchanged() -> None:
    f = SafetyFilter(SafetyConfig())
    traj = line([0.45, 0.46, 0.47])
    out = f.filter(traj, pose(0.45), 0.0)
    assert np.array_equal(out.poses, traj.poses) and np.array_equal(out.times, traj.times)
    assert np.array_equal(out.widths, traj.widths) and f.clipped == 0


def test_a_target_outside_the_box_stops(caplog: pytest.LogCaptureFixture) -> None:
    f = SafetyFilter(SafetyConfig())
    with caplog.at_level(logging.WARNING), pytest.raises(SafetyStop) as err:
        f.filter(line([0.76, 0.79, 0.85]), pose(0.75), 0.0)
    assert err.value.reason == StopReason.WORKSPACE.value
    assert "target 2" in err.value.detail and "outside the workspace box by 50 mm" in err.value.detail
    assert "safety stop (workspace)" in caplog.text  # every stop is logged with its numbers


def test_a_target_below_the_table_limit_stops() -> None:
    f = SafetyFilter(SafetyConfig())
    with pytest.raises(SafetyStop, match="below the table limit") as err:
        f.filter(line([0.45, 0.45], z=-0.02), pose(0.45, z=0.01), 0.0)
    assert err.value.reason == StopReason.WORKSPACE.value


def test_targets_slightly_outside_are_clipped() -> None:
    cfg = SafetyConfig()
    f = SafetyFilter(cfg)
    out = f.filter(line([0.79, 0.81], z=0.0), pose(0.79, z=0.006), 0.0)
    assert f.clipped == 2
    # x onto the box; z raised until the fingertips (1.2 cm below the TCP) are at the table limit
    assert out.poses[1][0, 3] == pytest.approx(0.80)
    assert out.poses[1][2, 3] == pytest.approx(cfg.table_z_limit + FINGERTIP_Z)


def test_a_jump_between_targets_stops() -> None:
    f = SafetyFilter(SafetyConfig())
    with pytest.raises(SafetyStop, match=r"jumps 0\.080 m") as err:
        f.filter(line([0.45, 0.46, 0.54]), pose(0.45), 0.0)
    assert err.value.reason == StopReason.JUMP.value


def test_a_jump_from_the_tcp_stops() -> None:
    f = SafetyFilter(SafetyConfig())
    with pytest.raises(SafetyStop, match=r"the plan starts 0\.100 m / 0\.000 rad from the measured TCP"):
        f.filter(line([0.55]), pose(0.45), 0.0)


def test_a_rotation_jump_stops() -> None:
    f = SafetyFilter(SafetyConfig())
    turned = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.6) @ DOWN
    traj = Trajectory(times=np.array([0.1, 0.2]), poses=np.stack([pose(0.45), pose(0.45, rot=turned)]))
    with pytest.raises(SafetyStop, match=r"0\.600 rad") as err:
        f.filter(traj, pose(0.45), 0.0)
    assert err.value.reason == StopReason.JUMP.value


def test_the_jump_limit_scales_with_the_time_between_targets() -> None:
    f = SafetyFilter(SafetyConfig())
    traj = Trajectory(times=np.array([0.5]), poses=pose(0.60)[None])  # 15 cm in 0.5 s: 3 cm per step
    assert f.filter(traj, pose(0.45), 0.0).times.shape == (1,)


def test_a_bad_tail_is_cut_not_stopped() -> None:
    """Beyond the executed actions (commit_until), a failing target cuts the plan short instead of stopping."""
    f = SafetyFilter(SafetyConfig())
    traj = line([0.70, 0.74, 0.78, 0.85, 0.90])
    out = f.filter(traj, pose(0.69), 0.0, commit_until=0.25)
    assert out.times.tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert out.widths.shape == (3,)
    with pytest.raises(SafetyStop):
        f.filter(traj, pose(0.69), 0.0, commit_until=0.45)


def test_non_finite_targets_stop() -> None:
    traj = line([0.45, 0.46])
    traj.poses[1, 0, 3] = np.nan
    with pytest.raises(SafetyStop, match="not finite"):
        SafetyFilter(SafetyConfig()).filter(traj, pose(0.45), 0.0)


@pytest.mark.parametrize(("kwargs", "reason", "text"), [
    ({"p": pose(0.95)}, StopReason.WORKSPACE, "outside the workspace box"),
    ({"p": pose(0.45, z=-0.03)}, StopReason.WORKSPACE, "below the table limit"),
    ({"twist": np.array([0.6, 0, 0, 0, 0, 0])}, StopReason.SPEED, "0.600 m/s"),
    ({"twist": np.array([0, 0, 0, 0, 0, 2.5])}, StopReason.SPEED, "2.50 rad/s"),
    ({"q": np.array([0, 0, 0, 1.99, 0, 0, 0])}, StopReason.JOINT_LIMIT, "joint 4"),
])
def test_the_monitor_stops_on_each_rule(kwargs: dict[str, object], reason: StopReason, text: str,
                                        caplog: pytest.LogCaptureFixture) -> None:
    m = monitor(SafetyConfig())
    assert m(state()) is None
    with caplog.at_level(logging.WARNING):
        assert m(state(**kwargs)) is reason  # type: ignore[arg-type]
    assert text in m.last_detail and text in caplog.text


def test_the_monitor_tolerates_tracking_error_at_the_box() -> None:
    m = monitor(SafetyConfig())
    assert m(state(pose(0.81))) is None  # 1 cm past the box: within the 2 cm tracking tolerance
    assert m(state(pose(0.83))) is StopReason.WORKSPACE


def test_the_force_limit_needs_a_sustained_force() -> None:
    m = monitor(SafetyConfig(max_external_force=40.0, force_window_s=0.02))
    assert m(state(t=0.0, force=80.0)) is None  # one-tick spike
    assert m(state(t=0.001, force=5.0)) is None
    for k in range(20):
        assert m(state(t=0.01 + k * 0.001, force=50.0)) is None
    assert m(state(t=0.03, force=50.0)) is StopReason.EXTERNAL_FORCE
    assert "50.0 N above 40.0 N for 20 ms" in m.last_detail
    assert m.peak_force == 80.0


def test_the_watchdog_holds_then_stops() -> None:
    w = Watchdog(SafetyConfig(hold_after_s=1.0, stop_after_s=3.0))
    w.reset(10.0)
    assert w.check(10.9) is WatchdogState.RUN
    assert w.check(11.0) is WatchdogState.HOLD and w.holds == 1
    w.feed(11.5)
    assert w.check(12.0) is WatchdogState.RUN
    assert w.check(12.6) is WatchdogState.HOLD and w.holds == 2
    assert w.check(14.5) is WatchdogState.STOP
    assert w.stop_error(14.5).reason == StopReason.STALE_CHUNK.value


def test_the_config_is_validated() -> None:
    with pytest.raises(DeployError, match="min < max"):
        SafetyConfig(workspace_min=np.array([0.5, 0, 0]), workspace_max=np.array([0.4, 1, 1]))
    with pytest.raises(DeployError, match="stop_after_s"):
        SafetyConfig(hold_after_s=2.0, stop_after_s=1.0)
    with pytest.raises(DeployError, match="3 finite numbers"):
        SafetyConfig(workspace_min=np.array([0.0, 0.0]))
    with pytest.raises(DeployError, match="table_z_limit"):
        SafetyConfig(table_z_limit=-0.1)


def lowest(cfg: SafetyConfig, p: np.ndarray) -> float:
    """The lowest z of the config's end-effector points at TCP pose p."""
    return float((p[:3, :3] @ cfg.ee_points.T + p[:3, 3:4])[2].min())


def test_a_target_at_6mm_keeps_the_fingertips_off_the_table() -> None:
    """The table limit guards the end effector's lowest points, not the TCP: at TCP z = 6 mm the fingertips would
    be 6 mm INTO the table (they reach 1.2 cm below the TCP); the target is raised until they clear the limit."""
    cfg = SafetyConfig()
    f = SafetyFilter(cfg)
    out = f.filter(line([0.50, 0.50], z=0.006), pose(0.50, z=0.02), 0.0)
    assert f.clipped == 2
    assert all(lowest(cfg, p) >= cfg.table_z_limit - 1e-9 for p in out.poses)
    assert out.poses[0][2, 3] == pytest.approx(cfg.table_z_limit + FINGERTIP_Z)
    with pytest.raises(SafetyStop, match=r"lowest point .* 31 mm below the table limit"):  # far below: a stop
        f.filter(line([0.50], z=-0.014), pose(0.50, z=0.02), 0.0)


def test_a_tilted_target_is_raised_by_its_lowest_corner() -> None:
    cfg = SafetyConfig()
    tilted = axis_angle_matrix(np.array([1.0, 0.0, 0.0]), 0.3) @ DOWN
    start = pose(0.5, z=0.03, rot=tilted)
    out = SafetyFilter(cfg).filter(Trajectory(times=np.array([0.1]), poses=start[None]), start, 0.0)
    assert lowest(cfg, out.poses[0]) == pytest.approx(cfg.table_z_limit)
    assert out.poses[0][2, 3] > 0.005 + FINGERTIP_Z + 0.01  # an outer corner is the lowest point


def test_a_held_tool_is_guarded_and_pressing_on_a_board_still_passes() -> None:
    """The wipe eraser's felt 3 cm beyond the TCP: pressing it 6 mm into a 12 mm board (the expert's target) is
    above the table limit and passes unchanged; the same press on the bare table is raised."""
    felt = np.array([[sx * 0.03, sy * 0.012, 0.03] for sx in (-1, 1) for sy in (-1, 1)])
    cfg = SafetyConfig().with_points(felt)
    f = SafetyFilter(cfg)
    press = line([0.50, 0.51], z=0.012 + 0.03 - 0.006)
    out = f.filter(press, pose(0.50, z=0.045), 0.0)
    assert np.array_equal(out.poses, press.poses) and f.clipped == 0
    on_table = f.filter(line([0.50], z=0.03 - 0.006), pose(0.50, z=0.045), 0.0)
    assert lowest(cfg, on_table.poses[0]) == pytest.approx(cfg.table_z_limit)


def test_a_target_tilted_past_the_cone_stops() -> None:
    cfg = SafetyConfig()
    ok = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), math.radians(60)) @ DOWN
    bad = axis_angle_matrix(np.array([0.0, 1.0, 0.0]), math.radians(80)) @ DOWN
    f = SafetyFilter(cfg)
    f.filter(Trajectory(times=np.array([1.0]), poses=pose(0.5, rot=ok)[None]), pose(0.5, rot=ok), 0.0)
    with pytest.raises(SafetyStop, match="tilts the tool 80 deg") as err:
        f.filter(Trajectory(times=np.array([1.0]), poses=pose(0.5, rot=bad)[None]), pose(0.5, rot=ok), 0.0)
    assert err.value.reason == StopReason.WORKSPACE.value
    m = monitor(cfg)
    assert m(state(pose(0.5, rot=ok))) is None
    assert m(state(pose(0.5, rot=axis_angle_matrix(np.array([0.0, 1.0, 0.0]), 1.6) @ DOWN))) is StopReason.WORKSPACE
    assert "tilted 92 deg" in m.last_detail


def test_the_monitor_stops_when_the_fingertips_go_below_the_table() -> None:
    m = monitor(SafetyConfig())
    assert m(state(pose(0.5, z=0.0))) is None  # fingertips 12 mm into the table: within the 20 mm tolerance
    assert m(state(pose(0.5, z=-0.005))) is StopReason.WORKSPACE
    assert "lowest point is at z = -0.017 m" in m.last_detail


def test_the_default_points_cover_the_simulated_gripper(scene: Scene) -> None:
    """BARE_GRIPPER_POINTS (no mujoco needed on the real arm) are at least as low as the scene's fingers, for
    tilts within 30 degrees: the filter never lets the modelled gripper below the limit."""
    scene.reset()
    geo = ee_points_from_scene(scene)
    assert geo[:, 2].max() == pytest.approx(FINGERTIP_Z, abs=1e-4)  # the tactile finger's back plate
    cfg = SafetyConfig()
    for axis in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]):
        for angle in (-0.5, -0.2, 0.0, 0.2, 0.5):
            r = axis_angle_matrix(np.array(axis) / np.linalg.norm(axis), angle)
            assert (r @ cfg.ee_points.T)[2].max() >= (r @ geo.T)[2].max() - 1e-3


def test_a_stale_sensor_holds_then_stops(caplog: pytest.LogCaptureFixture) -> None:
    w = SensorWatchdog(SafetyConfig(sensor_hold_after_s=0.5, sensor_stop_after_s=2.0))
    assert w.check({"wrist": 0.03, "tactile": 0.1}) is WatchdogState.RUN
    with caplog.at_level(logging.WARNING):
        assert w.check({"wrist": 0.03, "tactile": 0.7}) is WatchdogState.HOLD and w.holds == 1
    assert "tactile stream delivered nothing" in caplog.text
    assert w.check({"wrist": 0.03, "tactile": 0.1}) is WatchdogState.RUN
    assert w.check({"wrist": 2.5, "tactile": 0.1}) is WatchdogState.STOP and "wrist" in w.detail


def test_a_config_from_a_table_refuses_unknown_keys() -> None:
    from polyumi.host.errors import DeployError

    cfg = SafetyConfig.from_mapping({"table_z_limit": 0.01, "workspace_max": [0.7, 0.4, 0.6],
                                     "ee_points": [[0, 0, 0.05]]})
    assert cfg.table_z_limit == 0.01 and cfg.workspace_max.tolist() == [0.7, 0.4, 0.6]
    assert cfg.ee_points.shape == (1, 3) and cfg.as_dict()["ee_points"] == [[0.0, 0.0, 0.05]]
    with pytest.raises(DeployError, match="did you mean 'max_external_force'"):
        SafetyConfig.from_mapping({"max_external_forc": 50})
    with pytest.raises(DeployError, match="ee_points"):
        SafetyConfig.from_mapping({"ee_points": [1, 2]})
