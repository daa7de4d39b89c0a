"""`LiveSensors` against the real gripper daemon (simulated devices, a real uvicorn server, a token) and a wrist
view from a video file or a fake capture; the daemon's `GET /api/audio/live`."""

from __future__ import annotations

import logging
import socket
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import sim_recorder, until

from polyumi.daemon.config import WebSettings
from polyumi.daemon.devices.audio import AudioChunk
from polyumi.daemon.recorder import Recorder
from polyumi.daemon.web.app import ApiServer, create_app
from polyumi.daemon.web.streams import AudioClient
from polyumi.host.deploy.live import AUDIO_RATE, AudioStream, LiveSensors, TactileStream, WristCamera, parse_source
from polyumi.host.deploy.types import Sensors
from polyumi.host.errors import DeployError

cv2 = pytest.importorskip("cv2")

TOKEN = "t0ken-for-the-live-tests-0123456789"
TACTILE_HW = (162, 288)


def _jpegs() -> list[bytes]:
    """Distinct real JPEGs (the preview sends a frame only when it is new): a bar moving across a grey pad."""
    out = []
    for i in range(8):
        img = np.full((*TACTILE_HW, 3), 90, np.uint8)
        img[:, 30 * i:30 * i + 20] = (0, 0, 255)  # red in BGR
        ok, buf = cv2.imencode(".jpg", img)
        assert ok
        out.append(buf.tobytes())
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _server(recorder: Recorder, port: int) -> ApiServer:
    # the default preview_fps (2, for the phone): the deploy client asks for its own 10 fps
    app = create_app(recorder, token=TOKEN, settings=WebSettings(), sim=True)
    server = ApiServer(app, "127.0.0.1", port)
    server.start()
    return server


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Recorder, int]]:
    """The daemon's recorder on the simulated camera and microphone, started once for the module."""
    rec = sim_recorder(tmp_path_factory.mktemp("daemon"), _jpegs())
    rec.start()
    assert until(lambda: rec.latest_jpeg is not None, 5)
    try:
        yield rec, _free_port()
    finally:
        rec.shutdown()


@pytest.fixture(scope="module")
def wrist_video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short wrist 'recording': 20 frames, 64×48, pure blue in BGR (so RGB must come out as blue in channel 2)."""
    path = tmp_path_factory.mktemp("wrist") / "wrist.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 20.0, (64, 48))
    assert writer.isOpened()
    for i in range(20):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[..., 0] = 200  # blue (BGR)
        frame[i:i + 4, :, 1] = 120
        writer.write(frame)
    writer.release()
    return path


def test_live_sensors_read_the_daemon_and_the_wrist_camera(daemon: tuple[Recorder, int], wrist_video: Path,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    rec, port = daemon
    server = _server(rec, port)
    url = f"http://127.0.0.1:{port}"
    try:
        # stale_s 2 s: a loaded machine may hold a stream's thread back for a while (staleness has its own test)
        with LiveSensors.open(str(wrist_video), url, TOKEN, ready_timeout_s=5, stale_s=2.0) as sensors:
            assert isinstance(sensors, Sensors)
            sensors.read()  # drain what came while connecting
            t0 = time.monotonic()
            samples, tactile_frames = 0, set()
            frame = sensors.read()
            for _ in range(10):  # the deploy loop's 10 Hz for 1 s
                time.sleep(0.1)
                frame = sensors.read()
                samples += len(frame.audio)
                tactile_frames.add(frame.tactile.tobytes()[:20000])
                assert frame.audio.dtype == np.float32 and np.all(np.abs(frame.audio) <= 1.0)
            elapsed = time.monotonic() - t0
            assert frame.wrist.shape == (48, 64, 3) and frame.wrist.dtype == np.uint8
            assert frame.wrist[..., 2].mean() > 150 and frame.wrist[..., 0].mean() < 50  # BGR → RGB
            assert frame.tactile.shape == (*TACTILE_HW, 3)
            red = frame.tactile[..., 0] > 200  # the red bar, in RGB order
            assert red.any() and int(frame.tactile[red][:, 2].max()) < 60
            assert len(tactile_frames) >= 4, len(tactile_frames)  # new tactile frames at ~10 fps
            # 16 kHz since the last read: less by what is still in flight (a 20 ms period, the 10 ms poll,
            # the daemon's thread held back on a loaded machine), more by what a late microphone caught up
            # just after the first read; a wrong rate (8 or 32 kHz) is off by 0.5 s or more
            assert AUDIO_RATE * (elapsed - 0.25) <= samples <= AUDIO_RATE * (elapsed + 0.25), (samples, elapsed)
            assert float(np.abs(frame.audio).max()) > 0  # the simulated contact microphone is not silent
            ages = sensors.ages()
            assert set(ages) == {"wrist", "tactile", "audio"} and max(ages.values()) < 2.0, ages
            assert sensors.stale() == []
            assert sensors.wrist.frames > 10  # the file is replayed at its own 20 fps, looping
        assert not any("stale" in r.message for r in caplog.records)
    finally:
        server.stop()
    assert until(lambda: len(rec._audio_listeners) == 0, 2)


def test_streams_reconnect_after_the_daemon_restarts(daemon: tuple[Recorder, int], wrist_video: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    rec, port = daemon
    server = _server(rec, port)
    url = f"http://127.0.0.1:{port}"
    caplog.set_level(logging.INFO, logger="polyumi.host.deploy.live")
    sensors = LiveSensors.open(str(wrist_video), url, TOKEN, ready_timeout_s=5)
    try:
        server.stop()
        assert until(lambda: set(sensors.stale()) == {"tactile", "audio"}, 3), sensors.ages()
        sensors.read()
        assert any("tactile stream stale" in r.message for r in caplog.records)
        assert any("audio stream stale" in r.message for r in caplog.records)
        server = _server(rec, port)  # the daemon is back on the same port
        assert until(lambda: sensors.stale() == [], 5), sensors.ages()
        assert sensors.tactile.connects >= 2 and sensors.audio.connects >= 2
        sensors.read()
        assert any("tactile stream back" in r.message for r in caplog.records)
        got = [0]  # audio flows again: 0.1 s of it arrives (on a loaded machine it may come late, not never)

        def _drained() -> bool:
            got[0] += len(sensors.read().audio)
            return got[0] >= 0.1 * AUDIO_RATE

        assert until(_drained, 5), got
    finally:
        sensors.close()
        server.stop()


def test_a_wrong_token_fails_fast_without_retrying(daemon: tuple[Recorder, int], wrist_video: Path) -> None:
    rec, port = daemon
    server = _server(rec, port)
    try:
        t0 = time.monotonic()
        with pytest.raises(DeployError, match="401"):
            LiveSensors.open(str(wrist_video), f"http://127.0.0.1:{port}", "wrong-token-0123456789",
                             ready_timeout_s=5)
        assert time.monotonic() - t0 < 2
        with pytest.raises(DeployError, match="token"):
            LiveSensors.open(str(wrist_video), f"http://127.0.0.1:{port}", "")
        with pytest.raises(DeployError, match="base URL"):
            TactileStream("ftp://gripper", TOKEN)
        # the endpoint itself: the token is required, the format is in the headers
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/audio/live")
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=5)
        assert err.value.code == 401
        err.value.close()
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/audio/live",
                                     headers={"Authorization": f"Bearer {TOKEN}"})
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.headers["X-Sample-Rate"] == "16000" and r.headers["X-Sample-Format"] == "s16le"
            assert r.headers["Content-Type"] == "application/octet-stream"
            data = r.read1(4096)
            assert data and len(data) % 2 == 0
    finally:
        server.stop()


def test_a_slow_audio_client_drops_periods_instead_of_blocking() -> None:
    client = AudioClient(channel=1, periods=3)
    for k in range(5):
        samples = np.stack([np.full(320, -k, np.int16), np.full(320, k, np.int16)], axis=1)
        client(AudioChunk(sequence=k, samples=samples, first_sample_ns=0, received_ns=0, overrun_before=False))
    assert client.dropped == 2
    data = np.frombuffer(client.drain(), "<i2")
    assert data.tolist() == [2] * 320 + [3] * 320 + [4] * 320  # the contact channel, the newest periods
    assert client.drain() == b""


class _FakeCapture:
    """A UVC camera that fails once after 3 frames (unplugged), then works again when reopened."""

    opened = 0

    def __init__(self, source: str | int) -> None:
        self.source = source
        type(self).opened += 1
        self.n = 0

    def isOpened(self) -> bool:  # noqa: N802
        return True

    def read(self) -> tuple[bool, Any]:
        self.n += 1
        time.sleep(0.01)
        if type(self).opened == 1 and self.n > 3:
            return False, None
        frame = np.zeros((24, 32, 3), np.uint8)
        frame[..., 0] = 255  # blue in BGR
        return True, frame

    def get(self, prop: int) -> float:
        return 30.0

    def set(self, prop: int, value: float) -> bool:
        return True

    def release(self) -> None:
        pass


def test_the_wrist_camera_keeps_the_newest_frame_and_reopens() -> None:
    assert parse_source("0") == 0 and parse_source("/dev/video2") == "/dev/video2"
    assert parse_source("rtsp://cam/x") == "rtsp://cam/x"
    cam = WristCamera("2", capture=_FakeCapture, size=(16, 12))
    cam.start()
    try:
        assert until(lambda: _FakeCapture.opened >= 2 and cam.frames > 6, 5)
        frame = cam.latest()
        assert frame is not None and frame.shape == (12, 16, 3)
        assert frame[..., 2].min() == 255 and frame[..., 0].max() == 0
        assert cam.connects >= 2 and until(lambda: cam.age() < 0.5, 5)  # frames keep coming after the reopen
    finally:
        cam.close()


def test_the_audio_ring_is_bounded_and_drains_in_order() -> None:
    stream = AudioStream("http://127.0.0.1:1", TOKEN, ring_s=0.01)  # 160 samples, never started
    stream._push(np.arange(100, dtype=np.float32))
    stream._push(np.arange(100, 200, dtype=np.float32))
    assert stream.dropped == 40
    assert stream.drain().tolist() == list(range(40, 200))
    stream._push(np.arange(500, dtype=np.float32))
    assert stream.drain().tolist() == list(range(340, 500)) and len(stream.drain()) == 0


def test_fr3_options_need_the_live_sensors_or_blind() -> None:
    from polyumi.host.deploy.cli import DeployOptions

    fr3: dict[str, Any] = {"task": "wipe", "robot": "fr3", "robot_ip": "10.0.0.2", "server": "tcp://h:1",
                           "duration_s": 5.0}
    with pytest.raises(DeployError, match=r"--gripper-token.*--blind"):
        DeployOptions(**fr3, wrist_camera="0", gripper="http://g:8080")
    with pytest.raises(DeployError, match=r"--blind runs without.*--wrist-camera"):
        DeployOptions(**fr3, blind=True, wrist_camera="0")
    with pytest.raises(DeployError, match="are for --robot fr3"):
        DeployOptions(task="wipe", policy="scripted", gripper="http://g:8080")
    DeployOptions(**fr3, wrist_camera="0", gripper="http://g:8080", gripper_token=TOKEN)


class _Still:
    """Holds the TCP where it is: a stand-in for a served checkpoint."""

    def predict(self, obs: Any) -> np.ndarray:
        from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON

        chunk = np.zeros((ACTION_HORIZON, ACTION_DIM), np.float32)
        chunk[:, [3, 7]] = 1.0  # rot6d of the identity
        return chunk

    def reset(self, seed: int | None = None) -> None:
        pass


def test_deploy_on_franky_sim_with_the_live_gripper(daemon: tuple[Recorder, int], wrist_video: Path,
                                                    tmp_path: Path) -> None:
    """`polyumi deploy --robot fr3` without --blind: FrankyArm on franky-sim, the policy behind the inference
    server, and the live sensors from the daemon and the wrist 'camera'; the rollout records what they saw."""
    pytest.importorskip("franky", reason="the FR3 backend needs franky-control")
    pytest.importorskip("franky_sim", reason="the franky-sim simulator is not installed")
    from polyumi.host.deploy.cli import DeployOptions, run_deploy
    from polyumi.host.deploy.server import InferenceServer
    from polyumi.learning.store import EpisodeStore

    from .franky_support import franky_sim_server

    rec, port = daemon
    server = _server(rec, port)
    try:
        with franky_sim_server() as sim, InferenceServer(_Still(), port=0) as policy:
            summary = run_deploy(DeployOptions(
                task="wipe", robot="fr3", robot_ip=sim.host, robot_rt=False, server=policy.url, duration_s=1.0,
                out=tmp_path / "run", wrist_camera=str(wrist_video), gripper=f"http://127.0.0.1:{port}",
                gripper_token=TOKEN))
    finally:
        server.stop()
    assert summary["stop_reasons"] == {"done": 1}, summary
    saved = (tmp_path / "run" / "deploy.json").read_text()
    assert TOKEN not in saved  # the token is a secret
    ep = EpisodeStore(tmp_path / "run" / "rollouts.zarr").episode(0)
    assert ep.meta.provenance["gripper"] == f"http://127.0.0.1:{port}" and ep.meta.provenance["blind"] is False
    wrist, tactile = ep.wrist[len(ep.wrist) - 1], ep.tactile[len(ep.tactile) - 1]
    assert wrist[..., 2].mean() > 150  # the video's blue, not a black frame
    assert tactile.shape == (*TACTILE_HW, 3) and tactile.mean() > 50
    assert len(ep.audio) > 0.5 * AUDIO_RATE and float(np.abs(ep.audio.samples()).max()) > 0
