"""Chunked execution: absolute targets from the observation pose, skipped actions, ACT ensembling, latency."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig, ensemble_weights
from polyumi.host.errors import DeployError
from polyumi.learning.data.features import action_chunk, action_times
from polyumi.learning.geometry import axis_angle_matrix, interpolate_poses, make_pose, rotation_angle

Z = np.array([0.0, 0.0, 1.0])


def base_pose() -> np.ndarray:
    """A TCP pointing down, 0.45 m above the table."""
    return make_pose(axis_angle_matrix(np.array([1.0, 0.0, 0.0]), np.pi), np.array([0.5, 0.0, 0.45]))


def path(t: np.ndarray, offset: float = 0.0, spin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Absolute poses and widths along a line (5 cm/s in x) with a yaw of `spin` rad/s about base z."""
    t = np.asarray(t, dtype=np.float64)
    b = base_pose()
    rot = axis_angle_matrix(np.broadcast_to(Z, (*t.shape, 3)), spin * t) @ b[:3, :3]
    pos = b[:3, 3] + np.stack([0.05 * t + offset, np.zeros_like(t), np.zeros_like(t)], axis=-1)
    return make_pose(rot, pos), 0.04 + 0.01 * t


def chunk_for(obs_t: float, offset: float = 0.0, spin: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """The chunk an ideal policy predicts at obs_t for `path(offset, spin)`, with the pose and width it saw
    (on the unshifted path: the offset is the prediction's error)."""
    pose, width = path(np.array([obs_t]))
    fut_p, fut_w = path(action_times(obs_t), offset, spin)
    return action_chunk(fut_p, fut_w, pose[0], width[0]), pose[0], float(width[0])


def test_weights_follow_act() -> None:
    w = ensemble_weights(4, 0.1)
    np.testing.assert_allclose(w, np.exp(-0.1 * np.arange(4)) / np.exp(-0.1 * np.arange(4)).sum())
    assert w[0] > w[-1]  # m > 0: the oldest prediction weighs most
    np.testing.assert_allclose(ensemble_weights(3, 0.0), np.full(3, 1 / 3))
    assert ensemble_weights(3, -0.5)[-1] > ensemble_weights(3, -0.5)[0]


def test_first_chunk_becomes_absolute_targets() -> None:
    ex = ChunkExecutor()
    chunk, pose, width = chunk_for(1.0)
    plan = ex.add_chunk(chunk, 1.0, pose, width, now=1.0)
    times = action_times(1.0)
    want_p, want_w = path(times)
    assert plan.skipped == 0 and plan.executed == 3 and plan.votes == (1, 1, 1)
    np.testing.assert_allclose(plan.action_times, times)
    np.testing.assert_allclose(plan.trajectory.times, np.concatenate([[1.0], times]))
    np.testing.assert_allclose(plan.trajectory.poses[1:], want_p, atol=1e-6)
    np.testing.assert_allclose(plan.trajectory.widths[1:], want_w, atol=1e-6)
    np.testing.assert_allclose(plan.trajectory.poses[0], pose)  # starts where the arm was observed
    assert plan.next_obs_time == pytest.approx(1.3) and plan.latency == 0.0


@pytest.mark.parametrize(("latency", "skipped"), [(0.05, 0), (0.09, 1), (0.15, 1), (0.19, 2), (0.35, 3)])
def test_late_actions_are_skipped(latency: float, skipped: int) -> None:
    """min_lead_s = 0.02: an action 0.1·k after the observation runs only if it is > 20 ms ahead of arrival."""
    ex = ChunkExecutor(ExecutorConfig(min_lead_s=0.02))
    chunk, pose, width = chunk_for(0.0)
    plan = ex.add_chunk(chunk, 0.0, pose, width, now=latency)
    assert plan.skipped == skipped and plan.executed == 3
    assert plan.action_times[0] > latency + 0.02
    assert plan.next_obs_time == pytest.approx(0.1 * (skipped + 3))  # the last executed action
    want_p, _ = path(action_times(0.0)[skipped:])
    np.testing.assert_allclose(plan.trajectory.poses[1:], want_p, atol=1e-6)  # targets stay on the path
    assert plan.latency == pytest.approx(latency)


def test_everything_late_holds(caplog: pytest.LogCaptureFixture) -> None:
    ex = ChunkExecutor()
    chunk, pose, width = chunk_for(0.0)
    with caplog.at_level(logging.WARNING, logger="polyumi.host.deploy.executor"):
        plan = ex.add_chunk(chunk, 0.0, pose, width, now=2.0)
    assert plan.skipped == 16 and plan.executed == 0 and plan.next_obs_time == 2.0
    assert plan.trajectory.times.shape == (1,)
    assert "every action had passed" in caplog.text


def test_ensembling_averages_overlapping_predictions() -> None:
    """Chunk B (obs 0.25, off the older chunk's grid) is averaged with chunk A's prediction interpolated at B's
    action times: positions and widths by the weights, yaw by the chordal mean (exact for a common axis)."""
    m = 0.3
    ex = ChunkExecutor(ExecutorConfig(ensemble_m=m))
    ca, pa, wa = chunk_for(0.0, offset=0.0, spin=0.2)
    ex.add_chunk(ca, 0.0, pa, wa, now=0.0)
    cb, pb, wb = chunk_for(0.25, offset=0.01, spin=0.6)
    plan = ex.add_chunk(cb, 0.25, pb, wb, now=0.25)
    assert plan.votes == (2, 2, 2)
    w_old, w_new = ensemble_weights(2, m)
    for k, t in enumerate(action_times(0.25)[:3]):
        got = plan.trajectory.poses[1 + k]
        x_want = base_pose()[0, 3] + 0.05 * t + w_new * 0.01
        np.testing.assert_allclose(got[:3, 3], [x_want, 0.0, 0.45], atol=1e-6)
        yaw_a, yaw_b = 0.2 * t, 0.6 * t
        yaw_want = np.arctan2(w_old * np.sin(yaw_a) + w_new * np.sin(yaw_b),
                              w_old * np.cos(yaw_a) + w_new * np.cos(yaw_b))
        want_rot = axis_angle_matrix(Z, yaw_want) @ base_pose()[:3, :3]
        assert float(rotation_angle(got[:3, :3].T @ want_rot)) < 1e-6
        np.testing.assert_allclose(np.linalg.det(got[:3, :3]), 1.0, atol=1e-9)
        assert plan.trajectory.widths[1 + k] == pytest.approx(0.04 + 0.01 * t, abs=1e-6)
    # beyond the executed three: B's own prediction, untouched
    want_p, _ = path(action_times(0.25)[3:], offset=0.01, spin=0.6)
    np.testing.assert_allclose(plan.trajectory.poses[4:], want_p, atol=1e-6)


def test_ensemble_one_disables_it() -> None:
    ex = ChunkExecutor(ExecutorConfig(ensemble=1))
    ca, pa, wa = chunk_for(0.0)
    ex.add_chunk(ca, 0.0, pa, wa, now=0.0)
    cb, pb, wb = chunk_for(0.3, offset=0.02)
    plan = ex.add_chunk(cb, 0.3, pb, wb, now=0.3)
    assert plan.votes == (1, 1, 1)
    want_p, _ = path(action_times(0.3), offset=0.02)
    np.testing.assert_allclose(plan.trajectory.poses[1:], want_p, atol=1e-6)


@pytest.mark.parametrize("ensemble", [3, 10])
def test_votes_are_bounded(ensemble: int) -> None:
    """At 0.3 s per chunk a target time lies in at most 6 chunks' horizons; `ensemble` caps the votes."""
    ex = ChunkExecutor(ExecutorConfig(ensemble=ensemble))
    votes = []
    for k in range(9):
        t = 0.3 * k
        c, p, w = chunk_for(t, offset=0.001 * k)
        votes.append(ex.add_chunk(c, t, p, w, now=t).votes)
    assert votes[0] == (1, 1, 1)
    assert max(max(v) for v in votes) == min(ensemble, 6)


def test_switch_is_continuous_and_smaller_with_ensembling() -> None:
    """The new plan starts at the target tracked at `now`, and ensembling shrinks the step a wrong chunk makes."""
    jumps = {}
    for ensemble in (1, 4):
        ex = ChunkExecutor(ExecutorConfig(ensemble=ensemble, ensemble_m=0.0))
        for k in range(4):
            c, p, w = chunk_for(0.3 * k)
            prev = ex.add_chunk(c, 0.3 * k, p, w, now=0.3 * k + 0.05)
        c, p, w = chunk_for(1.2, offset=0.03)  # a chunk 3 cm off
        plan = ex.add_chunk(c, 1.2, p, w, now=1.25)
        tr = prev.trajectory
        np.testing.assert_allclose(plan.trajectory.poses[0], interpolate_poses(tr.times, tr.poses, [1.25])[0])
        jumps[ensemble] = float(np.linalg.norm(plan.trajectory.poses[1, :3, 3] - path(np.array([1.3]))[0][0, :3, 3]))
    assert jumps[1] == pytest.approx(0.03, abs=1e-6)
    assert jumps[4] == pytest.approx(0.03 / 4, abs=1e-6)  # 1 wrong vote of 4 (the 3 newest earlier chunks)


def test_latency_stats_and_log(caplog: pytest.LogCaptureFixture) -> None:
    ex = ChunkExecutor(ExecutorConfig(log_every=10))
    assert ex.latency_stats().count == 0
    lat = [0.01 * (k % 5) for k in range(20)]
    with caplog.at_level(logging.INFO, logger="polyumi.host.deploy.executor"):
        for k, d in enumerate(lat):
            t = 0.3 * k
            c, p, w = chunk_for(t)
            ex.add_chunk(c, t, p, w, now=t + d)
    s = ex.latency_stats()
    assert s.count == 20 and s.last == pytest.approx(lat[-1]) and s.max == pytest.approx(0.04)
    assert s.median == pytest.approx(float(np.median(lat))) and s.p95 == pytest.approx(float(np.percentile(lat, 95)))
    assert sum("latency over" in r.getMessage() for r in caplog.records) == 2
    ex.reset()
    assert ex.latency_stats().count == 0 and ex.plan is None


def test_bad_input_is_refused() -> None:
    for kwargs in ({"execute": 0}, {"execute": 17}, {"ensemble": 0}, {"min_lead_s": 0.1}, {"rate_hz": 0.0},
                   {"ensemble_m": float("nan")}):
        with pytest.raises(DeployError):
            ExecutorConfig(**kwargs)
    ex = ChunkExecutor()
    c, p, w = chunk_for(0.0)
    with pytest.raises(DeployError, match="expected a finite"):
        ex.add_chunk(c[:8], 0.0, p, w, now=0.0)
    with pytest.raises(DeployError, match="non-finite"):
        ex.add_chunk(np.full_like(c, np.nan), 0.0, p, w, now=0.0)
    with pytest.raises(DeployError, match="observation pose"):
        ex.add_chunk(c, 0.0, p[:3], w, now=0.0)
    with pytest.raises(DeployError, match="obs_time <= now"):
        ex.add_chunk(c, 1.0, p, w, now=0.5)
