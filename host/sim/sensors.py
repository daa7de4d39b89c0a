"""The twin's `types.Sensors`: the wrist and tactile images rendered from the current state, the contact audio
synthesized since the last read. The robot loop reads it at 10 Hz, so the two renders are the cost per
observation (~20-40 ms each on software EGL at the default sizes); the renderers are made once and reused."""

from __future__ import annotations

import logging
from types import TracebackType

from polyumi.host.deploy.types import SensorFrame
from polyumi.host.sim.audio import ContactAudio
from polyumi.host.sim.render import CameraRenderer, TactileRenderer
from polyumi.host.sim.scene import Scene, SceneConfig

__all__ = ["SimSensors"]

logger = logging.getLogger(__name__)


class SimSensors:
    """Wrist (GoPro) and tactile cameras plus the contact microphone of the simulated gripper.

    `audio` must be fed by the simulation: pass `audio.on_step` to the arm's per-step hooks
    (`SimArm(scene, on_step=[audio.on_step, ...])`)."""

    def __init__(self, scene: Scene, audio: ContactAudio, config: SceneConfig | None = None) -> None:
        config = scene.config if config is None else config
        self.scene = scene
        self.audio = audio
        self.wrist = CameraRenderer(scene, scene.wrist_camera_id, *config.wrist_size)
        try:
            self.tactile = TactileRenderer(scene, *config.tactile_size)
        except BaseException:
            self.wrist.close()
            raise
        logger.debug("sim sensors: wrist %s, tactile %s, audio %d Hz", config.wrist_size, config.tactile_size,
                     audio.sample_rate)

    def read(self) -> SensorFrame:
        """Both images of the current state and the audio since the previous read."""
        return SensorFrame(t=self.scene.time, wrist=self.wrist.render(), tactile=self.tactile.render(),
                           audio=self.audio.read())

    def close(self) -> None:
        """Release both GL contexts; idempotent."""
        self.wrist.close()
        self.tactile.close()

    def __enter__(self) -> SimSensors:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
