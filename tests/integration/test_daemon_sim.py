"""The whole daemon on the simulated gripper: the real firmware over a pty, a press records a session."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from support import until as _until

from polyumi.daemon.cli import simulated_devices
from polyumi.daemon.config import DaemonConfig, with_overrides
from polyumi.daemon.recorder import READY, RECORDING
from polyumi.daemon.session import Session, list_sessions


def _config(tmp_path: Path) -> DaemonConfig:
    return with_overrides(DaemonConfig(), storage={"data_dir": tmp_path, "min_free_mb": 1, "stop_free_mb": 0},
                          camera={"warmup_s": 0.5})


def test_a_button_press_records_a_session(tmp_path: Path) -> None:
    with simulated_devices(_config(tmp_path), alsa=True) as recorder:  # the microphone through pyalsaaudio
        board = recorder.sim_board  # type: ignore[attr-defined]
        recorder.start()
        try:
            assert _until(lambda: recorder.state == READY, 10), recorder.status()
            assert _until(lambda: board.status_led() == "ready", 3)
            time.sleep(1.0)  # let the lighting loop run and the exposure lock
            board.short_press()
            assert _until(lambda: recorder.state == RECORDING, 2), recorder.status()
            assert _until(lambda: board.status_led() == "recording", 2)
            time.sleep(5.5)
            board.short_press()
            assert _until(lambda: recorder.state == READY, 10), recorder.status()
        finally:
            recorder.shutdown()
    (session,) = list_sessions(tmp_path)
    assert session.state == "complete" and session.manifest["versions"]["mcu_firmware"] == "0.1.0"
    assert session.manifest["devices"]["audio"] == "AlsaAudioSource"  # through ALSA's file plugin
    records = session.frame_records()
    t = np.array([r.sensor_ns for r in records])
    steps = np.diff(t) / 50_000_000  # sensor periods between recorded frames: 1, or more where one was lost
    assert np.all(steps == np.round(steps)) and np.all(steps >= 1), np.unique(steps)  # paced at 20 fps
    first_5s = t[t < t[0] + 5_000_000_000]
    assert abs((first_5s[-1] - first_5s[0]) // 50_000_000 + 1 - 100) <= 1  # 100 sensor periods in 5 s
    # The simulated sensor, like libcamera, loses a frame only when its thread is 4 frames late (a loaded
    # machine); a recorder that took every other frame would lose ~50 here.
    lost = int(np.sum(steps - 1))
    assert lost <= 5 and len(first_5s) >= 95, (lost, len(first_5s))
    assert all(r.led_duty is not None for r in records)  # every frame knows the duty that lit it
    periods = session.audio_periods()
    starts = np.array([p["t_first_ns"] for p in periods])
    assert np.all(np.diff(starts) > 0)
    audio = session.audio()
    first_sample = np.array([p["sample"] for p in periods])
    assert first_sample[-1] + periods[-1]["frames"] == audio.shape[0]
    # Each period is stamped when it was read, so one late read moves its stamp: fit all of them.
    rate = float(np.polyfit((starts - starts[0]) / 1e9, first_sample, 1)[0])
    assert abs(rate - 16000) <= 80, rate  # 16,000 samples per second +-0.5 %
    assert session.contact_audio().std() > 1  # the contact channel carries signal
    kinds = [e["kind"] for e in session.manifest["events"]]
    assert "button" in kinds and "stop" in kinds and "state" in kinds
    assert any(e["kind"] == "led" and e["shown"] == "recording" for e in session.manifest["events"])
    # One press, one measured start (button event -> first frame written). The 100 ms target is a
    # speed figure, measured by bench/bench_daemon.py: a loaded CI machine took 128 ms once.
    (latency,) = recorder.start_latencies_ns
    assert latency > 0


def test_status_and_api_methods(tmp_path: Path) -> None:
    with simulated_devices(_config(tmp_path)) as recorder:  # the in-process microphone
        recorder.start()
        try:
            assert _until(lambda: recorder.state == READY, 10)
            recorder.set_next(kind="calibration", task="width sweep")
            sid = recorder.start_recording()
            assert _until(lambda: recorder.status().frames > 10, 5)
            s = recorder.status()
            assert s.state == RECORDING and s.session_id == sid and s.frames > 10
            assert s.mcu_link and s.led_duty is not None
            # led_state is what the MCU's 1 Hz heartbeat last reported it shows
            assert _until(lambda: recorder.status().led_state == "recording", 2.5), recorder.status()
            assert recorder.alive()  # what the systemd watchdog is fed on
            recorder.stop_recording()
            recorder.press("long")  # discards (marks) the last session
            assert _until(lambda: recorder.state == READY, 5)
        finally:
            recorder.shutdown()
    session = Session.open(tmp_path / "sessions" / sid)
    assert session.manifest["devices"]["audio"] == "SimAudioSource"
    assert session.manifest["kind"] == "calibration" and session.manifest["task"] == "width sweep"
    assert session.manifest["discarded"] is True


def _daemon(data: Path, *extra: str) -> subprocess.Popen[str]:
    args = extra or ("--port", "0")
    cmd = [sys.executable, "-m", "polyumi", "daemon", "run", "--sim", "--data-dir", str(data), *args]
    return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            bufsize=1)


def test_sigkill_mid_recording_then_restart_recovers(tmp_path: Path) -> None:
    proc = _daemon(tmp_path)
    assert proc.stdin is not None and proc.stdout is not None
    try:
        assert "daemon" in proc.stdout.readline()
        proc.stdin.write("start\n")
        proc.stdin.flush()
        assert proc.stdout.readline().startswith("recording ")

        def checkpointed() -> bool:  # what the checkpoints (1 s) have made durable so far
            try:
                (folder,) = (tmp_path / "sessions").iterdir()
                counts = json.loads((folder / "manifest.json").read_text())["counts"]
            except (OSError, ValueError, KeyError):
                return False
            return bool(counts["frames"] >= 20 and counts["audio_samples"] > 16000)

        assert _until(checkpointed, 15)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.stdin.close()
        proc.stdout.close()
    (folder,) = (tmp_path / "sessions").iterdir()
    assert json.loads((folder / "manifest.json").read_text())["state"] == "recording"
    restart = subprocess.run([sys.executable, "-m", "polyumi", "daemon", "run", "--sim", "--data-dir", str(tmp_path),
                              "--duration", "1", "--port", "0"],
                             capture_output=True, text=True, timeout=60, check=False)
    assert restart.returncode == 0, restart.stderr
    s = Session.open(folder)
    assert s.state == "recovered"
    assert s.manifest["counts"]["frames"] >= 20 and len(s.frame_records()) == s.manifest["counts"]["frames"]
    assert s.audio().shape[0] == s.manifest["counts"]["audio_samples"] > 16000


def test_sigterm_finalizes_the_recording(tmp_path: Path) -> None:
    proc = _daemon(tmp_path)
    assert proc.stdin is not None and proc.stdout is not None
    try:
        proc.stdout.readline()
        proc.stdin.write("start\n")
        proc.stdin.flush()
        proc.stdout.readline()
        time.sleep(1.5)
        proc.terminate()
        assert proc.wait(timeout=30) == 0
    finally:
        proc.stdin.close()
        proc.stdout.close()
    (session,) = list_sessions(tmp_path)
    assert session.state == "complete" and session.manifest["stop_reason"] == "daemon shutting down"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _state(base: str, token: str) -> str:
    """The daemon's state as `GET /api/status` reports it."""
    import urllib.request

    req = urllib.request.Request(f"{base}/api/status", headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return str(json.loads(r.read())["state"])


def _post(url: str, body: dict[str, object] | None, token: str | None) -> tuple[int, dict[str, object]]:
    import urllib.error
    import urllib.request

    headers = {"Content-Type": "application/json"}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=json.dumps(body).encode() if body is not None else None, method="POST",
                                 headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        with e:  # it holds the connection until closed
            return e.code, json.loads(e.read())


def test_sim_button_over_http(tmp_path: Path) -> None:
    from polyumi.daemon.web.auth import ensure_token

    token = ensure_token(tmp_path)  # made now, the daemon finds it in the state and keeps it
    port = _free_port()
    proc = _daemon(tmp_path, "--port", str(port))
    assert proc.stdout is not None and proc.stdin is not None
    try:
        while not proc.stdout.readline().startswith("daemon "):  # after the status page's address: settled
            pass
        base = f"http://127.0.0.1:{port}"
        assert _post(f"{base}/api/sim/button", {"press": "short"}, None)[0] == 401  # no token: refused
        assert _post(f"{base}/api/sim/button", {"press": "short"}, "wrong-token-0123456789")[0] == 401
        assert _post(f"{base}/api/sim/button", {"press": "sideways"}, token)[0] == 422  # bad input: a clear 4xx
        assert _post(f"{base}/api/monitor", {"enabled": True}, token) == (200, {"monitor": True})  # live headphones
        assert _post(f"{base}/api/sim/button", {"press": "short"}, token) == (200, {"pressed": "short"})
        assert _until(lambda: _state(base, token) == "recording", 10)  # the press is handled off-thread
        time.sleep(1.0)
        assert _post(f"{base}/api/sim/button", {"press": "short"}, token)[0] == 200
        assert _until(lambda: _state(base, token) == "ready", 15)
        assert _post(f"{base}/api/recording/stop", None, token)[0] == 409  # nothing is recording any more
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        proc.stdin.close()
        proc.stdout.close()
    (session,) = list_sessions(tmp_path)
    assert session.state == "complete" and session.manifest["counts"]["frames"] >= 30


def test_the_quick_start_demo(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "polyumi", "daemon", "run", "--sim", "--demo", "--port", "0",
                           "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "the status LED shows recording" in proc.stdout and "demo: saved" in proc.stdout
    (session,) = list_sessions(tmp_path)
    # 5 s between the presses, plus the end chirp and the GoPro stop before the local streams stop
    assert session.state == "complete" and 95 <= session.manifest["counts"]["frames"] <= 140
