"""The 10 Hz loop against a kinematic fake arm (fast, exact) and the MuJoCo SimArm with the inference server.

The fake arm follows its trajectory exactly (the interpolator's sampling, retimed like the real backends), so
what these tests see is the loop's own behaviour: latency handling, the watchdog, the safety stops, Ctrl-C,
the recording.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from polyumi.host.deploy.client import InProcessSource
from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig
from polyumi.host.deploy.interpolate import TrajectorySampler, limit_speed
from polyumi.host.deploy.loop import DeployConfig, EpisodeResult, LoopStatus, run_episode
from polyumi.host.deploy.record import RolloutRecorder
from polyumi.host.deploy.safety import SafetyConfig
from polyumi.host.deploy.types import Arm, ArmState, SensorFrame, StateMonitor, StopReason, Trajectory
from polyumi.host.errors import SafetyStop, TransientInferenceError
from polyumi.learning.data.features import RawObservation, action_chunk
from polyumi.learning.geometry import make_pose

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Scene

DOWN = np.diag([1.0, -1.0, -1.0])  # the TCP pointing down
START = make_pose(DOWN, [0.45, 0.0, 0.30])


class FakeArm:
    """A kinematic arm: the TCP is exactly the (speed-limited) command, sampled every `dt` of robot time."""

    def __init__(self, pose: np.ndarray = START, dt: float = 0.002, interrupt_at: float | None = None) -> None:
        self.t = 0.0
        self.dt = dt
        self.cmd = np.array(pose, dtype=np.float64)
        self.twist = np.zeros(6)
        self.sampler: TrajectorySampler | None = None
        self.stopped: StopReason | None = None
        self.interrupt_at = interrupt_at
        self.commands: list[tuple[float, np.ndarray]] = []  # (t, command) every tick
        self.holds = 0
        self.wrench = np.zeros(6)
        self.q = np.zeros(7)

    def now(self) -> float:
        return self.t

    def state(self) -> ArmState:
        return ArmState(t=self.t, tcp_pose=self.cmd.copy(), tcp_twist=self.twist.copy(), q=self.q.copy(),
                        dq=np.zeros(7), external_wrench=self.wrench.copy(), joint_lower=np.full(7, -2.5),
                        joint_upper=np.full(7, 2.5))

    def set_trajectory(self, trajectory: Trajectory) -> None:
        if self.stopped is None:
            self.sampler = TrajectorySampler(limit_speed(trajectory, self.cmd, self.t))

    def hold(self) -> None:
        self.sampler = None
        self.twist[:] = 0
        self.holds += 1

    def _tick(self) -> None:
        self.t += self.dt
        if self.sampler is not None:
            self.sampler.sample_into(self.t, self.cmd, self.twist)
        self.commands.append((self.t, self.cmd.copy()))
        if self.interrupt_at is not None and self.t >= self.interrupt_at:
            raise KeyboardInterrupt

    def wait_until(self, t: float, *, monitor: StateMonitor | None = None,
                   until: Callable[[], bool] | None = None) -> None:
        while self.t < t - self.dt / 2:
            self._tick()
            if monitor is not None:
                reason = monitor(self.state())
                if reason is not None:
                    self.stop(reason)
                    raise SafetyStop(reason.value, "monitor")
            if until is not None and until():
                return

    def stop(self, reason: StopReason) -> None:
        if self.stopped is None:
            self.stopped = reason
            self.sampler = None
            self.twist[:] = 0

    def close(self) -> None:
        pass


class FakeGripper:
    def __init__(self) -> None:
        self.w = 0.05
        self.commands: list[float] = []

    def command(self, width: float) -> None:
        self.commands.append(width)
        self.w = width

    def width(self) -> float:
        return self.w


class FakeSensors:
    """Tiny frames and 16 kHz audio that follow the arm's clock (a tone, so the recording has signal)."""

    def __init__(self, arm: Arm) -> None:
        self.arm = arm
        self.last = 0.0
        self.reads = 0

    def read(self) -> SensorFrame:
        t = self.arm.now()
        n = round((t - self.last) * 16000)
        self.last = t
        self.reads += 1
        img = np.full((12, 16, 3), self.reads % 256, dtype=np.uint8)
        audio = (0.1 * np.sin(np.arange(n) * 0.3)).astype(np.float32)
        return SensorFrame(t=t, wrist=img, tactile=img[:9].copy(), audio=audio)


class LinePolicy:
    """Moves the TCP along +x at `speed` from wherever it observes it (a scripted policy, like the experts)."""

    def __init__(self, speed: float = 0.1, offset: np.ndarray | None = None) -> None:
        self.speed = speed
        self.offset = np.zeros(3) if offset is None else offset  # added to every target (a bad policy)
        self.calls = 0

    def predict(self, obs: RawObservation) -> np.ndarray:
        self.calls += 1
        pose = np.asarray(obs.poses[-1])
        steps = (np.arange(16) + 1.0) / 10.0
        future = np.repeat(pose[None], 16, axis=0)
        future[:, 0, 3] += self.speed * steps
        future[:, :3, 3] += self.offset
        return action_chunk(future, np.full(16, 0.04), pose, obs.widths[-1])

    def reset(self, seed: int | None = None) -> None:
        self.calls = 0


class NeverSource:
    """A source whose chunks never come (a hung server)."""

    def __init__(self) -> None:
        self.futures: list[Future[np.ndarray]] = []

    def submit(self, obs: RawObservation) -> Future[np.ndarray]:
        f: Future[np.ndarray] = Future()
        self.futures.append(f)
        return f

    def reset(self, seed: int | None = None) -> None:
        pass


def run(arm: FakeArm, source: Any, *, duration: float = 2.0, safety: SafetyConfig | None = None,
        recorder: RolloutRecorder | None = None, on_status: Callable[[LoopStatus], None] | None = None,
        **cfg: Any) -> EpisodeResult:
    return run_episode(arm, FakeGripper(), FakeSensors(arm), source, ChunkExecutor(ExecutorConfig()),
                       safety or SafetyConfig(), recorder=recorder, on_status=on_status,
                       config=DeployConfig(duration_s=duration, **cfg))


def max_step(arm: FakeArm) -> float:
    """The largest change of the command between consecutive ticks (m)."""
    p = np.array([c[:3, 3] for _, c in arm.commands])
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).max())


@pytest.fixture
def source() -> Any:
    src = InProcessSource(LinePolicy())
    yield src
    src.close()


def test_an_episode_tracks_a_scripted_policy(source: InProcessSource) -> None:
    arm = FakeArm()
    result = run(arm, source, duration=2.0, blocking=True)
    assert result.stop_reason is StopReason.DONE
    assert result.steps == 21  # ticks at 0, 0.1, ..., 2.0 s
    assert arm.stopped is StopReason.DONE
    moved = arm.cmd[0, 3] - START[0, 3]
    assert 0.17 < moved < 0.21  # 0.1 m/s for 2 s
    assert result.latency["median"] == pytest.approx(0.0, abs=1e-9)
    assert max_step(arm) < 0.1 * arm.dt * 1.5  # smooth at 0.1 m/s


def test_latency_injection_150ms_tracks_without_jumps(source: InProcessSource) -> None:
    """A chunk that comes 150 ms after its observation: the late actions are skipped, the rest is ensembled,
    and the command moves continuously at the policy's speed."""
    arm = FakeArm()
    result = run(arm, source, duration=3.0, latency_s=0.15, blocking=True)
    assert result.stop_reason is StopReason.DONE
    assert result.latency["median"] == pytest.approx(0.15, abs=0.003)
    assert result.skipped >= result.chunks  # the action at +0.1 s is always late
    assert result.holds == 0
    moved = arm.cmd[0, 3] - START[0, 3]
    assert 0.25 < moved < 0.31
    t = np.array([t for t, _ in arm.commands])
    speeds = np.linalg.norm(np.diff([c[:3, 3] for _, c in arm.commands], axis=0), axis=1) / arm.dt
    # the first chunk starts from rest 150 ms late: the arm catches up at the speed limit, then no jumps
    assert speeds[t[1:] > 0.5].max() < 0.1 * 1.2
    assert np.abs(np.array([c[1, 3] for _, c in arm.commands])).max() < 1e-6  # stays on the line


def test_the_watchdog_holds_then_stops_the_arm() -> None:
    arm = FakeArm()
    src = NeverSource()
    safety = SafetyConfig(hold_after_s=0.5, stop_after_s=1.2)
    result = run(arm, src, duration=5.0, safety=safety)
    assert result.stop_reason is StopReason.STALE_CHUNK
    assert arm.stopped is StopReason.STALE_CHUNK
    assert result.holds == 1 and arm.holds == 1
    assert result.duration_s == pytest.approx(1.2, abs=0.01)
    assert src.futures[0].cancelled()  # the request is given up


def test_a_hung_policy_in_a_blocking_run_ends_on_the_wall_clock_budget(caplog: pytest.LogCaptureFixture) -> None:
    """Blocking: the robot clock stands still while the policy runs, so the watchdog (robot time) cannot see a
    hung policy; the wall-clock `inference_timeout_s` ends it, logged at WARNING."""
    arm = FakeArm()
    with caplog.at_level(logging.WARNING):
        result = run(arm, NeverSource(), duration=5.0, safety=SafetyConfig(hold_after_s=0.05, stop_after_s=0.1),
                     blocking=True, inference_timeout_s=0.2)
    assert result.stop_reason is StopReason.INFERENCE and arm.stopped is StopReason.INFERENCE
    assert "inference_timeout_s 0.2 s" in result.detail and "inference failed" in caplog.text
    assert result.duration_s == pytest.approx(0.0, abs=1e-9)  # no robot time passed


def test_a_slow_policy_in_a_blocking_run_is_not_stale() -> None:
    """A prediction that takes longer (wall clock) than the watchdog's stop timeout is fine when the robot clock
    stops meanwhile: no robot time passes while it runs."""
    class Slow(LinePolicy):
        def predict(self, obs: RawObservation) -> np.ndarray:
            time.sleep(0.15)
            return super().predict(obs)

    arm = FakeArm()
    src = InProcessSource(Slow())
    try:
        result = run(arm, src, duration=0.6, safety=SafetyConfig(hold_after_s=0.05, stop_after_s=0.1),
                     blocking=True)
    finally:
        src.close()
    assert result.stop_reason is StopReason.DONE, result.detail
    assert result.holds == 0 and result.latency["max"] == pytest.approx(0.0, abs=1e-9)


def test_a_gripper_that_streams_the_widths_is_not_commanded(source: InProcessSource) -> None:
    """The simulated gripper follows the trajectory's widths at 200 Hz itself (`follows_trajectory`): a 10 Hz
    `command` from the loop would replace that streaming with steps."""
    class Streaming(FakeGripper):
        follows_trajectory = True

    arm = FakeArm()
    plain, streaming = FakeGripper(), Streaming()
    for g in (plain, streaming):
        run_episode(arm, g, FakeSensors(arm), source, ChunkExecutor(ExecutorConfig()), SafetyConfig(),
                    config=DeployConfig(duration_s=0.5, blocking=True))
        arm = FakeArm()
    assert len(plain.commands) >= 5 and streaming.commands == []


def test_a_stale_sensor_stream_holds_then_stops_the_arm(source: InProcessSource) -> None:
    class Freezing(FakeSensors):
        """Live-sensor-like streams: the tactile stream stops delivering at t = 0.5 s."""

        def ages(self) -> dict[str, float]:
            t = self.arm.now()
            return {"wrist": 0.0, "tactile": max(t - 0.5, 0.0)}

    arm = FakeArm()
    result = run_episode(arm, FakeGripper(), Freezing(arm), source, ChunkExecutor(ExecutorConfig()),
                         SafetyConfig(sensor_hold_after_s=0.3, sensor_stop_after_s=1.0),
                         config=DeployConfig(duration_s=5.0, blocking=True))
    assert result.stop_reason is StopReason.STALE_SENSOR and arm.stopped is StopReason.STALE_SENSOR
    assert "tactile stream delivered nothing" in result.detail
    assert result.duration_s == pytest.approx(1.5, abs=0.01)
    assert arm.holds == 1
    held = [c[0, 3] for t, c in arm.commands if t > 0.9]
    assert max(held) - min(held) < 1e-9  # held still from the hold on


def test_the_watchdog_holds_then_stops_a_sim_arm(scene: Scene) -> None:
    """On the MuJoCo FR3: no chunk → hold, then STALE_CHUNK, and the arm stands still afterwards."""
    from polyumi.host.sim.robot import SimArm

    scene.reset()
    arm = SimArm(scene)
    result = run_episode(arm, arm.gripper, FakeSensors(arm), NeverSource(), ChunkExecutor(ExecutorConfig()),
                         SafetyConfig(hold_after_s=0.3, stop_after_s=0.8), config=DeployConfig(duration_s=3.0))
    assert result.stop_reason is StopReason.STALE_CHUNK and result.holds == 1
    assert result.duration_s == pytest.approx(0.8, abs=0.01)
    before = arm.state().tcp_pose
    arm.wait_until(arm.now() + 0.2)
    after = arm.state()
    assert float(np.linalg.norm(after.tcp_twist[:3])) < 1e-3
    assert float(np.linalg.norm(after.tcp_pose[:3, 3] - before[:3, 3])) < 1e-4


def test_a_late_chunk_after_a_hold_resumes_from_the_held_pose() -> None:
    class SlowFirst:
        def __init__(self) -> None:
            self.inner = LinePolicy(speed=0.03)
            self.n = 0

        def submit(self, obs: RawObservation) -> Future[np.ndarray]:
            f: Future[np.ndarray] = Future()
            self.n += 1
            f.set_result(self.inner.predict(obs))
            return f

        def reset(self, seed: int | None = None) -> None:
            pass

    arm = FakeArm()
    # latency 0.7 s > hold_after 0.5 s: every chunk comes after a hold, and is still applied
    result = run(arm, SlowFirst(), duration=3.0, safety=SafetyConfig(hold_after_s=0.5, stop_after_s=2.0),
                 latency_s=0.7)
    assert result.stop_reason is StopReason.DONE
    assert result.holds >= 2
    # resuming from the held pose: the arm catches up with the late chunk at the speed limit, never faster
    assert max_step(arm) <= 0.25 * arm.dt * 1.001
    assert arm.cmd[0, 3] - START[0, 3] > 0.03


def test_a_workspace_violation_is_blocked() -> None:
    """A policy whose targets lie 15 cm above the box: stopped before the arm gets there."""
    arm = FakeArm()
    src = InProcessSource(LinePolicy(offset=np.array([0.0, 0.0, 0.6])))
    try:
        result = run(arm, src, duration=2.0, blocking=True)
    finally:
        src.close()
    assert result.stop_reason is StopReason.WORKSPACE
    assert "outside the workspace box" in result.detail
    assert arm.stopped is StopReason.WORKSPACE
    assert max((c[2, 3] for _, c in arm.commands), default=arm.cmd[2, 3]) <= START[2, 3] + 1e-9  # never commanded


def test_targets_slightly_outside_are_clipped_onto_the_box() -> None:
    safety = SafetyConfig(workspace_max=np.array([0.80, 0.45, 0.31]))
    arm = FakeArm()
    src = InProcessSource(LinePolicy(offset=np.array([0.0, 0.0, 0.015])))
    try:
        result = run(arm, src, duration=1.0, safety=safety, blocking=True)
    finally:
        src.close()
    assert result.stop_reason is StopReason.DONE
    assert result.clipped > 0
    assert max(c[2, 3] for _, c in arm.commands) <= 0.31 + 1e-9


def test_an_external_force_stops_the_arm(source: InProcessSource) -> None:
    arm = FakeArm()
    arm.wrench[:3] = [0.0, 0.0, 80.0]
    result = run(arm, source, duration=1.0, blocking=True)
    assert result.stop_reason is StopReason.EXTERNAL_FORCE
    assert "80.0 N above 60.0 N" in result.detail
    assert result.duration_s == pytest.approx(0.02, abs=0.005)  # the force window


def test_ctrl_c_inside_the_loop_stops_the_arm_cleanly(source: InProcessSource) -> None:
    arm = FakeArm(interrupt_at=0.55)
    result = run(arm, source, duration=3.0, blocking=True)
    assert result.stop_reason is StopReason.INTERRUPTED
    assert arm.stopped is StopReason.INTERRUPTED
    assert result.duration_s == pytest.approx(0.55, abs=0.01)


def test_ctrl_c_in_the_status_callback_stops_the_arm(source: InProcessSource) -> None:
    seen: list[LoopStatus] = []

    def status(s: LoopStatus) -> None:
        seen.append(s)
        if s.steps == 4:
            raise KeyboardInterrupt

    arm = FakeArm()
    result = run(arm, source, duration=3.0, on_status=status, blocking=True)
    assert result.stop_reason is StopReason.INTERRUPTED and arm.stopped is StopReason.INTERRUPTED
    assert [s.steps for s in seen] == [1, 2, 3, 4]
    assert seen[-1].t == pytest.approx(0.3, abs=1e-6) and seen[-1].chunks >= 1


def test_an_inference_error_stops_the_arm() -> None:
    class Broken:
        def predict(self, obs: RawObservation) -> np.ndarray:
            raise RuntimeError("CUDA out of memory")

        def reset(self, seed: int | None = None) -> None:
            pass

    arm = FakeArm()
    src = InProcessSource(Broken())
    try:
        result = run(arm, src, duration=1.0, blocking=True)  # deterministic: the error is seen at once
    finally:
        src.close()
    assert result.stop_reason is StopReason.INFERENCE
    assert "CUDA out of memory" in result.detail
    assert arm.stopped is StopReason.INFERENCE


def test_the_observation_has_the_training_history_and_audio_window() -> None:
    seen: list[RawObservation] = []

    class Spy(LinePolicy):
        def predict(self, obs: RawObservation) -> np.ndarray:
            seen.append(obs)
            return super().predict(obs)

    arm = FakeArm()
    src = InProcessSource(Spy())
    try:
        run(arm, src, duration=1.0, blocking=True)
    finally:
        src.close()
    assert len(seen) >= 3
    first, later = seen[0], seen[-1]
    assert len(first.poses) == 2 and np.array_equal(first.poses[0], first.poses[1])  # padded at the start
    assert first.audio.shape == (8000,) and not first.audio.any()  # zero-padded, nothing before t = 0
    assert later.poses[1][0, 3] - later.poses[0][0, 3] == pytest.approx(0.01, abs=2e-3)  # 0.1 s apart at 0.1 m/s
    assert later.audio.shape == (8000,) and later.audio[-1600:].any()
    assert np.array_equal(later.start_pose, START)


def test_the_rollout_is_recorded_in_the_episode_store(tmp_path: Path, source: InProcessSource) -> None:
    from polyumi.learning.store import EpisodeStore, EpisodeStoreWriter

    store = tmp_path / "rollouts.zarr"
    with EpisodeStoreWriter(store) as writer:
        rec = RolloutRecorder(writer, "line", provenance={"robot": "fake", "policy": "scripted", "seed": 3})
        result = run(FakeArm(), source, duration=1.5, recorder=rec, blocking=True)
    assert result.episode_id == "ep000000"
    st = EpisodeStore(store)
    assert st.verify() == []
    ep = st.episode(0)
    assert ep.meta.task == "line" and ep.meta.success is None
    assert ep.meta.provenance["policy"] == "scripted" and ep.meta.provenance["software"].startswith("polyumi")
    assert ep.meta.quality["stop_reason"] == "done"
    assert len(ep.wrist.t) == result.steps == 16
    assert ep.wrist.frames[0].shape == (12, 16, 3) and ep.tactile.frames[0].shape == (9, 16, 3)
    assert ep.pose_t[0] == 0.0 and ep.pose_t[-1] == pytest.approx(1.5, abs=0.011)
    assert np.median(np.diff(ep.pose_t)) == pytest.approx(0.01, abs=1e-3)  # 100 Hz
    assert ep.pose[-1][0, 3] - ep.pose[0][0, 3] == pytest.approx(0.14, abs=0.02)
    assert ep.audio.window(1.5, 0.5).any()
    assert len(ep.gripper_t) == 16
    # ... and what it was told: every chunk's trajectory as sent, beside what it did
    cmd = ep.commands
    assert cmd is not None and len(cmd.chunk_t) == result.chunks == 5  # 3 actions of each run: one per 0.3 s
    assert np.all(cmd.obs_t <= cmd.chunk_t) and np.all(np.diff(cmd.chunk_t) > 0)
    firsts = np.searchsorted(cmd.chunk, np.arange(len(cmd.chunk_t)))
    assert np.allclose(cmd.t[firsts], cmd.chunk_t)  # each trajectory starts where it was sent
    assert np.all(np.isfinite(cmd.width))  # the loop always commands the fingers
    last = cmd.chunk == cmd.chunk[-1]  # the plan in force at the end: where the arm was sent, and went
    target = cmd.matrix[last][np.searchsorted(cmd.t[last], ep.pose_t[-1]).clip(0, last.sum() - 1)]
    assert np.linalg.norm(target[:3, 3] - ep.pose[-1][:3, 3]) < 0.02


def test_commands_the_store_refuses_leave_the_rest_of_the_rollout(tmp_path: Path, source: InProcessSource,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    from polyumi.learning.store import EpisodeStore, EpisodeStoreWriter

    class Skewed(RolloutRecorder):  # commands that are not rigid transforms: the schema refuses them
        def add_command(self, trajectory: Trajectory, obs_time: float, sent: float) -> None:
            super().add_command(Trajectory(times=trajectory.times, poses=np.asarray(trajectory.poses) * 1.5,
                                           widths=trajectory.widths), obs_time, sent)

    with EpisodeStoreWriter(tmp_path / "rollouts.zarr") as writer:
        result = run(FakeArm(), source, duration=1.0, recorder=Skewed(writer, "line"), blocking=True)
    ep = EpisodeStore(tmp_path / "rollouts.zarr").episode(0)
    assert result.episode_id == ep.id and ep.commands is None and len(ep.wrist.t) == result.steps
    assert any("commanded trajectories are not recorded" in r.message for r in caplog.records)


def test_config_is_validated() -> None:
    from polyumi.host.errors import DeployError

    with pytest.raises(DeployError, match="duration_s"):
        DeployConfig(duration_s=-1)
    with pytest.raises(DeployError, match="expected a task or"):
        run_episode(FakeArm(), FakeGripper(), FakeSensors(FakeArm()), NeverSource(), ChunkExecutor(),
                    SafetyConfig())


def test_sim_arm_with_a_server_delayed_150ms_tracks_without_jumps(scene: Scene) -> None:
    """The MuJoCo FR3 driven through the TCP inference server that sleeps 150 ms before each prediction, with
    the robot clock stopped while it waits (blocking) and 150 ms injected on the robot clock: deterministic
    whatever the machine's load. The chunks come 150 ms late, and the TCP still moves smoothly along the line."""
    pytest.importorskip("mujoco")
    from polyumi.host.deploy.client import InferenceClient
    from polyumi.host.deploy.server import InferenceServer
    from polyumi.host.sim.robot import SimArm

    scene.reset()
    arm = SimArm(scene)
    start = arm.state().tcp_pose
    samples: list[tuple[float, float, float]] = []  # (t, speed, lateral) every control tick

    def spy(state: ArmState) -> StopReason | None:
        samples.append((state.t, float(np.linalg.norm(state.tcp_twist[:3])),
                        float(abs(state.tcp_pose[1, 3] - start[1, 3]))))
        return None

    with InferenceServer(LinePolicy(speed=0.08), port=0, delay_s=0.15) as server:
        client = InferenceClient(server.url, timeout_s=2.0)
        original = arm.wait_until

        def wait_until(t: float, *, monitor: StateMonitor | None = None,
                       until: Callable[[], bool] | None = None) -> None:
            def both(s: ArmState) -> StopReason | None:
                spy(s)
                return monitor(s) if monitor is not None else None
            original(t, monitor=both, until=until)

        arm.wait_until = wait_until  # type: ignore[method-assign]
        try:
            result = run_episode(arm, arm.gripper, FakeSensors(arm), client, ChunkExecutor(ExecutorConfig()),
                                 SafetyConfig(), config=DeployConfig(duration_s=2.0, blocking=True, latency_s=0.15))
            timing = client.timing_stats()
        finally:
            client.close()
    assert result.stop_reason is StopReason.DONE, result.detail
    assert result.latency["median"] == pytest.approx(0.15, abs=0.01)  # on the robot clock: exactly the injection
    assert result.latency["max"] == pytest.approx(0.15, abs=0.01)
    assert (timing["rtt_p50_ms"] or 0.0) >= 150.0  # the server really slept (wall clock)
    moved = arm.state().tcp_pose[0, 3] - start[0, 3]
    assert 0.10 < moved < 0.17  # 0.08 m/s for 2 s, less the late start
    t, v, lat = (np.array(x) for x in zip(*samples, strict=True))
    assert v.max() < 0.25 * 1.1  # the late first chunk: a catch-up from rest, within the interpolator's limit
    assert v[t > 0.6].max() < 0.08 * 1.5  # then no jump at the chunk switches
    assert lat.max() < 0.01


def test_deadlines_inside_a_control_tick_do_not_stall_the_loop(source: InProcessSource) -> None:
    """A coarse control period (10 ms) and an injected latency off its grid (123 ms): the arm counts a time
    within half a tick as reached; the loop must take that as reached too, not wait for it forever."""
    arm = FakeArm(dt=0.01)
    result = run(arm, source, duration=1.0, latency_s=0.123, blocking=True,
                 safety=SafetyConfig(hold_after_s=0.1005, stop_after_s=0.5005))
    assert result.stop_reason is StopReason.DONE, result.detail
    assert result.steps == 11 and result.holds >= 1


def test_an_unexpected_error_stops_the_arm_and_propagates(source: InProcessSource) -> None:
    def broken(s: LoopStatus) -> None:
        if s.steps == 2:
            raise ValueError("a bug in a status callback")

    arm = FakeArm()
    with pytest.raises(ValueError, match="a bug"):
        run(arm, source, duration=1.0, on_status=broken, blocking=True)
    assert arm.stopped is StopReason.ROBOT_ERROR


def test_a_request_that_ends_without_a_chunk_is_logged_at_warning(caplog: pytest.LogCaptureFixture) -> None:
    class Cancelled(NeverSource):
        def submit(self, obs: RawObservation) -> Future[np.ndarray]:
            f = super().submit(obs)
            f.cancel()
            return f

    arm = FakeArm()
    with caplog.at_level(logging.WARNING):
        result = run(arm, Cancelled(), duration=1.0)
    assert result.stop_reason is StopReason.INFERENCE and "without a chunk" in result.detail
    assert any(r.levelno == logging.WARNING and "without a chunk" in r.getMessage() for r in caplog.records)


def test_a_transient_inference_failure_skips_one_chunk_and_the_episode_goes_on() -> None:
    """A request that timed out (TransientInferenceError: the client reconnects) is not the end: the loop keeps
    the current plan, asks again, and the episode runs to its end."""

    class Flaky:
        def __init__(self) -> None:
            self.inner = InProcessSource(LinePolicy())
            self.calls = 0

        def submit(self, obs: RawObservation) -> Future[np.ndarray]:
            self.calls += 1
            if self.calls == 3:
                f: Future[np.ndarray] = Future()
                f.set_exception(TransientInferenceError("no reply within 2 s"))
                return f
            return self.inner.submit(obs)

        def reset(self, seed: int | None = None) -> None:
            self.inner.reset(seed)

    arm = FakeArm()
    src = Flaky()
    try:
        result = run(arm, src, duration=2.0, blocking=True)
    finally:
        src.inner.close()
    assert result.stop_reason is StopReason.DONE
    assert result.extra["transient_inference_failures"] == 1
    assert src.calls >= 6  # it asked again after the failure
    assert max_step(arm) < 0.1 * arm.dt * 1.5  # no jump from the skipped chunk


def test_a_trip_raised_by_set_trajectory_is_a_result_not_a_crash(source: InProcessSource) -> None:
    """FrankyArm's feeder thread monitors between the loop's waits, and its trip surfaces from the next
    set_trajectory / hold as SafetyStop: the episode ends with that reason and the arm stopped."""

    class TrippingArm(FakeArm):
        calls = 0

        def set_trajectory(self, trajectory: Trajectory) -> None:
            self.calls += 1
            if self.calls == 4:
                self.stop(StopReason.EXTERNAL_FORCE)
                raise SafetyStop(StopReason.EXTERNAL_FORCE.value, "external force 71 N for 20 ms")
            super().set_trajectory(trajectory)

    arm = TrippingArm()
    result = run(arm, source, duration=2.0, blocking=True)
    assert result.stop_reason is StopReason.EXTERNAL_FORCE
    assert "71 N" in result.detail
    assert arm.stopped is StopReason.EXTERNAL_FORCE
