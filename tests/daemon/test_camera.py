"""The tactile camera: the simulated sensor in real time, the frame checks, and the picamera2
backend against a small fake `picamera2` module (the real one needs libcamera and a Pi)."""

from __future__ import annotations

import enum
import sys
import threading
import time
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any

import numpy as np
import pytest

from polyumi.daemon.backends.picamera2_camera import (
    LOCK_SETTLE_FRAMES,
    ExposureLock,
    FrameRecord,
    JpegMatcher,
    Picamera2Camera,
    brightness_from_lores,
    check_aspect,
    exposure_from_metadata,
    frame_duration_us,
    full_fov_crop,
    lock_controls,
    lores_size,
    mjpeg_quality,
    select_sensor_mode,
)
from polyumi.daemon.devices.camera import CameraConfig, ExposureState, TactileFrame
from polyumi.daemon.devices.frame_checks import (
    OVEREXPOSED_ABOVE,
    UNDEREXPOSED_BELOW,
    FrameDropDetector,
    exposure_warning,
)
from polyumi.daemon.errors import CameraError
from polyumi.daemon.sim.camera import SimTactileCamera

cv2 = pytest.importorskip("cv2")

PERIOD_NS = 50_000_000  # 20 fps


class Collector:
    """A frame callback that lets the test wait for frames."""

    def __init__(self) -> None:
        self.frames: list[TactileFrame] = []
        self._cond = threading.Condition()

    def __call__(self, frame: TactileFrame) -> None:
        with self._cond:
            self.frames.append(frame)
            self._cond.notify_all()

    def wait_for(self, n: int, timeout_s: float = 10.0) -> list[TactileFrame]:
        """Wait until `n` more frames than now have arrived; returns those frames."""
        with self._cond:
            start = len(self.frames)
            assert self._cond.wait_for(lambda: len(self.frames) >= start + n, timeout_s), "frames stopped coming"
            return self.frames[start:start + n]


@pytest.fixture
def sim() -> Iterator[Callable[..., SimTactileCamera]]:
    cams: list[SimTactileCamera] = []

    def make(**kwargs: Any) -> SimTactileCamera:
        config = kwargs.pop("config", CameraConfig())
        kwargs.setdefault("ambient_step_mean_s", 0.0)  # tests step the ambient light themselves
        cam = SimTactileCamera(config, **kwargs)
        cams.append(cam)
        return cam

    yield make
    for cam in cams:
        cam.close()


def decode(jpeg: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a JPEG"
    return np.asarray(image)


# the simulated camera --------------------------------------------------------------------------


@pytest.mark.slow
def test_sim_paces_20_fps_without_drift(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim()
    out = Collector()
    cam.open()
    t_start = time.monotonic_ns()
    cam.start(out)
    out.wait_for(1)
    time.sleep(5.2 - (time.monotonic_ns() - t_start) / 1e9)
    cam.stop()
    frames = out.frames
    assert [f.sequence for f in frames] == list(range(len(frames)))  # none lost
    assert 100 <= len(frames) <= 105, f"{len(frames)} frames in 5.2 s"  # 20 fps
    # Exposure k starts at t0 + k x period on the monotonic clock and goes out once read (one period later): a
    # count that drifted would show as a lag that grows. (Counting received frames in a window instead is at
    # the mercy of the scheduler on a loaded machine: a late first frame lets 102 fit in 5 s.)
    lags_ms = np.array([f.received_ns - f.sensor_timestamp_ns - PERIOD_NS for f in frames]) / 1e6
    assert lags_ms.min() >= 0, "a frame went out before its read-out ended"
    assert np.median(lags_ms) < 10 and lags_ms[-20:].max() < 150, lags_ms
    ts = [f.sensor_timestamp_ns for f in frames]
    assert all(b > a for a, b in pairwise(ts))
    # Absolute deadlines: every interval is exactly one period, so the count cannot drift.
    assert {b - a for a, b in pairwise(ts)} == {PERIOD_NS}
    assert 0 <= ts[0] - t_start < 100_000_000  # on the monotonic clock
    for f in (frames[0], frames[-1]):
        assert decode(f.jpeg).shape == (648, 1152, 3)
    assert 0 < cam.cpu_s_per_frame < 0.025  # a few ms here; 50 ms is the whole frame budget


def test_sim_images_show_moving_contacts(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim(seed=3)
    cam.open()
    out = Collector()
    cam.start(out)
    frames = out.wait_for(60)  # 3 s: contacts appear about every 1.5 s
    cam.stop()
    images = [decode(f.jpeg).astype(np.int16) for f in frames[::5]]
    diffs = [int(np.abs(b - a).max()) for a, b in pairwise(images)]
    assert max(diffs) > 40, "no contact ever deformed the membrane"
    grey = images[0].mean(axis=2)
    assert 0.3 * 255 < grey.mean() < 0.7 * 255 and 0 < grey.std() < 30  # grey, slightly textured


def test_sim_reference_brightness_follows_duty_and_ambient(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim(config=CameraConfig(warmup_s=0.3))
    cam.open()
    out = Collector()
    cam.start(out)
    out.wait_for(10)  # locked from here on

    def settled() -> float:
        frames = out.wait_for(4)[1:]  # the first may still be lit by the old duty
        assert all(f.exposure.locked for f in frames)
        return float(np.mean([f.reference_brightness for f in frames]))

    base = settled()
    cam.set_led_duty(0.8)
    brighter = settled()
    cam.set_led_duty(0.5)
    back = settled()
    cam.step_ambient(3.0)
    sunny = settled()
    cam.step_ambient(1.0 / 9.0)
    dim = settled()
    cam.stop()
    assert brighter > base * 1.3  # scene 0.1 + 0.5 -> 0.1 + 0.8
    assert back == pytest.approx(base, rel=0.05)
    assert sunny > back * 1.2  # ambient 0.1 -> 0.3
    assert dim < back * 0.95  # ambient 0.3 -> 0.033
    # The plant is linear in duty with the exposure locked, as the MCU's lighting loop assumes.
    assert 0.5 < (brighter - base) / 0.3 < 1.6


def test_sim_exposure_locks_after_warmup(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim(config=CameraConfig(warmup_s=0.5))
    cam.open()
    cam.set_led_duty(0.2)  # far from what the auto exposure aims at, so it has to work
    out = Collector()
    cam.start(out)
    frames = out.wait_for(20)
    cam.set_led_duty(0.9)  # after the lock the exposure must not follow the light any more
    frames += out.wait_for(10)
    cam.stop()
    warm = [f for f in frames if f.sequence * 0.05 < 0.5]
    after = [f for f in frames if f.sequence * 0.05 >= 0.5]
    assert warm and not any(f.exposure.locked for f in warm)
    assert len({f.exposure.exposure_us for f in warm}) > 3  # auto exposure moving
    assert after and all(f.exposure.locked for f in after)
    assert len({f.exposure for f in after}) == 1
    assert warm[-1].mean_brightness == pytest.approx(0.5, abs=0.08)  # it converged before locking
    assert after[-1].mean_brightness > 0.8  # duty 0.9 with the exposure of duty 0.2


def test_sim_drop_next_is_seen_by_the_detector(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim()
    cam.open()
    out = Collector()
    cam.start(out)
    out.wait_for(5)
    cam.drop_next(3)
    out.wait_for(5)
    cam.stop()
    detector = FrameDropDetector(20.0)
    lost = [detector.observe(f.sequence, f.sensor_timestamp_ns) for f in out.frames]
    assert detector.dropped == 3 and lost.count(3) == 1
    jump = lost.index(3)
    assert out.frames[jump].sequence - out.frames[jump - 1].sequence == 4
    assert out.frames[jump].sensor_timestamp_ns - out.frames[jump - 1].sensor_timestamp_ns == 4 * PERIOD_NS


def test_sim_pre_encoded_frames_cycle_with_pacing(sim: Callable[..., SimTactileCamera]) -> None:
    jpegs = [bytes(cv2.imencode(".jpg", np.full((648, 1152, 3), v, np.uint8))[1]) for v in (60, 120, 180)]
    cam = sim(frames=jpegs, config=CameraConfig(warmup_s=0.2), buffers=50)  # a loaded machine loses none
    cam.open()
    out = Collector()
    t_start = time.monotonic_ns()
    cam.start(out)
    out.wait_for(8)
    before = out.wait_for(3)
    cam.set_led_duty(1.0)
    after = out.wait_for(4)[1:]
    time.sleep(max(0.0, 1.0 - (time.monotonic_ns() - t_start) / 1e9))
    cam.stop()
    frames = out.frames
    assert [f.jpeg for f in frames[:6]] == jpegs + jpegs
    # One second at 20 fps: never more (a frame goes out once read out), fewer only if this machine held the
    # camera thread back, and then none is lost: contiguous, one sensor period apart.
    assert 15 <= len(frames) <= 21, len(frames)
    assert [f.sequence for f in frames] == list(range(len(frames)))
    assert {b.sensor_timestamp_ns - a.sensor_timestamp_ns for a, b in pairwise(frames)} == {
        PERIOD_NS}
    # No pixels are rendered, yet the reference still follows the LED through the plant model.
    assert min(f.reference_brightness for f in after) > 1.3 * max(f.reference_brightness for f in before)


def test_sim_lifecycle_errors(sim: Callable[..., SimTactileCamera]) -> None:
    cam = sim()
    with pytest.raises(CameraError, match="before open"):
        cam.start(Collector())
    cam.open()
    cam.start(Collector())
    with pytest.raises(CameraError, match="already streaming"):
        cam.start(Collector())
    cam.stop()
    cam.stop()
    cam.close()
    cam.close()
    with pytest.raises(CameraError, match="non-empty"):
        SimTactileCamera(CameraConfig(), frames=[])


def test_sim_callback_errors_do_not_end_the_stream(sim: Callable[..., SimTactileCamera],
                                                   caplog: pytest.LogCaptureFixture) -> None:
    cam = sim()
    cam.open()
    out = Collector()

    def flaky(frame: TactileFrame) -> None:
        out(frame)
        if frame.sequence == 1:
            raise ValueError("recorder bug")

    cam.start(flaky)
    out.wait_for(4)
    cam.stop()
    assert "callback failed for frame 1" in caplog.text


# frame checks ----------------------------------------------------------------------------------


def test_drop_detector_counts_timestamp_gaps_and_sequence_jumps() -> None:
    d = FrameDropDetector(20.0)
    assert d.observe(0, 0) == 0
    assert d.observe(1, int(1.4 * PERIOD_NS)) == 0  # jitter, not a drop
    t = int(1.4 * PERIOD_NS)
    assert d.observe(2, t + 3 * PERIOD_NS) == 2  # gap of 3 periods: 2 frames lost, counter blind to it
    t += 3 * PERIOD_NS
    assert d.observe(5, t + 3 * PERIOD_NS) == 2  # counter and gap agree: counted once
    t += 3 * PERIOD_NS
    assert d.observe(9, t + PERIOD_NS) == 3  # the counter jumped though the timing looks regular
    assert d.observe(10, t) == 0  # timestamp went backwards
    assert (d.frames, d.dropped, d.out_of_order) == (6, 7, 1)
    d.reset()
    assert (d.frames, d.dropped) == (0, 0)
    assert d.observe(100, 10**12) == 0
    with pytest.raises(ValueError, match="fps"):
        FrameDropDetector(0.0)


def test_exposure_warning_thresholds() -> None:
    assert exposure_warning(0.5) is None
    assert exposure_warning(OVEREXPOSED_ABOVE) is None
    assert exposure_warning(UNDEREXPOSED_BELOW) is None
    over = exposure_warning(0.93)
    under = exposure_warning(0.05)
    assert over is not None and "over-exposed" in over and "0.93" in over
    assert under is not None and "under-exposed" in under


# the picamera2 backend's pure parts ------------------------------------------------------------

IMX708_MODES: list[dict[str, Any]] = [
    {"format": "SRGGB10_CSI2P", "unpacked": "SRGGB10", "bit_depth": 10, "size": (1536, 864), "fps": 120.13,
     "crop_limits": (768, 432, 3072, 1728), "exposure_limits": (9, 77193582)},
    {"format": "SRGGB10_CSI2P", "unpacked": "SRGGB10", "bit_depth": 10, "size": (2304, 1296), "fps": 56.03,
     "crop_limits": (0, 0, 4608, 2592), "exposure_limits": (13, 112015443)},
    {"format": "SRGGB10_CSI2P", "unpacked": "SRGGB10", "bit_depth": 10, "size": (4608, 2592), "fps": 14.35,
     "crop_limits": (0, 0, 4608, 2592), "exposure_limits": (26, 220417486)},
]


def test_mode_selection() -> None:
    assert select_sensor_mode(IMX708_MODES, 20.0)["size"] == (2304, 1296)
    with pytest.raises(CameraError, match=r"no 2304x1296 sensor mode \(found: 1536x864, 4608x2592\)"):
        select_sensor_mode([IMX708_MODES[0], IMX708_MODES[2]], 20.0)
    with pytest.raises(CameraError, match=r"at most 56\.03 fps"):
        select_sensor_mode(IMX708_MODES, 60.0)


def test_scaling_and_crop_math() -> None:
    check_aspect((2304, 1296), (1152, 648))
    with pytest.raises(CameraError, match="distort"):
        check_aspect((2028, 1520), (1152, 648))
    assert full_fov_crop((0, 0, 4608, 2592), (1152, 648)) == (0, 0, 4608, 2592)
    assert full_fov_crop((0, 0, 4056, 3040), (1152, 648)) == (0, 379, 4056, 2281)  # 4:3 sensor: trim top/bottom
    assert full_fov_crop((8, 0, 4000, 1000), (1152, 648)) == (8 + (4000 - 1777) // 2, 0, 1777, 1000)
    assert lores_size((1152, 648)) == (256, 144)
    assert frame_duration_us(20.0) == 50_000
    with pytest.raises(CameraError, match="fps"):
        frame_duration_us(0.0)
    assert [mjpeg_quality(q) for q in (95, 90, 80, 50, 30, 5)] == [
        "VERY_HIGH", "VERY_HIGH", "HIGH", "MEDIUM", "LOW", "VERY_LOW"]


def test_metadata_conversion() -> None:
    md = {"SensorTimestamp": 5, "ExposureTime": 12345, "AnalogueGain": 2.5, "ColourGains": (1.7, 1.9)}
    assert exposure_from_metadata(md, locked=True) == ExposureState(12345, 2.5, (1.7, 1.9), True)
    with pytest.raises(CameraError, match="lacks ColourGains"):
        exposure_from_metadata({"ExposureTime": 1, "AnalogueGain": 1.0}, locked=False)
    yuv = np.full((144 * 3 // 2, 256), 128, np.uint8)
    yuv[:144] = 51
    yuv[:17, :30] = 204  # the reference corner (0.12 of 256x144 is 30x17)
    reference, mean = brightness_from_lores(yuv, (256, 144), (0.0, 0.0, 0.12, 0.12))
    assert reference == pytest.approx(0.8)
    assert mean == pytest.approx((51 + 153 * 30 * 17 / (256 * 144)) / 255)


def test_exposure_lock_decision() -> None:
    lock = ExposureLock(warmup_s=1.0, settle_frames=3)
    state = ExposureState(20000, 1.5, (1.6, 1.8), False)
    t0 = 7_000_000_000
    assert [lock.update(i, t0 + i * PERIOD_NS, state) for i in range(20)] == [None] * 20
    controls = lock.update(20, t0 + 20 * PERIOD_NS, state)  # exactly 1 s after the first frame
    assert controls == lock_controls(state) == {"AeEnable": False, "AwbEnable": False, "ExposureTime": 20000,
                                                "AnalogueGain": 1.5, "ColourGains": (1.6, 1.8)}
    assert lock.update(21, t0 + 21 * PERIOD_NS, state) is None  # only once
    assert [lock.is_locked(i) for i in (0, 20, 22, 23, 50)] == [False, False, False, True, True]


def _record(seq: int, ts_ns: int) -> FrameRecord:
    return FrameRecord(seq, ts_ns, ExposureState(1, 1.0, (1.0, 1.0), False), 0.5, 0.5)


def test_jpeg_matcher_pairs_by_encoder_timestamp() -> None:
    m = JpegMatcher()
    t0 = 1_234_567_890_123  # ns; picamera2's encoder time zero is t0 // 1000 us
    for seq in range(4):
        m.add(_record(seq, t0 + seq * PERIOD_NS + 400))
    first = m.match(0)
    assert first is not None and first.sequence == 0
    third = m.match(2 * PERIOD_NS // 1000)  # the encoder lost frame 1
    assert third is not None and third.sequence == 2 and m.unmatched_records == 1
    assert m.match(10 * PERIOD_NS // 1000) is None  # passes frame 3, whose JPEG never came
    assert m.unmatched_records == 2
    m.add(_record(9, t0 + 9 * PERIOD_NS))
    assert m.match(5 * PERIOD_NS // 1000) is None  # a JPEG older than anything pending
    fifo = m.match(None)
    assert fifo is not None and fifo.sequence == 9


# the picamera2 backend against a fake picamera2 ------------------------------------------------


class FakeQuality(enum.Enum):
    VERY_LOW = 0
    LOW = 1
    MEDIUM = 2
    HIGH = 3
    VERY_HIGH = 4


class FakeOutput:
    """picamera2.outputs.Output: the encoder calls outputframe() with each encoded frame."""

    def __init__(self, pts: object = None) -> None:
        self.recording = False

    def start(self) -> None:
        self.recording = True

    def stop(self) -> None:
        self.recording = False

    def outputframe(self, frame: bytes, keyframe: bool = True, timestamp: int | None = None,
                    packet: object = None, audio: bool = False) -> None:
        """Base class: does nothing."""


class FakeRequest:
    def __init__(self, metadata: dict[str, Any], lores: np.ndarray) -> None:
        self.metadata = metadata
        self.lores = lores

    def get_metadata(self) -> dict[str, Any]:
        return dict(self.metadata)

    def make_array(self, name: str) -> np.ndarray:
        assert name == "lores"
        return self.lores


@dataclass
class FakeSystem:
    """The knobs and the records of the fake picamera2 module."""

    modes: list[dict[str, Any]] = field(default_factory=lambda: list(IMX708_MODES))
    open_error: str | None = None
    hardware_encoder: bool = True
    cameras: list[FakePicamera2] = field(default_factory=list)


class FakeMJPEGEncoder:
    """Stamps frames as picamera2's encoder does: SensorTimestamp in us since the first frame."""

    system: FakeSystem

    def __init__(self, bitrate: int | None = None) -> None:
        if not self.system.hardware_encoder:
            raise RuntimeError("Hardware MJPEG not available on this platform")
        self.output: FakeOutput | None = None
        self.running = False
        self.firsttimestamp: int | None = None

    def encode(self, request: FakeRequest, jpeg: bytes) -> None:
        assert self.output is not None and self.output.recording
        ts = int(request.metadata["SensorTimestamp"] / 1000)
        if self.firsttimestamp is None:
            self.firsttimestamp = ts
        self.output.outputframe(jpeg, True, ts - self.firsttimestamp)


class FakePicamera2:
    system: FakeSystem

    def __init__(self, camera_num: int = 0) -> None:
        if self.system.open_error is not None:
            raise RuntimeError(self.system.open_error)
        self.camera_num = camera_num
        self.post_callback: Callable[[FakeRequest], None] | None = None
        self.config: dict[str, Any] | None = None
        self.controls_set: list[dict[str, Any]] = []
        self.encoder: FakeMJPEGEncoder | None = None
        self.quality: object = None
        self.recording = False
        self.closed = False
        self.system.cameras.append(self)

    @property
    def sensor_modes(self) -> list[dict[str, Any]]:
        return self.system.modes

    def create_video_configuration(self, main: dict[str, Any], lores: dict[str, Any] | None = None,
                                   sensor: dict[str, Any] | None = None, controls: dict[str, Any] | None = None,
                                   buffer_count: int = 6, encode: str = "main") -> dict[str, Any]:
        return {"use_case": "video", "main": dict(main), "lores": lores, "sensor": sensor,
                "controls": dict(controls or {}), "buffer_count": buffer_count, "encode": encode}

    def configure(self, config: dict[str, Any]) -> None:
        self.config = config

    def camera_configuration(self) -> dict[str, Any]:
        assert self.config is not None
        return self.config

    def set_controls(self, controls: dict[str, Any]) -> None:
        self.controls_set.append(dict(controls))

    def start_recording(self, encoder: FakeMJPEGEncoder, output: FakeOutput, quality: object = None) -> None:
        assert isinstance(output, FakeOutput)  # picamera2's Encoder.output insists on an Output
        self.encoder, self.quality = encoder, quality
        encoder.output = output
        encoder.running = True
        output.start()
        self.recording = True

    def stop_recording(self) -> None:
        assert self.encoder is not None and self.encoder.output is not None
        self.recording = self.encoder.running = False
        self.encoder.output.stop()

    def close(self) -> None:
        self.closed = True

    # test driver: one frame through post_callback and the encoder, in picamera2's order
    def deliver(self, metadata: dict[str, Any], lores: np.ndarray, jpeg: bytes | None) -> None:
        request = FakeRequest(metadata, lores)
        assert self.post_callback is not None
        self.post_callback(request)
        if jpeg is not None:  # None: the encoder lost this frame
            assert self.encoder is not None
            self.encoder.encode(request, jpeg)


@pytest.fixture
def fake_picamera2(monkeypatch: pytest.MonkeyPatch) -> FakeSystem:
    system = FakeSystem()
    FakePicamera2.system = FakeMJPEGEncoder.system = system
    root = types.ModuleType("picamera2")
    root.__dict__.update(Picamera2=FakePicamera2)
    encoders = types.ModuleType("picamera2.encoders")
    encoders.__dict__.update(MJPEGEncoder=FakeMJPEGEncoder, Quality=FakeQuality)
    outputs = types.ModuleType("picamera2.outputs")
    outputs.__dict__.update(Output=FakeOutput)
    monkeypatch.setitem(sys.modules, "picamera2", root)
    monkeypatch.setitem(sys.modules, "picamera2.encoders", encoders)
    monkeypatch.setitem(sys.modules, "picamera2.outputs", outputs)
    return system


class FakeClock:
    def __init__(self, t: int) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def lores_frame(reference: int, rest: int) -> np.ndarray:
    yuv = np.full((216, 256), 128, np.uint8)
    yuv[:144] = rest
    yuv[:17, :30] = reference
    return yuv


def metadata(i: int, t0: int) -> dict[str, Any]:
    return {"SensorTimestamp": t0 + i * PERIOD_NS, "ExposureTime": 20000 + 10 * i,
            "AnalogueGain": 1.0 + 0.01 * i, "ColourGains": (1.5 + 0.001 * i, 1.9), "FrameDuration": 50000}


def test_backend_configures_the_binned_mode_and_mjpeg(fake_picamera2: FakeSystem) -> None:
    cam = Picamera2Camera(CameraConfig())
    cam.open()
    (picam2,) = fake_picamera2.cameras
    config = picam2.config
    assert config is not None
    assert config["sensor"] == {"output_size": (2304, 1296), "bit_depth": 10}
    assert config["main"] == {"size": (1152, 648), "format": "YUV420"}
    assert config["lores"] == {"size": (256, 144), "format": "YUV420"}
    assert config["controls"] == {"FrameDurationLimits": (50_000, 50_000), "ScalerCrop": (0, 0, 4608, 2592)}
    assert config["encode"] == "main"
    cam.start(Collector())
    assert isinstance(picam2.encoder, FakeMJPEGEncoder) and picam2.encoder.running
    hooked = picam2.post_callback is not None
    assert picam2.quality is FakeQuality.VERY_HIGH and hooked
    cam.stop()
    unhooked = picam2.post_callback is None
    assert not picam2.recording and unhooked
    cam.stop()
    cam.close()
    assert picam2.closed


def test_backend_converts_metadata_and_locks_after_warmup(fake_picamera2: FakeSystem) -> None:
    clock = FakeClock(0)
    cam = Picamera2Camera(CameraConfig(warmup_s=1.0), clock_ns=clock)
    cam.open()
    out = Collector()
    cam.start(out)
    (picam2,) = fake_picamera2.cameras
    t0 = 86_400_123_456_789
    n = 20 + LOCK_SETTLE_FRAMES + 3
    for i in range(n):
        clock.t = t0 + i * PERIOD_NS + 30_000_000
        picam2.deliver(metadata(i, t0), lores_frame(204, 51), b"\xff\xd8jpeg%d\xff\xd9" % i)
    frames = out.frames
    assert [f.sequence for f in frames] == list(range(n))
    f5 = frames[5]
    assert f5.jpeg == b"\xff\xd8jpeg5\xff\xd9"
    assert f5.sensor_timestamp_ns == t0 + 5 * PERIOD_NS
    assert f5.received_ns == t0 + 5 * PERIOD_NS + 30_000_000
    assert f5.exposure.exposure_us == 20050 and not f5.exposure.locked
    assert f5.exposure.analogue_gain == pytest.approx(1.05)
    assert f5.exposure.colour_gains == pytest.approx((1.505, 1.9))
    assert f5.reference_brightness == pytest.approx(0.8)
    assert f5.mean_brightness == pytest.approx((51 + 153 * 30 * 17 / (256 * 144)) / 255)
    # Locked once, on the first frame 1 s after the first one, with the values observed there.
    assert picam2.controls_set == [{"AeEnable": False, "AwbEnable": False, "ExposureTime": 20200,
                                    "AnalogueGain": pytest.approx(1.2), "ColourGains": pytest.approx((1.52, 1.9))}]
    assert [f.exposure.locked for f in frames] == [i >= 20 + LOCK_SETTLE_FRAMES for i in range(n)]
    cam.close()


def test_backend_pairs_jpegs_when_the_encoder_loses_one(fake_picamera2: FakeSystem) -> None:
    cam = Picamera2Camera(CameraConfig())
    cam.open()
    out = Collector()
    cam.start(out)
    (picam2,) = fake_picamera2.cameras
    t0 = 5_000_000_789
    for i in range(5):
        picam2.deliver(metadata(i, t0), lores_frame(100, 100), None if i == 2 else b"j%d" % i)
    assert [(f.sequence, f.jpeg) for f in out.frames] == [(0, b"j0"), (1, b"j1"), (3, b"j3"), (4, b"j4")]
    assert out.frames[2].sensor_timestamp_ns == t0 + 3 * PERIOD_NS
    detector = FrameDropDetector(20.0)
    assert sum(detector.observe(f.sequence, f.sensor_timestamp_ns) for f in out.frames) == 1
    cam.close()


def test_backend_survives_bad_metadata(fake_picamera2: FakeSystem, caplog: pytest.LogCaptureFixture) -> None:
    cam = Picamera2Camera(CameraConfig())
    cam.open()
    out = Collector()
    cam.start(out)
    (picam2,) = fake_picamera2.cameras
    bad = metadata(0, 10**9)
    del bad["ColourGains"]
    picam2.deliver(bad, lores_frame(1, 1), b"j0")
    picam2.deliver(metadata(1, 10**9), lores_frame(1, 1), b"j1")
    assert [f.jpeg for f in out.frames] == [b"j1"]
    assert "lacks ColourGains" in caplog.text and cam.unmatched_jpegs == 1
    cam.close()


def test_backend_missing_mode_is_a_clear_error(fake_picamera2: FakeSystem) -> None:
    fake_picamera2.modes = [m for m in IMX708_MODES if m["size"] != (2304, 1296)]
    cam = Picamera2Camera(CameraConfig())
    with pytest.raises(CameraError, match="no 2304x1296 sensor mode"):
        cam.open()
    assert fake_picamera2.cameras[0].closed  # released again


def test_backend_open_failure_is_a_camera_error(fake_picamera2: FakeSystem) -> None:
    fake_picamera2.open_error = "Camera __init__ sequence did not complete."
    with pytest.raises(CameraError, match="cannot open camera 0: Camera __init__") as info:
        Picamera2Camera(CameraConfig()).open()
    assert isinstance(info.value.__cause__, RuntimeError)


def test_backend_without_hardware_encoder(fake_picamera2: FakeSystem) -> None:
    fake_picamera2.hardware_encoder = False
    cam = Picamera2Camera(CameraConfig())
    cam.open()
    with pytest.raises(CameraError, match="Hardware MJPEG not available"):
        cam.start(Collector())
    assert fake_picamera2.cameras[0].post_callback is None
    cam.close()


def test_backend_without_picamera2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "picamera2", None)  # as on any machine without libcamera
    cam = Picamera2Camera(CameraConfig())
    with pytest.raises(CameraError, match="python3-picamera2") as info:
        cam.open()
    assert isinstance(info.value.__cause__, ImportError)
    with pytest.raises(CameraError, match="before open"):
        cam.start(Collector())
