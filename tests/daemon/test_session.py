"""The session format: writer, reader, crash recovery and a full disk."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
import wave
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from support import until

from polyumi.daemon.devices.audio import AudioChunk
from polyumi.daemon.devices.camera import ExposureState, TactileFrame
from polyumi.daemon.errors import DiskFullError, SessionError
from polyumi.daemon.session import (
    FORMAT_VERSION,
    MANIFEST,
    WAV,
    Session,
    SessionInfo,
    SessionWriter,
    check_free_space,
    recover_sessions,
    sha256_file,
    update_manifest,
)

EXPOSURE = ExposureState(exposure_us=8000, analogue_gain=1.5, colour_gains=(1.8, 1.4), locked=True)


def fake_jpeg(i: int, size: int = 2000) -> bytes:
    """A frame whose bytes say which frame it is, so recovery can be checked byte for byte."""
    body = (i.to_bytes(4, "little") * (size // 4))[: size - 4]
    return b"\xff\xd8" + body + b"\xff\xd9"


def frame(i: int, size: int = 2000) -> TactileFrame:
    t = 1_000_000_000 + i * 50_000_000
    return TactileFrame(sequence=i, jpeg=fake_jpeg(i, size), sensor_timestamp_ns=t, received_ns=t + 3_000_000,
                        exposure=EXPOSURE, reference_brightness=0.5, mean_brightness=0.45)


def chunk(i: int, channels: int = 2) -> AudioChunk:
    n = 320
    base = np.arange(i * n, (i + 1) * n, dtype=np.int64)
    samples = np.stack([(base % 30000).astype(np.int16), (-(base % 20000)).astype(np.int16)], axis=1)[:, :channels]
    t = 1_000_000_000 + i * 20_000_000
    return AudioChunk(sequence=i, samples=samples, first_sample_ns=t, received_ns=t + 21_000_000,
                      overrun_before=i == 7)


def info(session_id: str = "20261212T000000Z-abcd") -> SessionInfo:
    return SessionInfo(session_id=session_id, kind="demonstration", task="wipe", gripper="gripper1",
                       config={"camera": {"fps": 20.0}}, versions={"polyumi": "test"}, devices={"mcu": "sim"},
                       audio_channels=2, audio_rate=16000, contact_channel=0)


@pytest.fixture
def writer(tmp_path: Path) -> Iterator[SessionWriter]:
    w = SessionWriter(tmp_path, info(), checkpoint_s=0.1)
    w.open()
    yield w
    if w._thread is not None and w._thread.is_alive():
        w.close()


def test_a_session_round_trips_through_the_reader(writer: SessionWriter) -> None:
    for i in range(40):
        writer.add_frame(frame(i), led_duty=0.25 + i / 1000, led_frame_id=i - 1)
    for i in range(100):
        writer.add_audio(chunk(i))
    writer.add_event("button", press="short")
    manifest = writer.close()
    assert manifest["state"] == "complete" and manifest["format_version"] == FORMAT_VERSION
    assert manifest["counts"]["frames"] == 40 and manifest["counts"]["audio_samples"] == 32000
    assert manifest["counts"]["audio_overruns"] == 1
    s = Session.open(writer.path)
    records = s.frame_records()
    assert [r.sequence for r in records] == list(range(40))
    assert all(r.led_duty is not None for r in records)
    assert [jpeg for _, jpeg in s.frames()] == [fake_jpeg(i) for i in range(40)]
    audio = s.audio()
    expected = np.concatenate([chunk(i).samples for i in range(100)])
    assert audio.shape == (32000, 2) and np.array_equal(audio, expected)
    assert np.array_equal(s.contact_audio(), expected[:, 0])
    with wave.open(str(writer.path / WAV)) as w:
        assert (w.getnchannels(), w.getframerate(), w.getsampwidth(), w.getnframes()) == (2, 16000, 2, 32000)
    periods = s.audio_periods()
    assert [p["sample"] for p in periods] == [i * 320 for i in range(100)]
    files = json.loads((writer.path / MANIFEST).read_text())["files"]
    for name, entry in files.items():
        assert entry["sha256"] == sha256_file(writer.path / name)
    assert [e["kind"] for e in manifest["events"]] == ["button"]


def test_wav_header_is_valid_after_every_checkpoint(writer: SessionWriter) -> None:
    def covered(samples: int) -> bool:
        with wave.open(str(writer.path / WAV)) as w:
            frames = w.getnframes()
        size = (writer.path / WAV).stat().st_size
        assert frames * 4 + 44 <= size  # the header never claims samples that are not on disk
        return bool(frames >= samples)

    for i in range(10):
        writer.add_audio(chunk(i))
        assert until(functools.partial(covered, (i + 1) * 320), 5, interval=0.01)  # a later checkpoint (0.1 s)
    manifest = json.loads((writer.path / MANIFEST).read_text())
    assert manifest["state"] == "recording" and manifest["counts"]["audio_samples"] >= 9 * 320


CRASH_SCRIPT = """
import os, sys, time
sys.path[:0] = [sys.argv[2], os.path.dirname(sys.argv[2])]  # this folder, and tests/ for support
from test_session import frame, chunk, info
from polyumi.daemon.session import SessionWriter
w = SessionWriter(sys.argv[1], info("20261212T000000Z-kill"), checkpoint_s=0.2)
w.open()
i = 0
print("started", flush=True)
while True:
    w.add_frame(frame(i, 5000), 0.5, i)
    w.add_audio(chunk(i))
    i += 1
    time.sleep(0.01)
"""


def test_sigkill_mid_recording_is_recovered(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-c", CRASH_SCRIPT, str(tmp_path), str(Path(__file__).parent)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "started"

    def checkpointed() -> int:
        try:
            return int(json.loads((path / MANIFEST).read_text())["counts"]["frames"])
        except (OSError, ValueError, KeyError):
            return 0

    path = tmp_path / "sessions" / "20261212T000000Z-kill"
    assert until(lambda: checkpointed() >= 40, 15)
    saved = checkpointed()  # the writer goes on; it is killed at or after this checkpoint
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    proc.stdout.close()
    assert json.loads((path / MANIFEST).read_text())["state"] == "recording"
    assert recover_sessions(tmp_path) == ["20261212T000000Z-kill"]
    s = Session.open(path)
    assert s.state == "recovered" and "stopped while recording" in s.manifest["recovery"]["reason"]
    frames = list(s.frames())
    assert len(frames) >= saved  # at least everything before the last checkpoint
    for record, jpeg in frames:
        assert jpeg == fake_jpeg(record.sequence, 5000)
    with wave.open(str(path / WAV)) as w:
        assert w.getnframes() == s.audio().shape[0] == s.manifest["counts"]["audio_samples"]
    assert s.manifest["counts"]["frames"] == len(frames)
    assert recover_sessions(tmp_path) == []  # idempotent


def test_free_space_guard_stops_cleanly(tmp_path: Path) -> None:
    free = {"bytes": 10 << 30}
    errors: list[str] = []
    w = SessionWriter(tmp_path, info(), checkpoint_s=0.05, stop_free_bytes=100 << 20, on_error=errors.append,
                      free=lambda _p: free["bytes"])
    w.open()
    for i in range(20):
        w.add_frame(frame(i), 0.5, i)
    assert until(lambda: w.counts.frames == 20, 5)  # written while there is room
    free["bytes"] = 50 << 20
    assert until(lambda: bool(errors), 5)  # the next check (every 0.05 s checkpoint) sees it
    assert "disk full" in errors[0]
    assert not w.add_frame(frame(99), 0.5, 99)  # refused from now on
    manifest = w.close()
    assert manifest["state"] == "complete" and "disk full" in manifest["stop_reason"]
    assert [jpeg for _, jpeg in Session.open(w.path).frames()] == [fake_jpeg(i) for i in range(20)]
    with pytest.raises(DiskFullError, match="need 100 MiB"):
        check_free_space(tmp_path, 100 << 20, free=lambda _p: 50 << 20)


def _tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True, check=False).returncode == 0


@pytest.mark.parametrize("frame_size", [5000, 20000, 60000])
def test_a_really_full_filesystem_leaves_no_corrupt_file(tmp_path: Path, frame_size: int) -> None:
    mnt = tmp_path / "small"
    if not _tmpfs(mnt, "1m"):
        pytest.skip("cannot mount a small tmpfs here (needs root); the free-space guard test covers the logic")
    try:
        errors: list[str] = []
        w = SessionWriter(mnt, info(), checkpoint_s=0.05, on_error=errors.append)
        w.open()
        for i in range(2_000_000 // frame_size):  # twice the filesystem's size
            w.add_frame(frame(i, frame_size), 0.5, i)
            w.add_audio(chunk(i))
        deadline = time.monotonic() + 5
        while not errors and time.monotonic() < deadline:
            time.sleep(0.05)
        assert errors and "disk full" in errors[0]
        w.close()
        recover_sessions(mnt)  # if even the final manifest did not fit, the next start repairs it
        s = Session.open(w.path)
        frames = list(s.frames())
        assert frames and all(jpeg == fake_jpeg(r.sequence, frame_size) for r, jpeg in frames)
        assert [r.sequence for r, _ in frames] == list(range(len(frames)))  # nothing lost in between
        assert s.manifest["counts"]["frames"] == len(frames)  # the manifest says what the files hold
        with wave.open(str(w.path / WAV)) as wav:
            assert wav.getnframes() == s.audio().shape[0] == s.manifest["counts"]["audio_samples"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_metadata_edits_wait_for_the_session_to_finish(writer: SessionWriter) -> None:
    with pytest.raises(SessionError, match="still being written"):
        update_manifest(writer.path, task="other")
    writer.close()
    assert update_manifest(writer.path, task="other", notes="good take")["task"] == "other"
    assert Session.open(writer.path).manifest["notes"] == "good take"


def test_reader_refuses_a_newer_format(tmp_path: Path) -> None:
    (tmp_path / MANIFEST).write_text(json.dumps({"format": "polyumi-session", "format_version": 99}))
    with pytest.raises(SessionError, match="newer than this reader"):
        Session.open(tmp_path)


def test_a_session_that_cannot_be_recovered_does_not_stop_the_others(tmp_path: Path) -> None:
    bad = tmp_path / "sessions" / "20261212T000000Z-bad0"
    bad.mkdir(parents=True)
    (bad / MANIFEST).write_text(json.dumps({"format": "polyumi-session", "format_version": 1, "state": "recording"}))
    good = SessionWriter(tmp_path, info("20261212T000001Z-good"), checkpoint_s=0.05)
    good.open()
    good.add_frame(frame(0), 0.5, 0)
    time.sleep(0.2)  # checkpointed; then it "crashes": the thread ends without finalizing
    good._finalize = lambda reason: good._close_files()  # type: ignore[method-assign]
    good.close()
    assert recover_sessions(tmp_path) == ["20261212T000001Z-good"]
    assert json.loads((bad / MANIFEST).read_text())["state"] == "recording"  # left for a later attempt
    assert Session.open(good.path).manifest["recovery"]["previous_state"] == "recording"


def test_sync_evidence_and_extra_files_are_in_the_manifest_with_digests(tmp_path: Path) -> None:
    import hashlib

    from polyumi.daemon.session import CHIRP_WAV

    writer = SessionWriter(tmp_path, info(), checkpoint_s=0.05)
    writer.open()
    writer.add_sync("gopro", kind="start", encoding_monotonic_ns=123)
    writer.add_sync("chirps", which="start", first_sample_ns=456)
    writer.add_sync("chirps", which="end", first_sample_ns=789)
    writer.add_file(CHIRP_WAV, b"RIFF-not-really")
    with pytest.raises(ValueError, match="sync key"):
        writer.add_sync("bogus", x=1)
    with pytest.raises(ValueError, match="file name"):
        writer.add_file("../escape.wav", b"")
    manifest = writer.close()
    path = tmp_path / "sessions" / info().session_id
    assert manifest["sync"]["gopro"] == [{"kind": "start", "encoding_monotonic_ns": 123}]
    assert [c["which"] for c in manifest["sync"]["chirps"]] == ["start", "end"]
    assert (path / CHIRP_WAV).read_bytes() == b"RIFF-not-really"
    assert manifest["files"][CHIRP_WAV] == {"size": 15, "sha256": hashlib.sha256(b"RIFF-not-really").hexdigest()}
    assert not list(path.glob(".*.tmp"))
