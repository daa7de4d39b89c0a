"""Contact audio: the real pyalsaaudio path through ALSA's file plugin, fakes for what it cannot show,
and the simulated source.

ALSA re-reads its configuration on each `snd_pcm_open` when `ALSA_CONFIG_PATH` names different files,
so setting the variable in-process (monkeypatch) before opening is enough; no subprocess is needed.
"""

from __future__ import annotations

import errno
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import until

from polyumi.daemon.backends.alsa_audio import (
    AlsaAudioSource,
    PcmRequest,
    file_plugin_asoundrc,
    raw_file_frames,
)
from polyumi.daemon.devices.audio import AudioChunk, AudioConfig
from polyumi.daemon.errors import AudioError
from polyumi.daemon.sim.audio import SimAudioSource, SyntheticContactAudio, write_raw_file

BACKEND_LOGGER = "polyumi.daemon.backends.alsa_audio"
RATE, PERIOD = 16_000, 320


@dataclass
class FakeMic:
    """A raw S16_LE file behind ALSA PCM `polyumi_fake`, with monitor sink `polyumi_fake_monitor`."""

    infile: Path
    monitor_file: Path
    pattern: np.ndarray  # int16, (frames, 2)

    def config(self, **overrides: Any) -> AudioConfig:
        return AudioConfig(**{"device": "polyumi_fake", "monitor_device": "polyumi_fake_monitor", **overrides})


def install_fake_mic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, pattern: np.ndarray) -> FakeMic:
    pytest.importorskip("alsaaudio", reason="pyalsaaudio is not installed: pip install 'polyumi[pi]'")
    infile = tmp_path / "mic.raw"
    infile.write_bytes(pattern.astype("<i2").tobytes())
    monitor_file = tmp_path / "monitor.raw"
    conf = tmp_path / "asound.conf"
    conf.write_text(file_plugin_asoundrc(infile, outfile=monitor_file))
    monkeypatch.setenv("ALSA_CONFIG_PATH", str(conf))
    return FakeMic(infile, monitor_file, pattern)


@pytest.fixture
def fake_mic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> FakeMic:
    """One second of full-range random stereo samples: any byte swap, shift or repeat shows."""
    pattern = np.random.default_rng(1).integers(-32768, 32768, size=(RATE, 2), dtype=np.int16)
    return install_fake_mic(tmp_path, monkeypatch, pattern)


class Collector:
    """A chunk callback that keeps what it gets; `block_first_s` makes it stall once."""

    def __init__(self, block_first_s: float = 0.0) -> None:
        self.chunks: list[AudioChunk] = []
        self._block_first_s = block_first_s
        self.got = threading.Event()

    def __call__(self, chunk: AudioChunk) -> None:
        self.chunks.append(chunk)
        self.got.set()
        if len(self.chunks) == 1 and self._block_first_s:
            time.sleep(self._block_first_s)

    def wait_for(self, count: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while len(self.chunks) < count:
            assert time.monotonic() < deadline, f"only {len(self.chunks)} of {count} chunks in {timeout} s"
            time.sleep(0.01)


def run_to_end(source: AlsaAudioSource, collector: Collector, timeout: float = 10.0) -> None:
    source.open()
    try:
        source.start(collector)
        assert source.wait_finished(timeout), "capture did not finish"
    finally:
        source.close()


def joined(chunks: list[AudioChunk]) -> np.ndarray:
    return np.concatenate([c.samples for c in chunks])


def fitted_rate(chunks: list[AudioChunk], stamp: str) -> float:
    """Samples per second from a least-squares line through the stamps (robust to scheduling jitter)."""
    frames = np.array([c.sequence * PERIOD for c in chunks], dtype=float)
    seconds = np.array([getattr(c, stamp) for c in chunks], dtype=float) / 1e9
    slope = np.polyfit(seconds - seconds[0], frames, 1)[0]
    return float(slope)


# -- the real pyalsaaudio capture path ----------------------------------------------------------


def test_file_plugin_capture_is_byte_exact(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(fake_mic.config(), max_frames=raw_file_frames(fake_mic.infile, 2), lossless=True)
    collector = Collector()
    run_to_end(source, collector)

    chunks = collector.chunks
    assert len(chunks) == RATE // PERIOD
    assert all(c.samples.shape == (PERIOD, 2) and c.samples.dtype == np.int16 for c in chunks)
    assert joined(chunks).astype("<i2").tobytes() == fake_mic.infile.read_bytes()
    assert [c.sequence for c in chunks] == list(range(len(chunks)))
    stamps = [c.first_sample_ns for c in chunks]
    assert stamps == sorted(stamps)
    assert all(c.first_sample_ns < c.received_ns for c in chunks)
    assert not any(c.overrun_before for c in chunks)
    assert source.overruns == 0
    assert source.timestamp_method == "htimestamp"


def test_max_frames_stops_before_stale_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # 50.5 periods: reading on would return the half period and then stale data.
    frames = 50 * PERIOD + PERIOD // 2
    pattern = (np.arange(frames * 2, dtype=np.int64) % 65536 - 32768).astype(np.int16).reshape(-1, 2)
    mic = install_fake_mic(tmp_path, monkeypatch, pattern)
    collector = Collector()
    run_to_end(AlsaAudioSource(mic.config(), max_frames=frames, lossless=True), collector)

    assert len(collector.chunks) == 50
    np.testing.assert_array_equal(joined(collector.chunks), pattern[: 50 * PERIOD])


def test_pacing_reads_in_real_time(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(fake_mic.config(), pace=True, max_frames=RATE)
    collector = Collector()
    started = time.monotonic()
    run_to_end(source, collector)
    elapsed = time.monotonic() - started

    chunks = collector.chunks
    assert len(chunks) == 50
    assert 0.98 <= elapsed < 2.0
    # The file plugin stamps each read with the time of the read, so one late wake-up shows in the
    # stamps (real codecs stamp in hardware); the median period is immune to such outliers.
    periods_ns = np.diff([c.first_sample_ns for c in chunks][::10]) / 10  # over 10 periods: jitter / 10
    assert float(np.median(periods_ns)) == pytest.approx(20_000_000, rel=0.02)


def test_blocked_consumer_overrun_is_counted_logged_and_marked(
    fake_mic: FakeMic, caplog: pytest.LogCaptureFixture
) -> None:
    source = AlsaAudioSource(fake_mic.config(), pace=True, max_frames=RATE, queue_periods=3)
    collector = Collector(block_first_s=0.3)  # 15 periods arrive while it sleeps; 3 fit the queue
    with caplog.at_level(logging.WARNING, logger=BACKEND_LOGGER):
        run_to_end(source, collector)

    chunks = collector.chunks
    assert source.dropped_periods >= 5
    assert len(chunks) + source.dropped_periods == 50
    sequences = [c.sequence for c in chunks]
    gaps = [(a, b) for a, b in itertools.pairwise(sequences) if b != a + 1]
    # The block causes one overrun; a busy machine may add another later, and each must be counted.
    assert gaps and gaps[0][0] < 5 and source.overruns == len(gaps)
    assert sum(b - a - 1 for a, b in gaps) == source.dropped_periods
    flagged = [c.sequence for c in chunks if c.overrun_before]
    assert flagged == [b for _a, b in gaps]
    for c in chunks:  # what was delivered is still the right audio for its sequence number
        np.testing.assert_array_equal(c.samples, fake_mic.pattern[c.sequence * PERIOD : (c.sequence + 1) * PERIOD])
    messages = [r.getMessage() for r in caplog.records if r.name == BACKEND_LOGGER]
    assert any("overrun #1 at monotonic" in m for m in messages)
    assert any(f"after dropping {gaps[0][1] - gaps[0][0] - 1} periods" in m for m in messages)


def test_monitoring_plays_the_contact_channel(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(fake_mic.config(contact_channel=1), max_frames=RATE, lossless=True)
    source.open()
    try:
        source.set_monitor(True)
        monitoring = [source.monitoring]
        collector = Collector()
        source.start(collector)
        assert source.wait_finished(10)
    finally:
        source.close()

    assert [*monitoring, source.monitoring] == [True, False]
    played = np.frombuffer(fake_mic.monitor_file.read_bytes(), dtype="<i2")
    np.testing.assert_array_equal(played, fake_mic.pattern[:, 1])
    assert source.monitor_drops == 0


def test_monitor_from_config_starts_with_open(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(fake_mic.config(monitor=True), max_frames=10 * PERIOD, lossless=True)
    collector = Collector()
    source.open()
    try:
        monitoring = [source.monitoring]
        source.start(collector)
        assert source.wait_finished(10)
        source.set_monitor(False)
        monitoring.append(source.monitoring)
    finally:
        source.close()
    assert monitoring == [True, False]
    assert fake_mic.monitor_file.stat().st_size == 10 * PERIOD * 2


def test_missing_monitor_device_raises_and_capture_goes_on(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(
        fake_mic.config(monitor_device="polyumi_no_such_monitor"), max_frames=5 * PERIOD, lossless=True
    )
    collector = Collector()
    source.open()
    try:
        with pytest.raises(AudioError, match="cannot open ALSA playback device 'polyumi_no_such_monitor'"):
            source.set_monitor(True)
        source.start(collector)
        assert source.wait_finished(10)
    finally:
        source.close()
    assert len(collector.chunks) == 5


def test_nonexistent_device_raises_audio_error(fake_mic: FakeMic) -> None:
    import alsaaudio

    source = AlsaAudioSource(AudioConfig(device="polyumi_no_such_device"))
    with pytest.raises(AudioError, match="cannot open ALSA capture device 'polyumi_no_such_device'") as info:
        source.open()
    assert isinstance(info.value.__cause__, alsaaudio.ALSAAudioError)
    assert "16000 Hz, 2 ch, S16_LE" in str(info.value)
    with pytest.raises(AudioError, match=r"start\(\) called before open\(\)"):
        source.start(Collector())
    source.close()  # closing what never opened is fine


def test_stop_and_close_are_idempotent(fake_mic: FakeMic) -> None:
    source = AlsaAudioSource(fake_mic.config(), pace=True)
    collector = Collector()
    source.open()
    source.start(collector)
    collector.wait_for(3, timeout=5)
    running = [source.running]
    source.stop()
    source.stop()
    assert [*running, source.running] == [True, False]
    count = len(collector.chunks)
    time.sleep(0.1)
    assert len(collector.chunks) == count  # nothing arrives after stop()
    source.close()
    source.close()
    assert source.wait_finished(0)


# -- what the file plugin cannot produce: ALSA overruns, missing stamps, short reads -------------


@dataclass
class FakePcm:
    """Scripted `alsaaudio.PCM` stand-in; reads past the script return silence."""

    reads: list[tuple[int, bytes]] = field(default_factory=list)
    stamp: tuple[int, int, int] = (0, 0, 0)
    avail_frames: int = 160
    rate: int = RATE
    channels: int = 2
    period_size: int = PERIOD
    write_error: Exception | None = None
    written: list[bytes] = field(default_factory=list)
    closed: bool = False

    def read(self) -> tuple[int, bytes]:
        if self.reads:
            return self.reads.pop(0)
        return self.period_size, bytes(self.period_size * 2 * self.channels)

    def write(self, data: bytes) -> int:
        if self.write_error is not None:
            raise self.write_error
        self.written.append(data)
        return len(data) // (2 * self.channels)

    def htimestamp(self) -> tuple[int, int, int]:
        return self.stamp

    def avail(self) -> int:
        return self.avail_frames

    def info(self) -> dict[str, Any]:
        return {"rate": self.rate, "channels": self.channels, "period_size": self.period_size, "format_name": "S16_LE"}

    def drop(self) -> int:
        return 0

    def close(self) -> None:
        self.closed = True


def opener(capture: FakePcm, monitor: FakePcm | None = None) -> Callable[[PcmRequest], FakePcm]:
    def open_pcm(request: PcmRequest) -> FakePcm:
        if request.capture:
            return capture
        if monitor is None:
            raise AudioError(f"no monitor device {request.device!r}")
        return monitor

    return open_pcm


def periods(count: int, frames: int = PERIOD) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.integers(-32768, 32768, size=(frames, 2), dtype=np.int16) for _ in range(count)]


def test_alsa_overrun_epipe_is_counted_logged_and_marked(caplog: pytest.LogCaptureFixture) -> None:
    data = periods(2)
    pcm = FakePcm(reads=[(PERIOD, data[0].tobytes()), (-errno.EPIPE, b""), (PERIOD, data[1].tobytes())])
    source = AlsaAudioSource(AudioConfig(), max_frames=3 * PERIOD, lossless=True, opener=opener(pcm))
    collector = Collector()
    with caplog.at_level(logging.WARNING, logger=BACKEND_LOGGER):
        run_to_end(source, collector)

    chunks = collector.chunks
    assert source.overruns == 1
    assert [c.overrun_before for c in chunks] == [False, True, False]
    assert [c.sequence for c in chunks] == [0, 1, 2]
    np.testing.assert_array_equal(chunks[1].samples, data[1])
    assert any("overrun #1 at monotonic" in r.getMessage() and "EPIPE" in r.getMessage() for r in caplog.records)
    assert pcm.closed


def test_missing_hardware_stamp_falls_back_to_receive_time(caplog: pytest.LogCaptureFixture) -> None:
    pcm = FakePcm(stamp=(0, 0, 0), avail_frames=160)
    source = AlsaAudioSource(AudioConfig(), max_frames=4 * PERIOD, lossless=True, opener=opener(pcm))
    collector = Collector()
    with caplog.at_level(logging.WARNING, logger=BACKEND_LOGGER):
        run_to_end(source, collector)

    assert source.timestamp_method == "receive_time"
    # The first sample is the ALSA backlog (160 frames) plus the period itself (320) before receipt.
    assert {c.received_ns - c.first_sample_ns for c in collector.chunks} == {(160 + PERIOD) * 10**9 // RATE}
    assert any("receive time" in r.getMessage() for r in caplog.records)


def test_hardware_stamp_places_the_first_sample() -> None:
    now = 5_000_000_000_000
    clock = iter(range(now, now + 10**9, 1000))  # a fake monotonic clock: 1 µs per read
    pcm = FakePcm(stamp=(now // 10**9, now % 10**9, 640))
    source = AlsaAudioSource(
        AudioConfig(), clock_ns=lambda: next(clock), max_frames=2 * PERIOD, lossless=True, opener=opener(pcm)
    )
    collector = Collector()
    run_to_end(source, collector)

    assert source.timestamp_method == "htimestamp"
    # 640 frames were waiting in ALSA at the stamp, plus this period: 960 frames = 60 ms before it.
    assert [c.first_sample_ns for c in collector.chunks] == [now - 60_000_000, now - 60_000_000]


def test_device_periods_of_another_size_are_recut_exactly() -> None:
    data = np.concatenate(periods(1, frames=200 * 8))  # 1600 frames = 5 periods of 320
    reads = [(200, data[i : i + 200].tobytes()) for i in range(0, len(data), 200)]
    pcm = FakePcm(reads=reads, period_size=200)
    source = AlsaAudioSource(AudioConfig(), max_frames=5 * PERIOD, lossless=True, opener=opener(pcm))
    collector = Collector()
    run_to_end(source, collector)

    assert [c.samples.shape for c in collector.chunks] == [(PERIOD, 2)] * 5
    np.testing.assert_array_equal(joined(collector.chunks), data)


def test_format_alsa_did_not_grant_is_refused() -> None:
    pcm = FakePcm(rate=48_000)
    source = AlsaAudioSource(AudioConfig(), opener=opener(pcm))
    with pytest.raises(AudioError, match="gave 48000 Hz, 2 ch, S16_LE; expected 16000 Hz"):
        source.open()
    assert pcm.closed


def test_monitor_failure_never_stops_capture(caplog: pytest.LogCaptureFixture) -> None:
    monitor = FakePcm(channels=1, write_error=OSError("headphones unplugged"))
    source = AlsaAudioSource(
        AudioConfig(monitor=True), max_frames=10 * PERIOD, lossless=True, opener=opener(FakePcm(), monitor)
    )
    collector = Collector()
    with caplog.at_level(logging.WARNING, logger=BACKEND_LOGGER):
        run_to_end(source, collector)

    assert len(collector.chunks) == 10
    assert source.monitor_error == "headphones unplugged"
    assert not source.monitoring
    assert monitor.closed
    assert any("monitoring is off, capture goes on" in r.getMessage() for r in caplog.records)


def test_read_error_stops_capture_with_audio_error(caplog: pytest.LogCaptureFixture) -> None:
    class Unplugged(FakePcm):
        def read(self) -> tuple[int, bytes]:
            raise OSError("No such device")

    source = AlsaAudioSource(AudioConfig(), opener=opener(Unplugged()))
    with caplog.at_level(logging.ERROR, logger=BACKEND_LOGGER):
        run_to_end(source, Collector())
    assert isinstance(source.error, AudioError)
    assert "No such device" in str(source.error)
    assert any("capture stopped" in r.getMessage() for r in caplog.records)


def test_asoundrc_text() -> None:
    text = file_plugin_asoundrc(Path('/data/in "x".raw'), name="mic_1", channels=1, rate=8000)
    assert text.startswith("</usr/share/alsa/alsa.conf>\n")
    assert "pcm.mic_1 {" in text and "pcm.mic_1_monitor {" in text
    assert 'infile "/data/in \\"x\\".raw"' in text
    assert 'file "/data/in \\"x\\"_monitor.raw"' in text
    assert "8000 Hz, 1 ch, S16_LE" in text
    with pytest.raises(ValueError, match="PCM name"):
        file_plugin_asoundrc(Path("/x.raw"), name="bad name")


# -- the simulated source ------------------------------------------------------------------------


def test_sim_delivers_16k_samples_per_second() -> None:
    collector = Collector()
    with SimAudioSource(AudioConfig()) as source:
        source.start(collector)
        assert until(lambda: len(collector.chunks) >= 150, 10)  # 3 s of audio
        source.stop()

    chunks = collector.chunks
    assert all(c.samples.shape == (PERIOD, 2) and c.samples.dtype == np.int16 for c in chunks)
    # Paced by absolute deadlines: delivery never drifts from the sample clock. A late wake-up on a busy
    # machine only adds lag, so the least lag of each end is the clock's; 15 ms over 3 s is the 0.5 % the
    # daemon promises.
    lags = [c.received_ns - c.first_sample_ns for c in chunks]
    assert abs(min(lags[-25:]) - min(lags[:25])) < 15_000_000
    assert [c.sequence for c in chunks] == list(range(len(chunks)))
    assert {b.first_sample_ns - a.first_sample_ns for a, b in itertools.pairwise(chunks)} == {20_000_000}
    # Delivered once the period is complete: never before its end, and late only by scheduling.
    assert all(0 <= c.received_ns - c.first_sample_ns - 20_000_000 < 2_000_000_000 for c in chunks)
    audio = joined(chunks)
    contact, air = audio[:, 0].astype(float), audio[:, 1].astype(float)
    assert contact.std() > 3 * 25  # well above the noise floor: taps and slides happen
    assert np.abs(contact).max() > 2_000
    assert not np.array_equal(contact, air)
    assert source.overruns == 0


def test_sim_inject_overrun(caplog: pytest.LogCaptureFixture) -> None:
    collector = Collector()
    with caplog.at_level(logging.WARNING), SimAudioSource(AudioConfig()) as source:
        source.start(collector)
        collector.wait_for(2, timeout=2)
        source.inject_overrun(lost_periods=2)
        collector.wait_for(6, timeout=2)
    chunks = collector.chunks
    assert source.overruns == 1
    flagged = [i for i, c in enumerate(chunks) if c.overrun_before]
    assert len(flagged) == 1
    i = flagged[0]
    assert chunks[i].first_sample_ns - chunks[i - 1].first_sample_ns == 3 * 20_000_000
    assert chunks[i].sequence == chunks[i - 1].sequence + 1
    assert any("overrun #1 at monotonic" in r.getMessage() for r in caplog.records)


def test_sim_monitor_writes_contact_channel(tmp_path: Path) -> None:
    monitor = tmp_path / "monitor.raw"
    collector = Collector()
    with SimAudioSource(AudioConfig(contact_channel=1), monitor_path=monitor) as source:
        source.set_monitor(True)
        assert source.monitoring
        source.start(collector)
        collector.wait_for(5, timeout=2)
        source.stop()
    played = np.frombuffer(monitor.read_bytes(), dtype="<i2")
    np.testing.assert_array_equal(played, joined(collector.chunks)[:, 1])


def test_sim_start_before_open_raises() -> None:
    with pytest.raises(AudioError, match=r"start\(\) called before open\(\)"):
        SimAudioSource(AudioConfig()).start(Collector())


def test_raw_file_matches_sim_and_round_trips_through_alsa(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = AudioConfig()
    raw = tmp_path / "sim.raw"
    assert write_raw_file(raw, 0.5, config, seed=3) == 8000
    signal = SyntheticContactAudio(config, seed=3)
    expected = np.concatenate([signal.next_period() for _ in range(25)])
    np.testing.assert_array_equal(np.frombuffer(raw.read_bytes(), dtype="<i2").reshape(-1, 2), expected)

    collector = Collector()
    with SimAudioSource(config, seed=3) as sim:
        sim.start(collector)
        collector.wait_for(3, timeout=2)
    np.testing.assert_array_equal(joined(collector.chunks[:3]), expected[: 3 * PERIOD])

    mic = install_fake_mic(tmp_path, monkeypatch, expected)
    captured = Collector()
    run_to_end(AlsaAudioSource(mic.config(), max_frames=8000, lossless=True), captured)
    np.testing.assert_array_equal(joined(captured.chunks), expected)
