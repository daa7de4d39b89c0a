"""Helpers shared by the tests (on sys.path through conftest.py)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from polyumi.daemon.recorder import Recorder


def until(check: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    """Poll `check` until it is true or `timeout` seconds pass; the last answer."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(interval)
    return check()


def sim_recorder(data_dir: Path, frames: list[bytes], camera_buffers: int | None = None) -> Recorder:
    """A recorder without MCU or GoPro, on the in-process camera (cycling `frames`) and microphone;
    `camera_buffers` sets how many late frames the simulated sensor holds before it drops one."""
    from polyumi.daemon.config import DaemonConfig, with_overrides
    from polyumi.daemon.devices.audio import AudioConfig
    from polyumi.daemon.devices.camera import CameraConfig
    from polyumi.daemon.recorder import Recorder
    from polyumi.daemon.sim.audio import SimAudioSource
    from polyumi.daemon.sim.camera import BUFFERS, SimTactileCamera

    config = with_overrides(DaemonConfig(), storage={"data_dir": data_dir, "min_free_mb": 1, "stop_free_mb": 0},
                            gopro={"enabled": False})
    return Recorder(config, None, SimTactileCamera(CameraConfig(warmup_s=0.2), frames=frames,
                                                     buffers=BUFFERS if camera_buffers is None else camera_buffers),
                    SimAudioSource(AudioConfig()))
