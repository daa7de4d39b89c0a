"""Recorder states without the full simulator: no MCU (degraded), a failed device (error)."""

from __future__ import annotations

from pathlib import Path

from support import until as _until

from polyumi.daemon.config import DaemonConfig, with_overrides
from polyumi.daemon.devices.audio import AudioConfig
from polyumi.daemon.devices.camera import CameraConfig
from polyumi.daemon.errors import AudioError, McuError
from polyumi.daemon.recorder import DEGRADED, ERROR, READY, Recorder
from polyumi.daemon.sim.audio import SimAudioSource
from polyumi.daemon.sim.camera import SimTactileCamera


class FailingAudio(SimAudioSource):
    """A microphone whose capture dies after a while, as a pulled-out USB codec would."""

    error: AudioError | None = None


def _config(tmp_path: Path) -> DaemonConfig:
    # The GoPro has its own tests (test_gopro_link.py, integration/test_daemon_gopro.py).
    return with_overrides(DaemonConfig(), storage={"data_dir": tmp_path, "min_free_mb": 1, "stop_free_mb": 0},
                          gopro={"enabled": False})


def test_without_an_mcu_the_daemon_is_degraded_and_still_records(tmp_path: Path) -> None:
    config = _config(tmp_path)
    rec = Recorder(config, None, SimTactileCamera(CameraConfig(warmup_s=0.2), frames=[b"\xff\xd8\xff\xd9"]),
                   SimAudioSource(AudioConfig()))
    rec.start()
    try:
        assert _until(lambda: rec.state == DEGRADED, 2)
        assert any("MCU" in p for p in rec.status().problems)
        rec.start_recording()  # a degraded gripper can still record, from the API
        assert _until(lambda: rec.status().frames >= 5, 5)
        manifest = rec.stop_recording()
        assert manifest["counts"]["frames"] >= 5
    finally:
        rec.shutdown()


def test_a_dead_device_is_the_error_state(tmp_path: Path) -> None:
    audio = FailingAudio(AudioConfig())
    rec = Recorder(_config(tmp_path), None, SimTactileCamera(CameraConfig(), frames=[b"\xff\xd8\xff\xd9"]), audio)
    rec.start()
    try:
        assert _until(lambda: rec.state == DEGRADED, 2)
        assert rec.alive()
        audio.error = AudioError("capture from 'hw:1' failed: device gone")
        assert _until(lambda: rec.state == ERROR, 3), rec.status()
        assert "audio capture failed" in " ".join(rec.status().problems)
        audio.error = None
        assert _until(lambda: rec.state == DEGRADED, 3)  # only the missing MCU is left
    finally:
        rec.shutdown()


def test_the_mcu_appearing_later_makes_the_daemon_ready(tmp_path: Path) -> None:
    from polyumi.daemon.backends.serial_port import SerialTransport
    from polyumi.daemon.devices.mcu import McuLink
    from polyumi.firmware.tools.sim import SimulatedBoard

    with SimulatedBoard() as board:
        plugged_in = {"yes": False}

        def open_port() -> SerialTransport:
            if not plugged_in["yes"]:
                raise McuError("no serial port with USB id 2e8a:0005")
            return SerialTransport(board.port)

        mcu = McuLink(open_port, reconnect_backoff_s=(0.1, 0.2))
        mcu.start()
        rec = Recorder(_config(tmp_path), mcu, SimTactileCamera(CameraConfig(), frames=[b"\xff\xd8\xff\xd9"]),
                       SimAudioSource(AudioConfig()))
        rec.start()
        try:
            assert _until(lambda: rec.state == DEGRADED, 2)
            plugged_in["yes"] = True
            assert _until(lambda: rec.state == READY, 5), rec.status()
            assert _until(lambda: board.status_led() == "ready", 3)
        finally:
            rec.shutdown()
            mcu.disconnect()
