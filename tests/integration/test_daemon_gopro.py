"""The whole simulated gripper with its GoPro: sessions start and stop the camera, chirps land in both clocks."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from support import until

from polyumi.daemon.chirp import ChirpSpec, find_chirp
from polyumi.daemon.cli import SIM_SD_DIR, simulated_devices
from polyumi.daemon.config import DaemonConfig, with_overrides
from polyumi.daemon.errors import StateError
from polyumi.daemon.recorder import READY, Recorder
from polyumi.daemon.session import CHIRP_WAV, Session, list_sessions

GOPRO = {"reconnect_min_s": 0.2, "reconnect_max_s": 0.5, "encoding_timeout_s": 3.0}


def _config(tmp_path: Path, **gopro: Any) -> DaemonConfig:
    return with_overrides(DaemonConfig(), storage={"data_dir": tmp_path, "min_free_mb": 1, "stop_free_mb": 0},
                          camera={"warmup_s": 0.5}, gopro={**GOPRO, **gopro})


@pytest.fixture
def gripper(tmp_path: Path) -> Iterator[Recorder]:
    with simulated_devices(_config(tmp_path)) as recorder:
        recorder.start()
        try:
            yield recorder
        finally:
            recorder.shutdown()


def _record(recorder: Recorder, seconds: float) -> Session:
    assert until(lambda: recorder.state == READY, timeout=15), recorder.status()
    recorder.start_recording()
    time.sleep(seconds)
    manifest = recorder.stop_recording()
    return Session.open(recorder.config.storage.data_dir / "sessions" / manifest["session_id"])


def _pi_time_of(session: Session, sample: float) -> float:
    """Pi monotonic ns of a (fractional) sample index of the session's audio, from its period stamps."""
    periods = session.audio_periods()
    starts = np.array([p["sample"] for p in periods])
    k = int(np.searchsorted(starts, sample, side="right") - 1)
    return float(periods[k]["t_first_ns"] + (sample - starts[k]) * 1e9 / session.manifest["audio"]["sample_rate"])


def _find_near(signal: np.ndarray, rate: int, center_s: float, spec: ChirpSpec) -> float:
    """The chirp's start (seconds from the signal's start), searching ±0.5 s around `center_s`."""
    lo = max(0, int((center_s - 0.5) * rate))
    hi = min(len(signal), int((center_s + spec.duration_s + 0.5) * rate))
    match = find_chirp(signal[lo:hi], rate, spec)
    assert match is not None, f"no chirp near {center_s:.3f} s"
    return lo / rate + match.time_s


def test_a_session_records_the_gopro_and_both_chirps_on_both_clocks(gripper: Recorder, tmp_path: Path) -> None:
    session = _record(gripper, 3.0)
    m = session.manifest
    gopro, chirps = m["sync"]["gopro"], m["sync"]["chirps"]
    assert [g["kind"] for g in gopro] == ["start", "stop"]
    assert [c["which"] for c in chirps] == ["start", "end"]
    start, stop = gopro
    # Order: local streams, then the GoPro encoding, then the start chirp ... end chirp, GoPro stopped, local stop.
    assert m["start"]["monotonic_ns"] < start["shutter_on_monotonic_ns"] < start["encoding_monotonic_ns"]
    assert start["encoding_monotonic_ns"] < chirps[0]["first_sample_ns"] < chirps[1]["first_sample_ns"]
    assert chirps[1]["first_sample_ns"] < stop["shutter_off_monotonic_ns"] <= stop["stopped_monotonic_ns"]
    assert stop["stopped_monotonic_ns"] < m["stop"]["monotonic_ns"]
    assert CHIRP_WAV in m["files"] and (session.path / CHIRP_WAV).stat().st_size == m["files"][CHIRP_WAV]["size"]
    gopro_status = gripper.status().gopro
    assert gopro_status is not None and gopro_status["connected"]

    spec = ChirpSpec()
    # The Pi's air microphone heard each chirp when the playback stamp says it left the speaker.
    air = session.audio()[:, 1 - m["audio"]["contact_channel"]].astype(np.float64)
    rate = m["audio"]["sample_rate"]
    t0 = session.audio_periods()[0]["t_first_ns"]
    for chirp in chirps:
        found_s = _find_near(air, rate, (chirp["first_sample_ns"] - t0) / 1e9, spec)
        assert abs(_pi_time_of(session, found_s * rate) - chirp["first_sample_ns"]) < 1e6  # 1 ms

    # The GoPro heard them too, in its own drifting clock: the clip's audio agrees with its ground truth.
    card = tmp_path / SIM_SD_DIR / "DCIM" / "100GOPRO"
    assert until(lambda: bool(list(card.glob("GH01*.truth.json"))), timeout=10)  # written while the camera is busy
    (mp4,) = sorted(card.glob("GH01*.MP4"))
    truth = json.loads(mp4.with_suffix(".truth.json").read_text())
    assert m["start"]["monotonic_ns"] < truth["media_t0_pi_mono_ns"] < truth["stop_pi_mono_ns"] \
        < m["stop"]["monotonic_ns"]  # the Pi's streams cover the whole clip
    with av.open(str(mp4)) as container:
        stream = container.streams.audio[0]
        clip_rate = stream.rate
        clip = np.concatenate([f.to_ndarray()[0] for f in container.decode(stream)]).astype(np.float64)
    for chirp in chirps:
        predicted = (chirp["first_sample_ns"] - truth["media_t0_pi_mono_ns"]) / 1e9 * truth["clock"]["rate"]
        found = _find_near(clip, clip_rate, predicted, spec)
        assert abs(found - predicted) < 1e-3


def test_a_lost_gopro_leaves_the_local_streams_recording_and_the_gap_in_the_session(gripper: Recorder) -> None:
    camera = gripper.sim_gopro  # type: ignore[attr-defined]
    assert until(lambda: gripper.state == READY, timeout=15), gripper.status()
    sid = gripper.start_recording()
    assert until(lambda: not _starting(gripper), timeout=10)  # GoPro started and the start chirp played
    assert camera.encoding
    frames_before = gripper.status().frames
    camera.advertising = False
    camera.drop_link("out of range")
    assert until(lambda: gripper.status().degraded, timeout=3)
    status = gripper.status()
    assert status.state == "recording" and any("lost" in p for p in status.problems), status.problems
    assert until(lambda: gripper.status().frames > frames_before + 10, timeout=5)  # the local streams go on
    camera.advertising = True
    assert until(lambda: gripper.gopro is not None and gripper.gopro.connected, timeout=5)
    assert until(lambda: not gripper.status().degraded, timeout=3), gripper.status().problems
    m = gripper.stop_recording()
    kinds = [g["kind"] for g in m["sync"]["gopro"]]
    assert kinds == ["start", "lost", "reconnected", "stop"], kinds
    assert m["sync"]["gopro"][2]["encoding"] is True  # a BLE loss does not stop the camera
    assert m["session_id"] == sid and m["state"] == "complete"


def _starting(recorder: Recorder) -> bool:
    thread = recorder._sync_thread
    return thread is not None and thread.is_alive()


def test_a_camera_out_of_reach_at_stop_is_stopped_when_it_returns(gripper: Recorder) -> None:
    camera = gripper.sim_gopro  # type: ignore[attr-defined]
    assert until(lambda: gripper.state == READY, timeout=15), gripper.status()
    gripper.start_recording()
    assert until(lambda: not _starting(gripper), timeout=10) and camera.encoding
    camera.advertising = False
    camera.drop_link("out of range")
    first = gripper.stop_recording()
    assert [g["kind"] for g in first["sync"]["gopro"]][-1] == "error"  # the stop could not be sent ...
    assert camera.encoding  # ... and a BLE loss does not stop the camera
    camera.advertising = True
    assert until(lambda: not camera.encoding, timeout=10)  # the orphaned clip is stopped on reconnect
    assert until(lambda: gripper.state == READY, timeout=5), gripper.status().problems
    second = _record(gripper, 0.5)
    assert "gopro_orphan_stopped" in [e["kind"] for e in second.manifest["events"]]
    assert [g["kind"] for g in second.manifest["sync"]["gopro"]] == ["start", "stop"]
    assert until(lambda: len(camera.clips) == 2, timeout=10), camera.clips  # one clip per session, none spans both


def test_a_stop_during_a_restart_after_a_reconnect_leaves_no_clip_running(gripper: Recorder) -> None:
    camera = gripper.sim_gopro  # type: ignore[attr-defined]
    assert until(lambda: gripper.state == READY, timeout=15), gripper.status()
    gripper.start_recording()
    assert until(lambda: not _starting(gripper), timeout=10) and camera.encoding
    camera.advertising = False
    camera.drop_link("rebooted")
    camera._end_encoding(time.monotonic_ns())  # the camera rebooted: its clip ended with the link
    camera.start_delay_s = 1.0  # the restart takes a while to confirm ...
    camera.advertising = True
    assert until(lambda: gripper._gopro_restart is not None and gripper._gopro_restart.is_alive(), timeout=5)
    m = gripper.stop_recording()  # ... and the stop comes in the middle of it
    kinds = [g["kind"] for g in m["sync"]["gopro"]]
    assert kinds[:2] == ["start", "lost"] and "restart" in kinds and kinds[-1] == "stop", kinds
    assert until(lambda: not camera.encoding, timeout=10)
    assert until(lambda: gripper.state == READY, timeout=5), gripper.status().problems
    time.sleep(1.0)  # nothing left running may set a problem after the session
    assert not gripper.status().degraded and not camera.encoding


def test_a_failed_chirp_is_a_problem_and_is_in_the_session(gripper: Recorder) -> None:
    from polyumi.daemon.errors import AudioError

    assert gripper.speaker is not None
    speaker = gripper.speaker

    def broken(samples: np.ndarray) -> Any:
        raise AudioError("the output device vanished")

    speaker.play = broken  # type: ignore[method-assign]
    session = _record(gripper, 0.5)
    chirps = session.manifest["sync"]["chirps"]
    assert [c.get("error") for c in chirps] == ["the output device vanished"] * 2
    assert any("chirp" in p for p in gripper.status().problems) and gripper.status().degraded


def test_a_required_gopro_that_is_missing_keeps_the_daemon_out_of_ready(tmp_path: Path) -> None:
    with simulated_devices(_config(tmp_path)) as recorder:
        camera = recorder.sim_gopro  # type: ignore[attr-defined]
        camera.advertising = False  # switched off
        recorder.start()
        try:
            assert until(lambda: recorder.state == "degraded", timeout=15), recorder.status()
            assert any("GoPro" in p for p in recorder.status().problems)
            with pytest.raises(StateError, match="GoPro"):
                recorder.start_recording()
            camera.set_sd_state("missing")
            camera.advertising = True
            assert until(lambda: any("SD" in p for p in recorder.status().problems), timeout=10), \
                recorder.status().problems
            assert recorder.state == "degraded"
            camera.set_sd_state("ok", remaining_kb=30_000_000)
            assert until(lambda: recorder.state == READY, timeout=5), recorder.status().problems
        finally:
            recorder.shutdown()
    assert list_sessions(tmp_path) == []


def test_without_a_gopro_when_the_config_says_so(tmp_path: Path) -> None:
    with simulated_devices(_config(tmp_path, enabled=False)) as recorder:
        recorder.start()
        try:
            session = _record(recorder, 1.0)
            assert recorder.status().gopro is None
        finally:
            recorder.shutdown()
    assert "gopro" not in session.manifest["sync"]
    assert [c["which"] for c in session.manifest["sync"]["chirps"]] == ["start", "end"]
