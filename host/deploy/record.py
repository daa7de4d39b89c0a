"""Every rollout into the episode store: what the robot saw and did, in the demonstrations' format.

A `RolloutRecorder` collects one episode in memory while `run_episode` runs (the loop feeds it): the wrist and
tactile frames and the contact audio of every 10 Hz tick, the measured TCP pose at `pose_rate_hz` (from the
state monitor, i.e. every control tick, decimated), the measured finger width per tick, and every chunk's
trajectory as it was sent to the arm (the store's optional `commands`: what it was told). At the end it writes
one episode through `polyumi.learning.store.EpisodeStoreWriter` (docs/episode-store.md): times on the episode's
timeline (t = 0 at the policy's first observation), poses in the robot's base frame, `meta.task` the task's
name, `meta.success` true only for a full success, the loop's figures (stop reason, latency, metrics) in
`meta.quality` and where the rollout came from (robot, policy, checkpoint or server, seed, software) in
`meta.provenance`. So rollouts can be replayed, scored and trained on like demonstrations.

Usage (the command does this):
    with EpisodeStoreWriter(out / "rollouts.zarr") as writer:
        rec = RolloutRecorder(writer, "wipe", provenance={"robot": "sim", "policy": "scripted", "seed": 0})
        result = run_episode(..., recorder=rec)       # result.episode_id: the episode written
"""

from __future__ import annotations

import logging
import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from polyumi.host.deploy.types import ArmState, SensorFrame, Trajectory
from polyumi.host.errors import DeployError
from polyumi.learning.data.features import AUDIO_RATE

if TYPE_CHECKING:
    from polyumi.host.deploy.loop import EpisodeResult
    from polyumi.learning.store import CommandStream, EpisodeData, EpisodeStoreWriter

logger = logging.getLogger(__name__)

__all__ = ["RolloutRecorder", "software_version"]


def software_version() -> str:
    """`polyumi <version>` (as the store's own `created_by`)."""
    from polyumi import __version__

    return f"polyumi {__version__}"


class RolloutRecorder:
    """One rollout, collected in memory and written as one episode by `finish` (see the module docstring).

    `writer` None keeps the episode in memory only (`episode(result)` builds it; the tests use that).
    """

    def __init__(self, writer: EpisodeStoreWriter | None, task: str, *, provenance: dict[str, Any] | None = None,
                 scene: str | None = None, pose_rate_hz: float = 100.0) -> None:
        if not task:
            raise DeployError("RolloutRecorder: expected a task name, got an empty string")
        if not (math.isfinite(pose_rate_hz) and pose_rate_hz > 0):
            raise DeployError(f"RolloutRecorder.pose_rate_hz: expected > 0, got {pose_rate_hz}")
        self.writer = writer
        self.task = task
        self.scene = scene
        self.provenance = {"source": "rollout", "software": software_version(), **(provenance or {})}
        self.pose_period = 1.0 / pose_rate_hz
        self.t0: float | None = None
        self._pose_t: list[float] = []
        self._poses: list[np.ndarray] = []
        # the real arm's monitor (and so add_state) runs in its feeder thread, while the loop builds the episode
        self._pose_lock = threading.Lock()
        self._frame_t: list[float] = []
        self._wrist: list[np.ndarray] = []
        self._tactile: list[np.ndarray] = []
        self._width_t: list[float] = []
        self._widths: list[float] = []
        self._audio: list[np.ndarray] = []
        self._audio_t0: float | None = None
        self._chunk_t: list[float] = []
        self._obs_t: list[float] = []
        self._commands: list[Trajectory] = []

    def start(self, t0: float) -> None:
        """The episode starts at robot time `t0` (t = 0 of the recording); earlier samples are ignored."""
        self.t0 = float(t0)

    def add_state(self, state: ArmState) -> None:
        """A state sample (every control tick); kept every `pose_period`."""
        if self.t0 is None:
            return
        t = float(state.t) - self.t0
        # a backend's state may be one control tick older than its clock (SimArm: the tick's start)
        if t < -self.pose_period or (self._pose_t and t - self._pose_t[-1] < self.pose_period - 1e-9):
            return
        pose = np.array(state.tcp_pose, dtype=np.float64)
        with self._pose_lock:
            self._pose_t.append(t)
            self._poses.append(pose)

    def add_frame(self, frame: SensorFrame, width: float, *, audio: bool = True) -> None:
        """One tick's sensor frame and finger width; `audio=False` drops the frame's audio (before t = 0)."""
        if self.t0 is None:
            return
        t = float(frame.t) - self.t0
        if self._frame_t and t <= self._frame_t[-1]:
            logger.debug("recorder: a frame at %.4f s is not after the previous one; dropped", t)
            return
        self._frame_t.append(t)
        self._wrist.append(np.array(frame.wrist, dtype=np.uint8))
        self._tactile.append(np.array(frame.tactile, dtype=np.uint8))
        self._width_t.append(t)
        self._widths.append(float(width))
        if self._audio_t0 is None:
            # the samples after this read start now; this read's own (earlier) samples are kept only if asked
            a = np.asarray(frame.audio, dtype=np.float32).ravel()
            if audio and a.size:
                self._audio.append(np.clip(a, -1.0, 1.0))
                self._audio_t0 = t - a.size / AUDIO_RATE
            else:
                self._audio_t0 = t
        elif audio:
            self._audio.append(np.clip(np.asarray(frame.audio, dtype=np.float32).ravel(), -1.0, 1.0))

    def add_command(self, trajectory: Trajectory, obs_time: float, sent: float) -> None:
        """A chunk's trajectory as the loop sent it to the arm at robot time `sent`, predicted from the
        observation at `obs_time` (the store's `commands`: what the robot was told, beside what it did)."""
        if self.t0 is None or len(trajectory.times) == 0:
            return
        t = float(sent) - self.t0
        if self._chunk_t and t <= self._chunk_t[-1]:
            logger.debug("recorder: a chunk sent at %.4f s is not after the previous one; dropped", t)
            return
        self._chunk_t.append(t)
        self._obs_t.append(min(float(obs_time) - self.t0, t))
        self._commands.append(Trajectory(times=np.array(trajectory.times, dtype=np.float64) - self.t0,
                                         poses=np.array(trajectory.poses, dtype=np.float64),
                                         widths=np.array(trajectory.widths, dtype=np.float32)))

    @property
    def frames(self) -> int:
        return len(self._frame_t)

    def episode(self, result: EpisodeResult) -> EpisodeData:
        """The collected rollout as EpisodeData (validated by the store's schema)."""
        from polyumi.learning.store import (
            AudioStream,
            EpisodeData,
            EpisodeMeta,
            GripperStream,
            ImageStream,
            PoseStream,
        )

        if not self._frame_t or not self._pose_t:
            raise DeployError("RolloutRecorder: nothing recorded (the episode never started)")
        success_label = result.metrics.get("success")
        success = None if success_label is None else success_label == "full"
        quality = {k: v for k, v in result.as_dict().items() if k != "episode_id"}
        pcm = np.concatenate(self._audio) if self._audio else np.zeros(0, dtype=np.float32)
        commands = self._command_stream()
        return EpisodeData(
            wrist=ImageStream(np.stack(self._wrist), np.asarray(self._frame_t)),
            tactile=ImageStream(np.stack(self._tactile), np.asarray(self._frame_t)),
            audio=AudioStream(pcm, t0=float(self._audio_t0 or 0.0)),
            pose=PoseStream(*self._pose_snapshot()),
            gripper=GripperStream(np.asarray(self._width_t), np.asarray(self._widths)),
            meta=EpisodeMeta(task=self.task, scene=self.scene, success=success, quality=_jsonable(quality),
                             provenance=_jsonable(self.provenance)),
            commands=commands,
        )

    def _command_stream(self) -> CommandStream | None:
        """The recorded chunks as a CommandStream, or None (none recorded, or refused by the schema: then the
        rollout is kept without them, with a warning, rather than lost)."""
        from polyumi.learning.errors import StoreError
        from polyumi.learning.store import CommandStream

        if not self._commands:
            return None
        k = [len(c.times) for c in self._commands]
        widths = [c.widths if len(c.widths) == n else np.full(n, np.nan, np.float32)
                  for c, n in zip(self._commands, k, strict=True)]
        try:
            return CommandStream(chunk_t=np.asarray(self._chunk_t), obs_t=np.asarray(self._obs_t),
                                 chunk=np.repeat(np.arange(len(k)), k),
                                 t=np.concatenate([c.times for c in self._commands]),
                                 matrix=np.concatenate([c.poses for c in self._commands]),
                                 width=np.concatenate(widths))
        except StoreError as exc:
            logger.warning("recorder: the commanded trajectories are not recorded (%s); the rest of the rollout is",
                           exc)
            return None

    def _pose_snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        with self._pose_lock:
            return np.asarray(self._pose_t, dtype=np.float64), np.stack(self._poses)

    def finish(self, result: EpisodeResult) -> str | None:
        """Write the episode (when there is a writer and anything was recorded); its id, or None."""
        if not self._frame_t or not self._pose_t:
            logger.warning("recorder: nothing to write (the episode stopped before t = 0: %s)", result.detail)
            return None
        data = self.episode(result)
        if self.writer is None:
            return None
        eid = self.writer.add(data)
        logger.info("recorded the rollout as %s (%d frames, %.1f s) in %s", eid, len(self._frame_t),
                    data.duration_s, self.writer.path)
        return eid


def _jsonable(value: Any) -> Any:
    """Numpy scalars and arrays, tuples and enums as plain JSON values (the store's attrs are JSON)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)
