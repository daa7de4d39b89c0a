"""The 10 Hz deployment loop: observe, ask the policy for a chunk, execute it safely, repeat.

`run_episode` drives any `types.Arm` / `Gripper` / `Sensors` (the MuJoCo twin or the real FR3) with any chunk
source (`InProcessSource`, `InferenceClient`). On the robot clock, every 1/rate (0.1 s) tick:

1. the sensors are sampled (wrist, tactile, the contact audio since the last tick) with the TCP pose and the
   finger width; the last `history` (2) samples and the last 0.5 s of audio (zero-padded at the start of the
   episode) make the observation, exactly as training samples are made (history at t - 0.1 s and t);
2. when an observation is due (the start, then `plan.next_obs_time`: after the chunk's executed actions), it is
   submitted; the arm keeps tracking the current plan meanwhile (`arm.wait_until(..., until=future.done)`);
3. when the chunk arrives, `ChunkExecutor.add_chunk` makes the plan (skipping actions whose time has passed,
   ensembling), `SafetyFilter` checks it (workspace, table, per-step jumps) and the arm tracks it (the backend
   retimes it to the interpolator's speed limits); the gripper is commanded the plan's width one tick ahead
   (unless it streams the trajectory's widths itself: `follows_trajectory`, the simulated gripper at 200 Hz);
4. the stale-chunk watchdog holds the arm, then stops it, when no chunk comes; the state monitor checks every
   control tick (workspace, the end effector above the table, tilt, speed, joint margins, external force); with
   live sensors (`Sensors.ages()`) a stale stream holds the arm (no observation sent, no chunk applied), then
   stops it (StopReason.STALE_SENSOR).

The episode ends when the task reports done, at its duration, at a safety stop, an inference failure, a robot
error, or Ctrl-C (KeyboardInterrupt → StopReason.INTERRUPTED); the arm is always stopped (`arm.stop(reason)`)
before `run_episode` returns an `EpisodeResult`. Errors are results here, not exceptions, so a batch of
rollouts goes on and every rollout is recorded with its stop reason.

Latency: `DeployConfig.latency_s` injects extra latency on the robot clock (a chunk is applied no earlier than
obs_time + latency_s), and `blocking=True` waits for each chunk with the robot clock stopped (simulation only:
the physics does not run meanwhile). Together they give reproducible rollouts whose latency is exactly
`latency_s` whatever the machine's speed; the default (non-blocking, no injection) is what a real arm does.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import CancelledError, Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from polyumi.host.deploy.executor import ChunkPlan, LatencyStats
from polyumi.host.deploy.interpolate import limit_speed
from polyumi.host.deploy.safety import (
    SafetyConfig,
    SafetyFilter,
    SafetyMonitor,
    SensorWatchdog,
    Watchdog,
    WatchdogState,
)
from polyumi.host.deploy.types import Arm, ArmState, Gripper, SensorFrame, Sensors, StopReason, Trajectory
from polyumi.host.errors import (
    DeployError,
    InferenceError,
    RobotError,
    SafetyStop,
    SimError,
    TransientInferenceError,
)
from polyumi.learning.data.features import AUDIO_RATE, AUDIO_WINDOW_S, HISTORY, RATE_HZ, RawObservation

logger = logging.getLogger(__name__)

__all__ = ["DeployConfig", "EpisodeResult", "LoopStatus", "run_episode"]

_EPS = 1e-6


class ChunkSourceLike(Protocol):
    """What the loop needs of a `ChunkSource` (client.py): asynchronous chunks and a per-episode reset."""

    def submit(self, obs: RawObservation) -> Future[np.ndarray]: ...

    def reset(self, seed: int | None = None) -> None: ...


class ExecutorLike(Protocol):
    """What the loop needs of a `ChunkExecutor` (executor.py)."""

    def reset(self) -> None: ...

    def add_chunk(self, chunk: np.ndarray, obs_time: float, obs_pose: np.ndarray, obs_width: float,
                  now: float) -> ChunkPlan: ...

    def latency_stats(self) -> LatencyStats: ...


class TaskLike(Protocol):
    """What the loop needs of a simulated task (polyumi.host.sim.tasks.Task)."""

    @property
    def name(self) -> str: ...

    @property
    def duration_s(self) -> float: ...

    def done(self) -> bool: ...

    def metrics(self) -> dict[str, Any]: ...


class RecorderLike(Protocol):
    """What the loop feeds a recorder (polyumi.host.deploy.record.RolloutRecorder)."""

    def start(self, t0: float) -> None: ...

    def add_state(self, state: ArmState) -> None: ...

    def add_frame(self, frame: SensorFrame, width: float, *, audio: bool = True) -> None: ...

    def add_command(self, trajectory: Trajectory, obs_time: float, sent: float) -> None: ...

    def finish(self, result: EpisodeResult) -> str | None: ...


@dataclass(frozen=True)
class DeployConfig:
    """How one episode runs.

    duration_s: the episode's length on the robot clock (None: the task's `duration_s`; required without a task).
    rate_hz / history / audio_window_s: the observation as the policy was trained (10 Hz, 2 frames, 0.5 s).
    latency_s: extra latency injected on the robot clock (see the module docstring); 0 adds none.
    blocking: wait for each chunk with the robot clock stopped (simulation only: reproducible rollouts). The
        stale-chunk watchdog then counts robot time only, which stands still while the policy runs; a policy that
        hangs ends the episode (StopReason.INFERENCE) after `inference_timeout_s` of WALL time instead.
    inference_timeout_s: blocking only: the wall-clock budget for one chunk (a checkpoint on a slow CPU may take
        seconds; a hung one must not stall the command forever).
    approach_speed / approach_angular_speed: m/s, rad/s when moving to the episode's start pose (before t = 0,
        not recorded); the chunks' speed limits are the arm backend's (interpolate.limit_speed).
    settle_s: hold at the start pose before the episode starts.
    seed: passed to `source.reset` (the policy's sampling noise).
    """

    duration_s: float | None = None
    rate_hz: float = RATE_HZ
    history: int = HISTORY
    audio_window_s: float = AUDIO_WINDOW_S
    latency_s: float = 0.0
    blocking: bool = False
    inference_timeout_s: float = 30.0
    approach_speed: float = 0.1
    approach_angular_speed: float = 0.5
    settle_s: float = 0.3
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise DeployError(f"DeployConfig.duration_s: expected a positive number of seconds or None, got "
                              f"{self.duration_s}")
        for name in ("rate_hz", "audio_window_s", "approach_speed", "approach_angular_speed", "inference_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise DeployError(f"DeployConfig.{name}: expected > 0, got {v}")
        for name in ("latency_s", "settle_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise DeployError(f"DeployConfig.{name}: expected >= 0, got {v}")
        if self.history < 1:
            raise DeployError(f"DeployConfig.history: expected >= 1, got {self.history}")


@dataclass(frozen=True)
class LoopStatus:
    """What the live status line shows, once per tick."""

    t: float  # s since the episode start (robot clock)
    duration_s: float
    steps: int  # ticks so far
    chunks: int  # chunks applied
    latency_s: float  # the last chunk's observation-to-arrival latency
    skipped: int  # actions skipped (late) so far
    holding: bool  # the watchdog holds the arm
    score: float | None  # the task's running score, when it has one


@dataclass
class EpisodeResult:
    """How an episode went: why it ended, the task's metrics and the loop's own figures."""

    stop_reason: StopReason
    detail: str
    metrics: dict[str, Any]
    latency: dict[str, float | int]  # obs → chunk latency (s): last, median, p95, max, count
    steps: int  # 10 Hz ticks
    chunks: int
    skipped: int  # late actions skipped
    holds: int  # watchdog holds
    clipped: int  # targets clipped onto the workspace limits
    duration_s: float  # robot time from the start
    wall_s: float
    episode_id: str | None = None  # the recording's id in the episode store
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able (the command's output line)."""
        return {"stop_reason": self.stop_reason.value, "detail": self.detail, "metrics": self.metrics,
                "latency": dict(self.latency), "steps": self.steps, "chunks": self.chunks, "skipped": self.skipped,
                "holds": self.holds, "clipped": self.clipped, "duration_s": round(self.duration_s, 4),
                "wall_s": round(self.wall_s, 3), "episode_id": self.episode_id, **self.extra}


@dataclass
class _Sample:
    t: float
    pose: np.ndarray
    width: float
    wrist: np.ndarray
    tactile: np.ndarray


@dataclass
class _Pending:
    future: Future[np.ndarray]
    t_obs: float
    pose: np.ndarray
    width: float


class _Stop(Exception):
    """Ends the episode from inside the loop with a reason (already logged)."""

    def __init__(self, reason: StopReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


class _Episode:
    def __init__(self, arm: Arm, gripper: Gripper, sensors: Sensors, source: ChunkSourceLike,
                 executor: ExecutorLike, safety: SafetyConfig, task: TaskLike | None, recorder: RecorderLike | None,
                 on_status: Callable[[LoopStatus], None] | None, config: DeployConfig) -> None:
        self.arm, self.gripper, self.sensors, self.source, self.executor = arm, gripper, sensors, source, executor
        self.task, self.recorder, self.on_status, self.cfg = task, recorder, on_status, config
        self.safety = safety
        self.filter = SafetyFilter(safety)
        self.monitor = SafetyMonitor(safety)
        self.watchdog = Watchdog(safety)
        duration = config.duration_s if config.duration_s is not None else (task.duration_s if task else None)
        if duration is None:
            raise DeployError("run_episode: expected a task or DeployConfig.duration_s, got neither")
        self.duration = float(duration)
        self.dt = 1.0 / config.rate_hz
        self.samples: deque[_Sample] = deque(maxlen=config.history)
        self.audio = np.zeros(round(config.audio_window_s * AUDIO_RATE), dtype=np.float32)
        self.pending: _Pending | None = None
        self.traj: Trajectory | None = None
        self.start_pose: np.ndarray = np.eye(4)
        self.next_obs = 0.0
        self.steps = 0
        self.chunks = 0
        self.transient_failures = 0  # requests that failed but may succeed when asked again (TransientInferenceError)
        self.holding = False
        self.last_latency = 0.0
        self._floor = -math.inf
        self.t0 = arm.now()
        self.streams_widths = bool(getattr(gripper, "follows_trajectory", False))
        ages = getattr(sensors, "ages", None)
        self.sensor_ages: Callable[[], dict[str, float]] | None = ages if callable(ages) else None
        self.sensor_watchdog = SensorWatchdog(safety)

    # --- the monitor every control tick sees -------------------------------------------------------------------
    def _check(self, state: ArmState) -> StopReason | None:
        if self.recorder is not None:
            self.recorder.add_state(state)
        return self.monitor(state)

    def _wait(self, t: float, until: Callable[[], bool] | None = None) -> None:
        before = self.arm.now()
        try:
            self.arm.wait_until(t, monitor=self._check, until=until)
        except SafetyStop as exc:  # the arm has stopped; the monitor knows the numbers
            raise _Stop(StopReason(exc.reason), self.monitor.last_detail or exc.detail) from exc
        if self.arm.now() <= before and (until is None or not until()):
            # the clock did not move: `t` is within the arm's control period, so the arm counts it as reached
            self._floor = max(self._floor, t)

    def _now(self) -> float:
        """The robot clock, or a time the arm already counted as reached (less than one control tick ahead)."""
        return max(self.arm.now(), self._floor)

    # --- phases ------------------------------------------------------------------------------------------------
    def approach(self, pose: np.ndarray) -> None:
        """Move to `pose` at the approach speed and settle there (before the episode's t = 0)."""
        now = self.arm.now()
        cur = np.asarray(self.arm.state().tcp_pose, dtype=np.float64)
        traj = Trajectory(times=np.array([now, now + self.dt]), poses=np.stack([cur, np.asarray(pose, np.float64)]))
        traj = limit_speed(traj, cur, now, max_linear=self.cfg.approach_speed,
                           max_angular=self.cfg.approach_angular_speed)
        traj = self._checked(traj, cur, now)
        self.arm.set_trajectory(traj)
        logger.info("approach: moving %.3f m to the start pose in %.2f s",
                    float(np.linalg.norm(traj.poses[-1][:3, 3] - cur[:3, 3])), float(traj.times[-1] - now))
        self._wait(float(traj.times[-1]) + self.cfg.settle_s)

    def _checked(self, traj: Trajectory, tcp_pose: np.ndarray, now: float,
                 commit_until: float | None = None) -> Trajectory:
        try:
            return self.filter.filter(traj, tcp_pose, now, commit_until=commit_until)
        except SafetyStop as exc:
            raise _Stop(StopReason(exc.reason), exc.detail) from exc

    def sample(self) -> None:
        """Sample the sensors, the TCP and the fingers at this tick (history, audio window, recording)."""
        state = self.arm.state()
        frame = self.sensors.read()
        width = float(self.gripper.width())
        first = self.steps == 0
        if not first:  # the first read holds what came before t = 0 (the approach): the window starts silent
            a = np.asarray(frame.audio, dtype=np.float32).ravel()
            n = self.audio.size
            self.audio = np.concatenate([self.audio, a])[-n:] if a.size < n else a[-n:].copy()
        self.samples.append(_Sample(t=state.t, pose=np.asarray(state.tcp_pose, dtype=np.float64).copy(),
                                    width=width, wrist=np.array(frame.wrist), tactile=np.array(frame.tactile)))
        if self.recorder is not None:
            if first:
                self.recorder.add_state(state)
            self.recorder.add_frame(frame, width, audio=not first)

    def observation(self) -> RawObservation:
        h = list(self.samples)
        while len(h) < self.cfg.history:  # the episode's first tick: repeat the oldest sample
            h.insert(0, h[0])
        return RawObservation(wrist=[s.wrist for s in h], tactile=[s.tactile for s in h], audio=self.audio.copy(),
                              poses=[s.pose for s in h], widths=[s.width for s in h], start_pose=self.start_pose)

    def submit(self) -> None:
        obs = self.observation()
        latest = self.samples[-1]
        self.pending = _Pending(self.source.submit(obs), t_obs=latest.t, pose=latest.pose, width=latest.width)

    def command_gripper(self, now: float) -> None:
        """The plan's width one tick ahead (the gripper moves there meanwhile, rate-limited); not while holding,
        and never to a gripper that streams the trajectory's widths itself (`follows_trajectory`: SimGripper at
        200 Hz; a command would override its streaming with 10 Hz steps)."""
        if self.streams_widths:
            return
        if self.traj is not None and self.traj.widths.size and not self.holding:
            self.gripper.command(float(np.interp(now + self.dt, self.traj.times, self.traj.widths)))

    def apply(self) -> None:
        """The pending chunk has arrived: plan, check, retime, track."""
        p = self.pending
        assert p is not None
        self.pending = None
        try:
            chunk = p.future.result(timeout=0)
        except (CancelledError, FutureTimeout) as exc:
            detail = f"the chunk request ended without a chunk ({exc!r})"
            logger.warning("inference failed: %s", detail)
            raise _Stop(StopReason.INFERENCE, detail) from exc
        except TransientInferenceError as exc:
            # one request failed but the server may answer the next (a timeout; the client reconnects): keep
            # tracking the current plan, ask again at once, and let the chunk watchdog hold / stop if it persists
            self.transient_failures += 1
            logger.warning("inference: request failed (%s); executing the current plan and asking again "
                           "(%d so far this episode)", exc, self.transient_failures)
            self.next_obs = self.arm.now()
            return
        except InferenceError as exc:
            logger.warning("inference failed: %s", exc)
            raise _Stop(StopReason.INFERENCE, str(exc)) from exc
        now = self.arm.now()
        try:
            plan = self.executor.add_chunk(chunk, p.t_obs, p.pose, p.width, now)
        except DeployError as exc:
            logger.warning("inference failed: unusable chunk: %s", exc)
            raise _Stop(StopReason.INFERENCE, f"unusable chunk: {exc}") from exc
        self.last_latency = plan.latency
        if self.sensor_watchdog.state is not WatchdogState.RUN:  # observed from a stale stream: not executed
            logger.info("sensor watchdog: dropping a chunk observed while a stream was stale")
            return
        state = self.arm.state()
        tcp = np.asarray(state.tcp_pose, dtype=np.float64)
        traj = plan.trajectory
        if self.holding:  # the arm tracks the held pose, not the stale plan the executor continues from
            poses = np.array(traj.poses, dtype=np.float64)
            poses[0] = tcp
            traj = Trajectory(times=traj.times, poses=poses, widths=traj.widths)
        traj = self._checked(traj, tcp, now, commit_until=plan.next_obs_time)
        self.arm.set_trajectory(traj)  # the backend retimes it to its speed limits (interpolate.limit_speed)
        if self.recorder is not None:
            self.recorder.add_command(traj, p.t_obs, now)
        self.traj = traj
        self.watchdog.feed(now)
        self.holding = False
        self.chunks += 1
        self.next_obs = plan.next_obs_time
        self.command_gripper(now)

    def _stale(self) -> None:
        """The watchdog's verdict while a chunk is pending: hold once, stop at the stop timeout."""
        now = self._now()
        verdict = self.watchdog.check(now)
        if verdict is WatchdogState.STOP:
            err = self.watchdog.stop_error(now)
            raise _Stop(StopReason.STALE_CHUNK, err.detail)
        if verdict is WatchdogState.HOLD and not self.holding:
            self.arm.hold()
            self.holding = True

    def wait_tick(self, t_next: float) -> None:
        """Track until the next tick, applying the pending chunk as soon as it is ready."""
        while self._now() < t_next - _EPS:
            p = self.pending
            if p is None:
                self._wait(t_next)
                continue
            ready_at = p.t_obs + self.cfg.latency_s
            if self.cfg.blocking and not p.future.done():
                # the robot clock stands still (simulation) while the policy runs: no robot time passes, so the
                # watchdog has nothing to count; a wall-clock budget catches a hung policy
                t_wait = time.monotonic()
                try:
                    p.future.result(timeout=self.cfg.inference_timeout_s)
                except FutureTimeout:
                    detail = (f"no chunk after {time.monotonic() - t_wait:.1f} s of wall time with the robot clock "
                              f"stopped (inference_timeout_s {self.cfg.inference_timeout_s:g} s)")
                    logger.warning("inference failed: %s", detail)
                    raise _Stop(StopReason.INFERENCE, detail) from None
                except (InferenceError, CancelledError):
                    pass  # apply() turns it into the stop
            if p.future.done():
                if self._now() >= ready_at - _EPS:
                    self.apply()
                    continue
                self._stale()
                deadline = min(t_next, ready_at, self._watchdog_deadline())
                self._wait(deadline)
            else:
                self._stale()
                deadline = min(t_next, self._watchdog_deadline())
                self._wait(deadline, until=p.future.done)

    def check_sensors(self) -> bool:
        """The sensor watchdog on live streams (`Sensors.ages()`, LiveSensors): hold while one is stale, stop when
        it stays so; True when the observation may be sent."""
        if self.sensor_ages is None:
            return True
        verdict = self.sensor_watchdog.check(self.sensor_ages())
        if verdict is WatchdogState.STOP:
            raise _Stop(StopReason.STALE_SENSOR, self.sensor_watchdog.detail)
        if verdict is WatchdogState.HOLD:
            if not self.holding:
                self.arm.hold()
                self.holding = True
            return False
        return True

    def _watchdog_deadline(self) -> float:
        return self.watchdog.stop_deadline if self.holding else self.watchdog.hold_deadline

    def status(self) -> None:
        if self.on_status is None:
            return
        score = None
        if self.task is not None:
            s = self.task.metrics().get("score")
            score = float(s) if isinstance(s, (int, float)) else None
        self.on_status(LoopStatus(t=self.arm.now() - self.t0, duration_s=self.duration, steps=self.steps,
                                  chunks=self.chunks, latency_s=self.last_latency,
                                  skipped=self._skipped(),
                                  holding=self.holding, score=score))

    def _skipped(self) -> int:
        return int(getattr(self.executor, "skipped_total", 0))

    def run(self, start_pose: np.ndarray | None) -> tuple[StopReason, str]:
        self.source.reset(self.cfg.seed)
        self.executor.reset()
        self.monitor.reset()
        if start_pose is not None:
            self.approach(start_pose)
        self.t0 = self.arm.now()
        self.start_pose = np.asarray(self.arm.state().tcp_pose, dtype=np.float64).copy()
        self.watchdog.reset(self.t0)
        self.next_obs = self.t0
        if self.recorder is not None:
            self.recorder.start(self.t0)
        end = self.t0 + self.duration
        logger.info("episode: %.1f s at %.0f Hz%s", self.duration, self.cfg.rate_hz,
                    f", injected latency {self.cfg.latency_s * 1e3:.0f} ms" if self.cfg.latency_s else "")
        while True:
            self.sample()
            now = self._now()
            self.steps += 1
            fresh = self.check_sensors()
            self.command_gripper(now)
            self.status()
            if self.task is not None and self.task.done():
                return StopReason.DONE, "the task reports done"
            if now >= end - _EPS:
                return StopReason.DONE, f"ran the episode's {self.duration:g} s"
            if fresh and self.pending is None and self.next_obs - now <= self.dt / 2:
                self.submit()
            self.wait_tick(min(self.t0 + self.steps * self.dt, end))


def run_episode(arm: Arm, gripper: Gripper, sensors: Sensors, source: ChunkSourceLike, executor: ExecutorLike,
                safety: SafetyConfig, task: TaskLike | None = None, recorder: RecorderLike | None = None,
                on_status: Callable[[LoopStatus], None] | None = None, *, config: DeployConfig | None = None,
                start_pose: np.ndarray | None = None) -> EpisodeResult:
    """Run one episode (see the module docstring); the arm is stopped when this returns.

    `start_pose` (4, 4): moved to first at `config.approach_speed` (the task's start pose); None starts where the
    arm is. The source and executor are reset here; closing them is the caller's.
    """
    cfg = config if config is not None else DeployConfig()
    ep = _Episode(arm, gripper, sensors, source, executor, safety, task, recorder, on_status, cfg)
    wall0 = time.monotonic()
    try:
        reason, detail = ep.run(start_pose)
    except _Stop as stop:
        reason, detail = stop.reason, stop.detail
    except SafetyStop as exc:  # a trip the arm raised outside wait_until (FrankyArm's feeder thread monitors too)
        reason, detail = StopReason(exc.reason), exc.detail
        logger.warning("safety stop (%s): %s", exc.reason, exc.detail)
    except KeyboardInterrupt:
        reason, detail = StopReason.INTERRUPTED, "Ctrl-C"
        logger.warning("interrupted (Ctrl-C): stopping the arm")
    except (RobotError, SimError) as exc:
        reason, detail = StopReason.ROBOT_ERROR, f"{type(exc).__name__}: {exc}"
        logger.warning("robot error: %s", exc)
    except BaseException as exc:  # a bug or an unexpected error: the arm stops before it propagates
        logger.error("the loop failed (%s: %s): stopping the arm", type(exc).__name__, exc)
        with contextlib.suppress(Exception):
            arm.stop(StopReason.ROBOT_ERROR)
        raise
    finally:
        if ep.pending is not None:
            ep.pending.future.cancel()
    try:
        arm.stop(reason)
    except KeyboardInterrupt:
        arm.stop(reason)  # a second Ctrl-C during the stop: stop again (idempotent), then report
    except RobotError as exc:
        logger.warning("stopping the arm failed: %s", exc)
    t_end = arm.now()
    stats = executor.latency_stats()
    metrics: dict[str, Any] = dict(task.metrics()) if task is not None else {}
    result = EpisodeResult(stop_reason=reason, detail=detail, metrics=metrics,
                           latency={"last": stats.last, "median": stats.median, "p95": stats.p95, "max": stats.max,
                                    "count": stats.count},
                           steps=ep.steps, chunks=ep.chunks, skipped=ep._skipped(), holds=ep.watchdog.holds,
                           clipped=ep.filter.clipped, duration_s=max(t_end - ep.t0, 0.0),
                           wall_s=time.monotonic() - wall0,
                           extra={"peak_force_n": round(ep.monitor.peak_force, 3),
                                  "peak_speed_mps": round(ep.monitor.peak_speed, 4),
                                  "transient_inference_failures": ep.transient_failures})
    logger.info("episode ended (%s): %s; %d chunks in %.2f s, latency median %.0f ms, p95 %.0f ms",
                reason.value, detail, ep.chunks, result.duration_s, stats.median * 1e3, stats.p95 * 1e3)
    if recorder is not None:
        result.episode_id = recorder.finish(result)
    return result
