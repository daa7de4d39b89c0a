"""Waypoint interpolation (linear + slerp, held outside the span) and speed-limit retiming."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyumi.host.deploy.interpolate import (
    MAX_ANGULAR_SPEED,
    MAX_LINEAR_SPEED,
    TrajectorySampler,
    limit_speed,
    sample,
)
from polyumi.host.deploy.types import Trajectory
from polyumi.host.errors import DeployError
from polyumi.learning.geometry import axis_angle_matrix, interpolate_poses, make_pose, random_rotations, rotation_angle


def _traj(n: int = 5, seed: int = 0, dt: float = 0.1, widths: bool = False) -> Trajectory:
    rng = np.random.default_rng(seed)
    rot = random_rotations(rng, 1)[0]
    rots = np.stack([axis_angle_matrix(rng.normal(size=3), 0.3 * i) @ rot for i in range(n)])
    pos = np.cumsum(rng.normal(scale=0.02, size=(n, 3)), axis=0) + np.array([0.4, 0.0, 0.3])
    times = 1.0 + dt * np.arange(n)
    w = np.linspace(0.08, 0.02, n) if widths else np.zeros(0)
    return Trajectory(times=times, poses=make_pose(rots, pos), widths=w)


def test_sample_matches_linear_and_slerp_between_waypoints() -> None:
    traj = _traj(6, widths=True)
    sampler = TrajectorySampler(traj)
    ts = np.linspace(traj.times[0], traj.times[-1], 97)
    expected = interpolate_poses(traj.times, traj.poses, ts)
    for t, want in zip(ts, expected, strict=True):
        got, width = sampler.sample(float(t))
        np.testing.assert_allclose(got, want, atol=1e-9)
        assert width is not None
        assert width == pytest.approx(float(np.interp(t, traj.times, traj.widths)))
    # the one-shot function agrees, and waypoints are hit exactly
    for t, pose in zip(traj.times, traj.poses, strict=True):
        np.testing.assert_allclose(sample(traj, float(t))[0], pose, atol=1e-12)


def test_sample_holds_outside_the_time_span() -> None:
    traj = _traj(3)
    before, w = sample(traj, 0.0)
    after, _ = sample(traj, 99.0)
    np.testing.assert_allclose(before, traj.poses[0], atol=1e-12)
    np.testing.assert_allclose(after, traj.poses[-1], atol=1e-12)
    assert w is None  # no widths in this trajectory
    single = Trajectory(times=np.array([2.0]), poses=traj.poses[:1], widths=np.array([0.05]))
    pose, width = sample(single, 5.0)
    np.testing.assert_allclose(pose, traj.poses[0], atol=1e-12)
    assert width == 0.05


def test_sampler_twist_is_the_segment_velocity_and_zero_when_holding() -> None:
    p0 = make_pose(np.eye(3), [0.4, 0.0, 0.3])
    p1 = make_pose(axis_angle_matrix(np.array([0.0, 0.0, 1.0]), 0.2), [0.45, 0.02, 0.3])
    sampler = TrajectorySampler(Trajectory(times=np.array([0.0, 0.5]), poses=np.stack([p0, p1])))
    np.testing.assert_allclose(sampler.twist(0.25), [0.1, 0.04, 0.0, 0.0, 0.0, 0.4], atol=1e-12)
    np.testing.assert_allclose(sampler.twist(0.6), np.zeros(6))
    np.testing.assert_allclose(sampler.twist(-0.1), np.zeros(6))


def test_slerp_takes_the_short_way_round() -> None:
    z = np.array([0.0, 0.0, 1.0])
    p0 = make_pose(axis_angle_matrix(z, math.radians(170)), [0.0, 0.0, 0.0])
    p1 = make_pose(axis_angle_matrix(z, math.radians(-170)), [0.0, 0.0, 0.0])
    mid, _ = sample(Trajectory(times=np.array([0.0, 1.0]), poses=np.stack([p0, p1])), 0.5)
    assert float(rotation_angle(mid[:3, :3])) == pytest.approx(math.pi, abs=1e-9)  # through 180°, not 0°


@pytest.mark.parametrize(
    ("times", "poses_shape", "widths", "match"),
    [
        (np.array([0.0, 0.0]), (2, 4, 4), np.zeros(0), "strictly increasing"),
        (np.array([0.0, 1.0]), (3, 4, 4), np.zeros(0), "poses of shape"),
        (np.zeros((0,)), (0, 4, 4), np.zeros(0), "K >= 1"),
        (np.array([0.0, 1.0]), (2, 4, 4), np.zeros(3), "widths"),
        (np.array([0.0, np.nan]), (2, 4, 4), np.zeros(0), "finite"),
    ],
)
def test_invalid_trajectories_are_refused(times: np.ndarray, poses_shape: tuple[int, ...], widths: np.ndarray,
                                          match: str) -> None:
    poses = np.broadcast_to(np.eye(4), poses_shape).copy()
    with pytest.raises(DeployError, match=match):
        TrajectorySampler(Trajectory(times=times, poses=poses, widths=widths))


def test_non_rotation_poses_are_refused() -> None:
    bad = np.stack([np.eye(4), np.diag([2.0, 1.0, 1.0, 1.0])])
    with pytest.raises(DeployError, match="rotations"):
        sample(Trajectory(times=np.array([0.0, 1.0]), poses=bad), 0.5)


def _speeds(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    dt = np.diff(traj.times)
    lin = np.linalg.norm(np.diff(traj.poses[:, :3, 3], axis=0), axis=1) / dt
    rel = traj.poses[1:, :3, :3] @ np.swapaxes(traj.poses[:-1, :3, :3], -1, -2)
    return lin, rotation_angle(rel) / dt


def test_limit_speed_keeps_every_segment_within_the_limits() -> None:
    rng = np.random.default_rng(3)
    for seed in range(5):
        traj = _traj(12, seed=seed, dt=0.05, widths=True)  # ~0.5 m/s and ~6 rad/s: far too fast
        start = make_pose(random_rotations(rng, 1)[0], [0.3, 0.1, 0.4])
        out = limit_speed(traj, start, start_time=0.9)
        lin, ang = _speeds(out)
        assert lin.max() <= MAX_LINEAR_SPEED * (1 + 1e-9)
        assert ang.max() <= MAX_ANGULAR_SPEED * (1 + 1e-9)
        assert np.all(np.diff(out.times) > 0)
        np.testing.assert_allclose(out.poses[0], start)
        assert out.times[0] == 0.9
        np.testing.assert_allclose(out.poses[1:], traj.poses)  # the waypoints are kept, only retimed
        assert np.all(out.times[1:] >= traj.times)  # never earlier than asked
        np.testing.assert_allclose(out.widths[1:], traj.widths)
        assert out.widths[0] == traj.widths[0]


def test_limit_speed_leaves_slow_trajectories_on_time_and_catches_up() -> None:
    p = [make_pose(np.eye(3), [0.4 + dx, 0.0, 0.3]) for dx in (0.0, 0.01, 0.10, 0.11, 0.12)]
    times = np.array([1.0, 1.1, 1.2, 1.6, 1.7])  # segment 1→2 is 0.9 m/s; the others are slow
    traj = Trajectory(times=times, poses=np.stack(p))
    out = limit_speed(traj, p[0], start_time=0.95, max_linear=0.25)
    assert out.times[1] == 1.0 and out.times[2] == pytest.approx(1.1)  # on time
    assert out.times[3] == pytest.approx(1.1 + 0.09 / 0.25)  # stretched to 0.25 m/s
    np.testing.assert_allclose(out.times[4:], [1.6, 1.7])  # back on the original schedule


def test_limit_speed_drops_past_waypoints_but_keeps_the_final_one() -> None:
    traj = _traj(4, dt=0.1)  # times 1.0 .. 1.3
    out = limit_speed(traj, traj.poses[0], start_time=1.15, max_linear=10.0, max_angular=100.0)
    np.testing.assert_allclose(out.times, [1.15, 1.2, 1.3])
    all_past = limit_speed(traj, traj.poses[0], start_time=5.0)
    assert all_past.times.shape == (2,)
    np.testing.assert_allclose(all_past.poses[-1], traj.poses[-1])
    assert all_past.times[1] > 5.0


def test_limit_speed_start_width_and_bad_arguments() -> None:
    traj = _traj(3, widths=True)
    out = limit_speed(traj, traj.poses[0], 0.0, start_width=0.03)
    assert out.widths[0] == 0.03
    with pytest.raises(DeployError, match="limits"):
        limit_speed(traj, traj.poses[0], 0.0, max_linear=0.0)
    with pytest.raises(DeployError, match="start_pose"):
        limit_speed(traj, np.eye(3), 0.0)


def test_a_long_turn_through_several_hemisphere_flips_is_interpolated_continuously() -> None:
    z = np.array([0.0, 0.0, 1.0])
    angles = np.radians(100.0) * np.arange(6)  # 0 .. 500°: quaternions flip sign on the way
    poses = make_pose(axis_angle_matrix(np.broadcast_to(z, (6, 3)), angles), np.zeros((6, 3)))
    sampler = TrajectorySampler(Trajectory(times=np.arange(6.0), poses=poses))
    for t in np.arange(0.25, 5.0, 0.5):
        got, _ = sampler.sample(float(t))
        np.testing.assert_allclose(got[:3, :3], axis_angle_matrix(z, np.radians(100.0) * t), atol=1e-9)
        np.testing.assert_allclose(sampler.twist(float(t))[3:], [0.0, 0.0, np.radians(100.0)], atol=1e-9)
