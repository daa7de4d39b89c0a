"""Chunked execution at 10 Hz: a policy's (16, 10) action chunk becomes a trajectory of absolute TCP targets.

Per chunk (`ChunkExecutor.add_chunk`):

1. The chunk is made absolute with the pose and width at its OBSERVATION time (`features.chunk_to_targets`):
   action j refers to obs_time + (j+1)/rate, relative to the pose the policy saw, not to where the arm is now.
2. Actions whose time has already passed, or lies less than `min_lead_s` ahead, are skipped: the measured
   latency (obs_time → now) decides how many. Their count is logged and returned.
3. The first `execute` remaining actions are temporally ensembled (ACT, Zhao et al. 2023) with the predictions
   that up to `ensemble - 1` earlier chunks made for the same times (interpolated there: linear position,
   slerp rotation); weights w_i = exp(-m·i), i = 0 for the OLDEST prediction; positions and widths are weighted
   means, rotations the weighted chordal mean (`geometry.rotation_mean`).
4. The rest of the chunk follows as predicted, so a late next chunk does not stall the arm; the next
   observation is due at the time of the last executed action (`ChunkPlan.next_obs_time`).

The measured latency (obs_time → the chunk's arrival) is kept: `latency_stats()` gives last / median / p95 /
max, logged at INFO every `log_every` chunks. docs/inference-server.md ("Execution") explains the choices.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from polyumi.host.deploy.types import Trajectory
from polyumi.host.errors import DeployError
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, RATE_HZ, chunk_to_targets
from polyumi.learning.geometry import interpolate_poses, make_pose, rotation_mean

logger = logging.getLogger(__name__)

__all__ = ["ChunkExecutor", "ChunkPlan", "ExecutorConfig", "LatencyStats", "ensemble_weights"]


@dataclass(frozen=True)
class ExecutorConfig:
    """How chunks are executed.

    rate_hz: the policy's action rate (the chunk's actions are 1/rate apart; 10 Hz as in training).
    execute: actions executed (ensembled) per chunk before the next observation: 3 → 0.3 s per chunk at 10 Hz,
        about three inference round trips of slack on a GPU server.
    ensemble: at most this many chunks (the newest and `ensemble - 1` earlier ones) vote on an action; 1
        disables ensembling. With execute=3 a target time is covered by at most ceil(16 / 3) = 6 chunks.
    ensemble_m: m in w_i = exp(-m·i), i = 0 for the oldest prediction. ACT uses m = 0.01 per step with
        ~100 votes; with ≤ 4 votes m = 0.1 gives weights 1 : 0.90 : 0.82 : 0.74 — close to an average, which
        is what smooths the chunk switch, with the oldest (already partly executed) plan a little ahead.
        m < 0 favours the newest prediction instead (more reactive, larger switches); m = 0 averages.
    min_lead_s: an action is executed only if its time lies at least this far ahead of `now` when the chunk
        arrives (the controller needs a few ticks to start towards it); earlier ones are skipped.
    horizon: actions per chunk (16).
    log_every: log the latency statistics at INFO every this many chunks (0: never).
    window: chunks the latency statistics cover (the most recent ones).
    """

    rate_hz: float = RATE_HZ
    execute: int = 3
    ensemble: int = 4
    ensemble_m: float = 0.1
    min_lead_s: float = 0.02
    horizon: int = ACTION_HORIZON
    log_every: int = 10
    window: int = 1000

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise DeployError(f"ExecutorConfig.rate_hz: expected a positive rate, got {self.rate_hz}")
        if not self.horizon >= 1:
            raise DeployError(f"ExecutorConfig.horizon: expected >= 1, got {self.horizon}")
        if not 1 <= self.execute <= self.horizon:
            raise DeployError(f"ExecutorConfig.execute: expected 1..{self.horizon}, got {self.execute}")
        if self.ensemble < 1:
            raise DeployError(f"ExecutorConfig.ensemble: expected >= 1 (1 disables it), got {self.ensemble}")
        if not math.isfinite(self.ensemble_m):
            raise DeployError(f"ExecutorConfig.ensemble_m: expected a finite number, got {self.ensemble_m}")
        if not (math.isfinite(self.min_lead_s) and 0 <= self.min_lead_s < 1 / self.rate_hz):
            raise DeployError(f"ExecutorConfig.min_lead_s: expected 0 <= s < {1 / self.rate_hz} (one action "
                              f"period), got {self.min_lead_s}")
        if self.log_every < 0 or self.window < 1:
            raise DeployError(f"ExecutorConfig: expected log_every >= 0 and window >= 1, got {self.log_every}, "
                              f"{self.window}")


def ensemble_weights(n: int, m: float) -> npt.NDArray[np.float64]:
    """w_i = exp(-m·i) for i = 0 (the oldest prediction) .. n-1 (the newest), normalized to sum 1."""
    w = np.exp(-float(m) * np.arange(n, dtype=np.float64))
    out: npt.NDArray[np.float64] = w / w.sum()
    return out


@dataclass(frozen=True)
class LatencyStats:
    """Observation-to-chunk latency (s) over the executor's window."""

    last: float
    median: float
    p95: float
    max: float
    count: int

    def as_dict(self) -> dict[str, float | int]:
        return {"last": self.last, "median": self.median, "p95": self.p95, "max": self.max, "count": self.count}


@dataclass(frozen=True)
class ChunkPlan:
    """What to send the arm for one chunk.

    trajectory: starts at `now` with the target the arm was tracking (the previous plan sampled at `now`, or
        the observation pose for the first chunk), so the switch is continuous; then every remaining action of
        the chunk: the first `executed` ensembled, the rest as predicted. Widths are always present.
    action_times: the times of the remaining actions (the trajectory's times without the leading point).
    next_obs_time: the time of the last executed action: observe then, for the next chunk.
    skipped: actions dropped because their time was ≤ now + min_lead_s.
    executed: actions ensembled for execution (≤ execute; fewer when the chunk ran short).
    votes: per executed action, how many chunks' predictions were averaged (1 = the newest alone).
    latency: now - obs_time (s).
    """

    trajectory: Trajectory
    action_times: npt.NDArray[np.float64]
    next_obs_time: float
    skipped: int
    executed: int
    votes: tuple[int, ...]
    latency: float


@dataclass
class _Predicted:
    times: npt.NDArray[np.float64]  # (K,)
    poses: npt.NDArray[np.float64]  # (K, 4, 4)
    widths: npt.NDArray[np.float64]  # (K,)


@dataclass
class ChunkExecutor:
    """Turns chunks into trajectories (see the module docstring); one per episode, `reset()` between episodes."""

    config: ExecutorConfig = field(default_factory=ExecutorConfig)

    def __post_init__(self) -> None:
        self._history: deque[_Predicted] = deque(maxlen=max(self.config.ensemble - 1, 1))
        self._latencies: deque[float] = deque(maxlen=self.config.window)
        self._plan: ChunkPlan | None = None
        self.chunks = 0
        self.skipped_total = 0

    def reset(self) -> None:
        """Forget earlier chunks, the current plan and the latency statistics (a new episode)."""
        self._history.clear()
        self._latencies.clear()
        self._plan = None
        self.chunks = 0
        self.skipped_total = 0

    @property
    def plan(self) -> ChunkPlan | None:
        """The newest plan (None before the first chunk)."""
        return self._plan

    def add_chunk(self, chunk: npt.ArrayLike, obs_time: float, obs_pose: npt.ArrayLike, obs_width: float,
                  now: float) -> ChunkPlan:
        """The plan for a chunk predicted from the observation at `obs_time` (pose, width then), arriving at `now`."""
        cfg = self.config
        c = np.asarray(chunk, dtype=np.float64)
        if c.shape != (cfg.horizon, ACTION_DIM) or not np.isfinite(c).all():
            raise DeployError(f"chunk: expected a finite ({cfg.horizon}, {ACTION_DIM}) array, got shape {c.shape}"
                              + ("" if c.shape != (cfg.horizon, ACTION_DIM) else " with non-finite values"))
        if not (math.isfinite(obs_time) and math.isfinite(now)) or now < obs_time:
            raise DeployError(f"chunk: expected obs_time <= now, got obs_time {obs_time}, now {now}")
        pose0 = np.asarray(obs_pose, dtype=np.float64)
        if pose0.shape != (4, 4) or not np.isfinite(pose0).all() or not math.isfinite(obs_width):
            raise DeployError(f"chunk: expected a finite (4, 4) observation pose and width, got {pose0.shape}, "
                              f"{obs_width}")
        poses, widths = chunk_to_targets(c, pose0, float(obs_width))
        times = float(obs_time) + (np.arange(cfg.horizon, dtype=np.float64) + 1.0) / cfg.rate_hz
        latency = float(now) - float(obs_time)
        self._latencies.append(latency)

        keep = times > now + cfg.min_lead_s
        skipped = int(np.count_nonzero(~keep))
        start_pose, start_width = self._current_target(now, pose0, float(obs_width))
        if skipped:
            logger.debug("chunk %d: skipped %d action(s), latency %.0f ms", self.chunks, skipped, latency * 1e3)
        rem_t, rem_p, rem_w = times[keep], poses[keep].copy(), widths[keep].copy()
        n_exec = min(cfg.execute, rem_t.shape[0])
        votes: list[int] = []
        for k in range(n_exec):
            rem_p[k], rem_w[k], n = self._ensemble(rem_t[k], rem_p[k], rem_w[k])
            votes.append(n)
        self._history.append(_Predicted(times, poses, widths))
        if n_exec == 0:
            logger.warning("chunk %d arrived %.0f ms after its observation: every action had passed; holding",
                           self.chunks, latency * 1e3)

        traj = Trajectory(times=np.concatenate([[float(now)], rem_t]),
                          poses=np.concatenate([start_pose[None], rem_p]),
                          widths=np.concatenate([[start_width], rem_w]))
        next_obs = float(rem_t[n_exec - 1]) if n_exec else float(now)
        plan = ChunkPlan(trajectory=traj, action_times=rem_t, next_obs_time=next_obs, skipped=skipped,
                         executed=n_exec, votes=tuple(votes), latency=latency)
        self._plan = plan
        self.chunks += 1
        self.skipped_total += skipped
        if cfg.log_every and self.chunks % cfg.log_every == 0:
            s = self.latency_stats()
            logger.info("latency over %d chunks: last %.0f ms, median %.0f ms, p95 %.0f ms, max %.0f ms; "
                        "%d action(s) skipped so far", s.count, s.last * 1e3, s.median * 1e3, s.p95 * 1e3,
                        s.max * 1e3, self.skipped_total)
        return plan

    def latency_stats(self) -> LatencyStats:
        """Latency (s) over the last `window` chunks; zeros before the first chunk."""
        if not self._latencies:
            return LatencyStats(0.0, 0.0, 0.0, 0.0, 0)
        a = np.asarray(self._latencies, dtype=np.float64)
        return LatencyStats(last=float(a[-1]), median=float(np.median(a)), p95=float(np.percentile(a, 95)),
                            max=float(a.max()), count=int(a.size))

    def _current_target(self, now: float, obs_pose: npt.NDArray[np.float64],
                        obs_width: float) -> tuple[npt.NDArray[np.float64], float]:
        """What the arm tracks at `now`: the previous plan sampled there, or the observation pose at first."""
        if self._plan is None:
            return obs_pose, obs_width
        tr = self._plan.trajectory
        pose = interpolate_poses(tr.times, tr.poses, [now])[0]
        return pose, float(np.interp(now, tr.times, tr.widths))

    def _ensemble(self, t: float, pose: npt.NDArray[np.float64],
                  width: float) -> tuple[npt.NDArray[np.float64], float, int]:
        """The weighted mean of the newest prediction for time t with the earlier chunks' predictions for t."""
        if self.config.ensemble <= 1:
            return pose, width, 1
        # oldest first; only chunks whose actions span t (no extrapolation beyond a chunk's horizon)
        older = [h for h in self._history if h.times[0] <= t <= h.times[-1]]
        if not older:
            return pose, width, 1
        ps = np.stack([interpolate_poses(h.times, h.poses, [t])[0] for h in older] + [pose])
        ws = np.asarray([float(np.interp(t, h.times, h.widths)) for h in older] + [width])
        w = ensemble_weights(ps.shape[0], self.config.ensemble_m)
        mean = make_pose(rotation_mean(ps[:, :3, :3], w), np.einsum("k,ki->i", w, ps[:, :3, 3]))
        return mean, float(w @ ws), int(ps.shape[0])
