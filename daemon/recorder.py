"""The recorder: the daemon's state machine, driven by the MCU's button and by method calls.

    booting -> ready -> recording -> finalizing -> ready
                 \\-> degraded (MCU link lost, disk low, ...) <-/      error (a device failed)

The wrist GoPro and the sync chirps (docs/daemon-gopro.md, docs/sync-chirps.md): a session starts
its local streams at once, then, on a helper thread, sets the GoPro's clock, starts its shutter,
waits for "encoding" and plays the start chirp. Stopping plays the end chirp and stops the GoPro
before the local streams stop, so the Pi's streams cover the whole clip. A GoPro lost mid-session
leaves the local streams recording; the gap is in the session's `sync.gopro` evidence.

The camera and the microphone run from start-up to shutdown, so a recording begins with the next
frame after the button event (no device start-up on the critical path), and the MCU's lighting
loop always has measurements. Every transition is logged, shown on the status LED through the MCU,
stored in the session's event log, and visible in `status()`, which the web layer reads.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from polyumi import __version__
from polyumi.daemon import session as session_format
from polyumi.daemon.config import SESSION_KINDS, DaemonConfig
from polyumi.daemon.devices.audio import AudioChunk, AudioSource
from polyumi.daemon.devices.battery import Battery
from polyumi.daemon.devices.camera import TactileCamera, TactileFrame
from polyumi.daemon.devices.mcu import ButtonEvent, LightingReport, LinkChange, McuHeartbeat, McuLink, McuLog
from polyumi.daemon.devices.speaker import Speaker
from polyumi.daemon.errors import DaemonError, DiskFullError, GoProError, StateError
from polyumi.daemon.gopro.link import GoProLink
from polyumi.daemon.quality import AudioChecker, FrameChecker
from polyumi.firmware import FIRMWARE_VERSION, wire
from polyumi.firmware.lighting import LightingConfig

logger = logging.getLogger(__name__)

BOOTING, READY, RECORDING, FINALIZING, DEGRADED, ERROR = (
    "booting", "ready", "recording", "finalizing", "degraded", "error")
LED_FOR_STATE = {
    BOOTING: wire.STATE_BOOTING, READY: wire.STATE_READY, RECORDING: wire.STATE_RECORDING,
    FINALIZING: wire.STATE_SAVING, DEGRADED: wire.STATE_WARNING, ERROR: wire.STATE_ERROR,
}
DEVICE_DEAD_S = 5.0  # a stream silent this long means its device failed: the error state
LIGHTING_MODES = {"off": wire.LIGHTING_OFF, "fixed": wire.LIGHTING_FIXED, "closed_loop": wire.LIGHTING_CLOSED_LOOP}


@dataclass(frozen=True)
class RecorderStatus:
    """Everything the status page shows; a snapshot, safe to read from any thread."""

    state: str
    since_utc: str
    problems: tuple[str, ...]  # why the state is degraded or error
    warnings: tuple[str, ...]  # live data-quality warnings of the current recording
    session_id: str | None
    elapsed_s: float
    frames: int
    dropped_frames: int
    audio_samples: int
    audio_overruns: int
    audio_level_dbfs: dict[str, float]  # "contact" and "air" (if captured), of the latest period
    audio_clipping: bool
    mcu_link: bool
    mcu_firmware: str | None
    led_state: str | None  # what the MCU reports its LED shows
    led_duty: float | None
    reference_brightness: float | None
    brightness_setpoint: float
    free_bytes: int | None
    next_kind: str
    next_task: str
    last_session: str | None
    gopro: dict[str, Any] | None  # GoProStatus.to_dict(), None when sessions are recorded without one
    degraded: bool  # something is wrong (see problems), also while recording
    battery: dict[str, Any] | None  # {"percent", "charging"} from the power manager, None when unknown
    minutes_left: float | None  # of recording, at the measured data rate, before the disk stop threshold
    start_blocked: str | None  # why a start would be refused now (None: it would start, or it is recording)


    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return asdict(self)


@dataclass
class _Lighting:
    """Which LED duty lit which frame: the MCU's reports with their application times.

    Written by the MCU thread and read by the camera thread, hence the lock.
    """

    reports: collections.deque[tuple[int, float, int]] = field(default_factory=lambda: collections.deque(maxlen=64))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, applied_host_ns: int, duty: float, frame_id: int) -> None:
        with self.lock:
            self.reports.append((applied_host_ns, duty, frame_id))

    def lit(self, exposure_start_ns: int) -> tuple[float | None, int | None]:
        """The duty applied last before this exposure started, and the frame id it answered."""
        with self.lock:
            reports = tuple(self.reports)
        for applied, duty, frame_id in reversed(reports):
            if applied <= exposure_start_ns:
                return duty, frame_id
        return None, None


class Recorder:
    """Owns the devices and the state machine; the web layer calls its methods."""

    def __init__(self, config: DaemonConfig, mcu: McuLink | None, camera: TactileCamera, audio: AudioSource,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 free: Callable[..., int] = session_format.free_bytes,
                 gopro: GoProLink | None = None, speaker: Speaker | None = None,
                 battery: Battery | None = None) -> None:
        self.config = config
        self.mcu = mcu
        self.camera = camera
        self.audio = audio
        self.gopro = gopro
        self.speaker = speaker
        self.battery = battery
        self._sync_thread: threading.Thread | None = None
        self._gopro_session: str | None = None  # the session that wants the GoPro encoding
        self._gopro_lock = threading.Lock()  # one GoPro begin or end at a time (start, restart, stop)
        self._gopro_restart: threading.Thread | None = None
        self._orphan_stopper: threading.Thread | None = None
        self._pending_events: list[tuple[str, dict[str, Any]]] = []  # for the next session's log
        self._chirp_samples: np.ndarray | None = None
        self._chirp_file_for: str | None = None
        self._audio_end_ns = 0  # capture time just past the last audio sample delivered
        self._measured_rate: float | None = None  # bytes/s the last session wrote
        self._clock = clock_ns
        self._free = free
        self._lock = threading.RLock()
        self._state = BOOTING
        self._since = session_format.utc_now()
        self._problems: dict[str, str] = {}
        self._writer: session_format.SessionWriter | None = None
        self._record_start_ns = 0
        self._next_kind = config.session.kind
        self._next_task = config.session.task
        self._last_session: str | None = None
        self._lighting = _Lighting()
        self._frame_checker = FrameChecker(config.camera.fps, config.checks)
        self._audio_checker = AudioChecker(config.audio, config.checks)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._firmware: str | None = None
        self._last_heartbeat: McuHeartbeat | None = None
        self._last_ref: float | None = None
        self._last_duty: float | None = None
        self._free_now: int | None = None
        self.latest_jpeg: bytes | None = None  # for the preview; never blocks the recording
        self._audio_listeners: tuple[Callable[[AudioChunk], None], ...] = ()  # live audio taps (web API)
        self._listeners_lock = threading.Lock()  # not `_lock`: a stop may hold that while it finalizes
        # CPU the daemon spends in the device threads' callbacks (one counter per thread: no races)
        self.frame_callback_cpu_ns = 0
        self.audio_callback_cpu_ns = 0
        self.start_latencies_ns: list[int] = []  # button event received -> first frame written
        self._latency_origin_ns: int | None = None
        self.on_transition: Callable[[str, str], None] | None = None
        self._housekeeping_at = time.monotonic()

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Recover crashed sessions, open the devices, start streaming; state becomes ready."""
        data_dir = self.config.storage.data_dir
        data_dir.mkdir(parents=True, exist_ok=True)
        for sid in session_format.recover_sessions(data_dir):
            logger.warning("session %s was recovered after an unclean stop", sid)
        from polyumi.daemon.web.export import finish_pending_prunes

        finish_pending_prunes(data_dir)  # a prune a crash interrupted: finished if logged, else put back
        self._apply_lighting()
        self.camera.open()
        self.audio.open()
        self.camera.start(self._on_frame)
        self.audio.start(self._on_audio)
        self.audio.set_monitor(self.config.audio.monitor)
        self._start_sync_devices()
        if self.battery is not None:
            self.battery.start()
        if self.mcu is not None:
            t = threading.Thread(target=self._mcu_loop, name="recorder-mcu", daemon=True)
            t.start()
            self._threads.append(t)
        else:
            self._problems["mcu"] = "no MCU link"
        t = threading.Thread(target=self._housekeeping, name="recorder-housekeeping", daemon=True)
        t.start()
        self._threads.append(t)
        self._refresh_state()

    def shutdown(self) -> None:
        """Finalize a recording in progress, then stop the devices (SIGTERM path)."""
        if self.state == RECORDING:
            self.stop_recording(reason="daemon shutting down")
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        if self.gopro is not None:
            self.gopro.close()
        if self.speaker is not None:
            self.speaker.close()
        if self.battery is not None:
            self.battery.stop()
        self.camera.stop()
        self.audio.stop()
        self.camera.close()
        self.audio.close()

    # -- the state machine -------------------------------------------------------------------
    @property
    def state(self) -> str:
        """The current state name."""
        return self._state

    def _set_state(self, state: str, why: str) -> None:
        with self._lock:
            old = self._state
            if old == state:
                return
            self._state = state
            self._since = session_format.utc_now()
            logger.info("state %s -> %s (%s)", old, state, why)
            if self._writer is not None:
                self._writer.add_event("state", old=old, new=state, why=why)
            if self.mcu is not None:
                try:
                    self.mcu.set_status(LED_FOR_STATE[state])
                except DaemonError as exc:
                    logger.warning("cannot show %s on the status LED: %s", state, exc)
            if self.on_transition is not None:
                self.on_transition(old, state)

    def _refresh_state(self, finalized: bool = False) -> None:
        """Outside a recording, the state follows the problems: ready, degraded or error."""
        with self._lock:
            if self._state == RECORDING or (self._state == FINALIZING and not finalized):
                return
            if "device" in self._problems:
                self._set_state(ERROR, self._problems["device"])
            elif self._problems:
                self._set_state(DEGRADED, "; ".join(self._problems.values()))
            else:
                self._set_state(READY, "all devices running")

    def _set_problem(self, key: str, text: str | None) -> None:
        with self._lock:
            if text is None:
                if self._problems.pop(key, None) is not None:
                    logger.info("resolved: %s", key)
            elif self._problems.get(key) != text:
                self._problems[key] = text
                logger.warning("problem: %s", text)
                if self._writer is not None:
                    self._writer.add_event("warning", source=key, message=text)
        self._refresh_state()

    def start_recording(self, kind: str | None = None, task: str | None = None, source: str = "api") -> str:
        """Start a new session now; returns its id. Raises StateError or DiskFullError."""
        with self._lock:
            refusal = self._start_refusal()
            if refusal is not None:
                raise StateError(refusal)
            kind = kind or self._next_kind
            if kind not in SESSION_KINDS:
                raise StateError(f"unknown session kind {kind!r}; expected one of {', '.join(SESSION_KINDS)}")
            storage = self.config.storage
            try:
                self._free_now = session_format.check_free_space(storage.data_dir, storage.min_free_mb << 20,
                                                                 self._free)
            except DiskFullError as exc:
                self._set_problem("disk", str(exc))
                raise
            info = session_format.SessionInfo(
                session_id=session_format.new_session_id(), kind=kind, task=self._next_task if task is None else task,
                gripper=self.config.session.gripper or socket.gethostname(), config=self.config.to_dict(),
                versions=self._versions(), devices=self._devices(), audio_channels=self.config.audio.channels,
                audio_rate=self.config.audio.sample_rate, contact_channel=self.config.audio.contact_channel)
            writer = session_format.SessionWriter(
                storage.data_dir, info, storage.checkpoint_s, storage.stop_free_mb << 20,
                on_error=self._on_writer_error, free=self._free, clock_ns=self._clock)
            writer.open()
            self._frame_checker.reset()
            self._audio_checker.reset()
            self._record_start_ns = self._clock()
            self._writer = writer
            writer.add_event("start", source=source, session_kind=kind, task=info.task)
            while self._pending_events:  # what happened between sessions (an orphaned GoPro clip stopped)
                event_kind, details = self._pending_events.pop(0)
                writer.add_event(event_kind, **details)
            if self.gopro is not None and self.config.gopro.enabled:
                self._gopro_session = info.session_id
            self._set_state(RECORDING, f"started by {source}")
            self._sync_thread = threading.Thread(target=self._begin_sync, args=(writer,), name="recorder-sync-start",
                                                 daemon=True)
            self._sync_thread.start()
            return info.session_id

    def _start_refusal(self, disk: bool = False) -> str | None:
        """Why a start would be refused now (plain words), or None; `disk`: also by the last free-space reading.

        `start_recording` measures the space itself (and raises DiskFullError), so only the status asks for it.
        """
        if self._state in (RECORDING, FINALIZING, BOOTING, ERROR):
            return f"cannot start a recording while {self._state}" + (
                f": {self._problems['device']}" if self._state == ERROR and "device" in self._problems else "")
        if "gopro" in self._problems:
            return (f"cannot start a recording: {self._problems['gopro']} (set [gopro] required = false to record "
                    "without it)")
        storage = self.config.storage
        if disk and self._free_now is not None and self._free_now < storage.min_free_mb << 20:
            return f"cannot start a recording: only {self._free_now >> 20} MiB free (needs {storage.min_free_mb} MiB)"
        return None

    def stop_recording(self, reason: str = "stopped", source: str = "api") -> dict[str, Any]:
        """Stop and finalize the current session; returns its manifest."""
        with self._lock:
            writer = self._writer
            if writer is None or self._state != RECORDING:
                raise StateError(f"no recording to stop (state {self._state})")
            writer.add_event("stop", source=source, reason=reason)
            self._set_state(FINALIZING, reason)
        try:
            self._end_sync(writer)  # the local streams keep recording until the GoPro has stopped
        finally:
            with self._lock:
                self._writer = None
        writer.counts.dropped_frames = self._frame_checker.dropped
        try:
            manifest = writer.close(reason)
        finally:  # even if finalizing failed, the recorder must be able to record again
            self._last_session = writer.info.session_id
            self._refresh_state(finalized=True)
        return manifest

    def toggle(self, source: str) -> None:
        """What a short press does: start when idle, stop when recording."""
        try:
            if self.state == RECORDING:
                self.stop_recording(source=source)
            else:
                self.start_recording(source=source)
        except DaemonError as exc:
            logger.warning("%s press ignored: %s", source, exc)

    def discard_last(self, source: str) -> str | None:
        """What a long press does: stop a running recording, then mark the last session discarded.

        Nothing is deleted (data is never lost on a button press); sync and datasets skip it.
        """
        if self.state == RECORDING:
            self.stop_recording(reason="discarded by long press", source=source)
        last = self._last_session
        if last is None:
            return None
        session_format.update_manifest(self.config.storage.data_dir / session_format.SESSIONS_DIR / last,
                                       discarded=True)
        logger.info("session %s marked discarded (%s)", last, source)
        return last

    def set_next(self, kind: str | None = None, task: str | None = None) -> None:
        """Kind and task label of the next session."""
        if kind is not None:
            if kind not in SESSION_KINDS:
                raise StateError(f"unknown session kind {kind!r}; expected one of {', '.join(SESSION_KINDS)}")
            self._next_kind = kind
        if task is not None:
            self._next_task = task

    # -- streams (device threads) ------------------------------------------------------------
    def _on_frame(self, frame: TactileFrame) -> None:
        t_cpu = time.thread_time_ns()
        try:
            self._handle_frame(frame)
        finally:
            self.frame_callback_cpu_ns += time.thread_time_ns() - t_cpu

    def _handle_frame(self, frame: TactileFrame) -> None:
        self.latest_jpeg = frame.jpeg
        self._last_ref = frame.reference_brightness
        if self.mcu is not None:
            with contextlib.suppress(DaemonError):  # link down: the MCU holds or falls back on its own
                self.mcu.send_brightness(frame.sequence, frame.reference_brightness)
        writer = self._writer
        warnings = self._frame_checker.frame(frame, recording=writer is not None)
        if writer is None:
            return
        for w in warnings:
            writer.add_event("warning", source="tactile", message=w)
        duty, lit_by = self._lighting.lit(frame.sensor_timestamp_ns)
        writer.add_frame(frame, duty, lit_by)
        origin = self._latency_origin_ns
        if origin is not None and writer.first_frame_ns is not None:
            self.start_latencies_ns.append(writer.first_frame_ns - origin)
            self._latency_origin_ns = None

    def add_audio_listener(self, listener: Callable[[AudioChunk], None]) -> Callable[[], None]:
        """Also hand every captured period to `listener` (on the capture thread: it must not block);
        the returned function removes it. The device is opened once, whoever listens."""
        with self._listeners_lock:
            self._audio_listeners = (*self._audio_listeners, listener)

        def remove() -> None:
            with self._listeners_lock:
                self._audio_listeners = tuple(x for x in self._audio_listeners if x is not listener)

        return remove

    def _on_audio(self, chunk: AudioChunk) -> None:
        t_cpu = time.thread_time_ns()
        try:
            self._handle_audio(chunk)
            for listener in self._audio_listeners:  # a tuple swapped whole: no lock on the capture thread
                try:
                    listener(chunk)
                except Exception:  # a listener never disturbs the capture
                    logger.exception("audio listener failed")
        finally:
            self.audio_callback_cpu_ns += time.thread_time_ns() - t_cpu

    def _handle_audio(self, chunk: AudioChunk) -> None:
        self._audio_end_ns = chunk.first_sample_ns + len(chunk.samples) * 1_000_000_000 // self.config.audio.sample_rate
        writer = self._writer
        warnings = self._audio_checker.chunk(chunk)
        if chunk.overrun_before:
            logger.warning("audio overrun before period %d (t=%d ns)", chunk.sequence, chunk.first_sample_ns)
        if writer is None:
            return
        if chunk.overrun_before:
            writer.add_event("audio_overrun", period=chunk.sequence, t_first_ns=chunk.first_sample_ns)
        for w in warnings:
            writer.add_event("warning", source="audio", message=w)
        writer.add_audio(chunk)

    def _on_writer_error(self, message: str) -> None:
        # On the writer thread: stop from another thread so the writer can finalize.
        def stop() -> None:
            with contextlib.suppress(StateError):
                self.stop_recording(reason=message, source="disk")
            self._set_problem("disk", message)

        threading.Thread(target=stop, name="recorder-disk-stop", daemon=True).start()

    # -- GoPro and chirps ----------------------------------------------------------------------
    def _start_sync_devices(self) -> None:
        gopro_cfg = self.config.gopro
        if self.gopro is not None:
            self.gopro.on_event = self._on_gopro_event
            self.gopro.start()
            problem = self._gopro_problem()
            if problem is not None:  # until the housekeeping sees it connected: not ready, not flickering
                self._problems["gopro"] = problem
        elif gopro_cfg.enabled and gopro_cfg.required:
            self._problems["gopro"] = "no GoPro paired: run `polyumi gopro pair` (or set [gopro] enabled = false)"
        if self.speaker is not None and self.config.chirp.enabled:
            from polyumi.daemon.chirp import ChirpSpec, chirp

            try:
                self.speaker.open()
                self._chirp_samples = chirp(ChirpSpec(), self.speaker.rate)
            except DaemonError as exc:
                logger.warning("sync chirps disabled: %s", exc)
                self._problems["chirp"] = f"sync chirps unavailable: {exc}"

    def _gopro_problem(self) -> str | None:
        cfg = self.config.gopro
        if not cfg.enabled:
            return None
        if self.gopro is None:
            return self._problems.get("gopro") if cfg.required else None
        status = self.gopro.status()
        if status.connected and status.encoding and self._gopro_session is None:
            self._stop_orphan_clip()
            return "the GoPro is still recording a clip no session started: stopping it"
        return self.gopro.problem() if cfg.required else None

    def _begin_sync(self, writer: session_format.SessionWriter) -> None:
        """On a helper thread after the local streams started: GoPro clock and shutter, then the start chirp."""
        if self.gopro is not None and self.config.gopro.enabled:
            self._gopro_begin(writer, "start")
        self._play_chirp(writer, "start")

    def _gopro_begin(self, writer: session_format.SessionWriter, kind: str) -> None:
        """Start the GoPro for this session (also after a reconnect); one begin or end at a time."""
        assert self.gopro is not None
        sid = writer.info.session_id
        with self._gopro_lock:
            if self._gopro_session != sid:  # the session ended meanwhile: nothing to start
                return
            try:
                evidence = self.gopro.begin()
            except GoProError as exc:
                logger.warning("GoPro did not start recording: %s", exc)
                writer.add_event("gopro_error", phase=kind, message=str(exc))
                writer.add_sync("gopro", kind="error", phase=kind, message=str(exc), monotonic_ns=self._clock(),
                                partial=exc.evidence or {})
                self._set_problem("gopro_session", f"GoPro is not recording this session: {exc}")
                return
            writer.add_event("gopro_recording", phase=kind, encoding_monotonic_ns=evidence["encoding_monotonic_ns"])
            writer.add_sync("gopro", kind=kind, **evidence)
            self._set_problem("gopro_session", None)

    def _end_sync(self, writer: session_format.SessionWriter) -> None:
        """End chirp, then stop the GoPro, while the local streams still record."""
        s = self.config.gopro
        thread = self._sync_thread
        if thread is not None:
            thread.join(timeout=s.command_timeout_s * 2 + s.encoding_timeout_s + 4.0)
        self._play_chirp(writer, "end")
        with self._lock:
            self._gopro_session = None  # a restart still waiting for the lock will not start
        if self.gopro is not None and self.config.gopro.enabled:
            with self._gopro_lock:  # after a restart in progress, so its clip is stopped too
                if self.gopro.connected:
                    try:
                        evidence = self.gopro.end()
                        writer.add_sync("gopro", kind="stop", **evidence)
                        writer.add_event("gopro_stopped", stopped_monotonic_ns=evidence["stopped_monotonic_ns"])
                    except GoProError as exc:
                        logger.warning("GoPro did not stop cleanly: %s", exc)
                        writer.add_event("gopro_error", phase="stop", message=str(exc))
                        writer.add_sync("gopro", kind="error", phase="stop", message=str(exc),
                                        monotonic_ns=self._clock(), partial=exc.evidence or {})
                else:
                    writer.add_sync("gopro", kind="error", phase="stop", message="GoPro not connected at stop",
                                    monotonic_ns=self._clock(), partial={})
                    logger.warning("GoPro not connected at stop: it is stopped when it reconnects")
        self._set_problem("gopro_session", None)

    def _stop_orphan_clip(self) -> None:
        """Stop a clip that no session owns (the camera was out of reach when its session stopped)."""
        if self.gopro is None or (self._orphan_stopper is not None and self._orphan_stopper.is_alive()):
            return
        gopro = self.gopro

        def stop() -> None:
            with self._gopro_lock:
                if self._gopro_session is not None or not gopro.status().encoding:
                    return
                try:
                    evidence = gopro.end()
                except GoProError as exc:
                    logger.warning("could not stop the GoPro's orphaned clip: %s", exc)
                    return
            logger.warning("stopped a GoPro clip that was still recording after its session ended")
            self._pending_events.append(("gopro_orphan_stopped", evidence))

        self._orphan_stopper = threading.Thread(target=stop, name="recorder-gopro-orphan", daemon=True)
        self._orphan_stopper.start()

    def _play_chirp(self, writer: session_format.SessionWriter, which: str) -> None:
        samples = self._chirp_samples
        if self.speaker is None or samples is None:
            return
        self.audio.mute_monitor(True)  # the chirp owns the output; see docs/sync-chirps.md
        try:
            stamp = self.speaker.play(samples)
        except DaemonError as exc:
            logger.warning("the %s chirp was not played: %s", which, exc)
            writer.add_event("chirp_error", which=which, message=str(exc))
            writer.add_sync("chirps", which=which, error=str(exc), requested_ns=self._clock())
            self._set_problem("chirp", f"the {which} sync chirp failed ({exc}): this session cannot be aligned to "
                                       "the GoPro to the millisecond")
            return
        finally:
            self.audio.mute_monitor(False)
        self._set_problem("chirp", None)
        if self._chirp_file_for != writer.info.session_id:  # the waveform once per session, as played
            self._chirp_file_for = writer.info.session_id
            pcm = np.clip(np.round(samples * 32767), -32768, 32767).astype("<i2").tobytes()
            writer.add_file(session_format.CHIRP_WAV, session_format.wav_header(1, stamp.rate, len(pcm)) + pcm)
        writer.add_sync("chirps", which=which, **asdict(stamp))
        writer.add_event("chirp", which=which, first_sample_ns=stamp.first_sample_ns, method=stamp.method)
        # The capture lags the speaker by a period or more: keep recording until the chirp is in the session.
        end_ns = stamp.first_sample_ns + stamp.frames * 1_000_000_000 // stamp.rate + 50_000_000
        deadline = time.monotonic() + 2.0
        while self._audio_end_ns < end_ns and time.monotonic() < deadline:
            time.sleep(0.01)

    def _on_gopro_event(self, kind: str, details: dict[str, Any]) -> None:
        """From the GoPro link's event thread: log it in the session; restart the camera after a reconnect."""
        writer = self._writer
        if writer is None:
            return
        writer.add_event(kind, **details)
        if self._gopro_session != writer.info.session_id:
            return
        if kind == "gopro_disconnected":
            writer.add_sync("gopro", kind="lost", monotonic_ns=self._clock(), reason=details.get("reason"))
            self._set_problem("gopro_session", f"GoPro lost during the session: {details.get('reason')}")
        elif kind == "gopro_connected":
            writer.add_sync("gopro", kind="reconnected", monotonic_ns=self._clock(), encoding=details.get("encoding"))
            if not details.get("encoding"):  # BLE loss need not stop the camera; if it did, start it again
                self._gopro_restart = threading.Thread(target=self._gopro_begin, args=(writer, "restart"),
                                                       name="recorder-gopro-restart", daemon=True)
                self._gopro_restart.start()
            else:
                self._set_problem("gopro_session", None)
        elif kind == "gopro_encoding" and details.get("encoding") is False:
            writer.add_sync("gopro", kind="stopped_by_camera", monotonic_ns=self._clock())
            self._set_problem("gopro_session", "the GoPro stopped recording on its own (SD card full or removed?)")

    # -- MCU ---------------------------------------------------------------------------------
    def _apply_lighting(self) -> None:
        if self.mcu is None:
            return
        lit = self.config.lighting
        self.mcu.session.set_lighting(LightingConfig(
            mode=LIGHTING_MODES[lit.mode], fixed_duty=lit.fixed_duty, setpoint=lit.setpoint,
            safe_duty=lit.safe_duty, duty_min=lit.duty_min, duty_max=lit.duty_max, kp=lit.kp, ki=lit.ki,
            slew_per_s=lit.slew_per_s))

    def _mcu_loop(self) -> None:
        assert self.mcu is not None
        mcu = self.mcu
        self._on_link(mcu.session.link_up, "" if mcu.session.link_up else "no handshake yet")
        while not self._stop.is_set():
            event = mcu.next_event(timeout=0.1)
            if event is None:
                continue
            try:
                self._on_mcu_event(mcu, event)
            except Exception:  # one bad event must not silence the button for good
                logger.exception("handling %s failed", type(event).__name__)

    def _on_mcu_event(self, mcu: McuLink, event: object) -> None:
        if isinstance(event, ButtonEvent):
            self._on_button(event)
        elif isinstance(event, LightingReport):
            applied = mcu.session.mcu_clock.to_host(event.applied_at_us)
            at_ns = int(applied * 1e9) if applied is not None else int(event.received_at * 1e9)
            self._last_duty = event.duty / 65535
            self._lighting.add(at_ns, self._last_duty, event.frame_id)
        elif isinstance(event, McuHeartbeat):
            previous = self._last_heartbeat
            self._last_heartbeat = event
            writer = self._writer
            if writer is not None and (previous is None or previous.displayed_state != event.displayed_state):
                writer.add_event("led", shown=event.displayed_state, duty=round(event.duty / 65535, 4))
        elif isinstance(event, LinkChange):
            self._on_link(event.up, event.reason)
        elif isinstance(event, McuLog) and self._writer is not None:
            self._writer.add_event("mcu_log", level=event.level, text=event.text)

    def _on_link(self, up: bool, reason: str = "") -> None:
        if up and self.mcu is not None and self.mcu.session.info is not None:
            v = self.mcu.session.info.firmware_version
            self._firmware = ".".join(map(str, v))
            if v != FIRMWARE_VERSION:
                logger.warning("MCU runs firmware %s, this daemon ships %s: reflash with `polyumi firmware flash`",
                               self._firmware, ".".join(map(str, FIRMWARE_VERSION)))
            self.mcu.set_status(LED_FOR_STATE[self._state])
        if self._writer is not None:
            self._writer.add_event("mcu_link", up=up, reason=reason)
        self._set_problem("mcu", None if up else f"MCU link lost: {reason or 'no handshake'}")

    def _on_button(self, event: ButtonEvent) -> None:
        logger.info("button: %s press", event.kind)
        details = {"press": event.kind, "mcu_us": event.pressed_at_us, "duration_us": event.duration_us}
        if self._writer is not None:
            self._writer.add_event("button", **details)
        if event.kind == "short":
            starting = self.state != RECORDING
            self.toggle("button")
            writer = self._writer
            if starting and writer is not None:  # the press that started it belongs to the new session
                writer.add_event("button", **details)
                self._latency_origin_ns = int(event.received_at * 1e9)
        elif event.kind == "long":
            self.discard_last("button")

    def press(self, kind: str) -> None:
        """A simulated button press (sim mode's `POST /api/sim/button`, the console)."""
        if kind not in ("short", "long"):
            raise StateError(f"press must be 'short' or 'long', got {kind!r}")
        self._on_button(ButtonEvent(kind, 0, 0, None, time.monotonic()))

    # -- housekeeping ------------------------------------------------------------------------
    def _device_failure(self, now_ns: int) -> str | None:
        """Why a device has failed for good (the error state), or None."""
        error = getattr(self.audio, "error", None)
        if error is not None:
            return f"audio capture failed: {error}"
        silent_s = self._frame_checker.silent_for_s(now_ns)
        if silent_s is not None and silent_s > DEVICE_DEAD_S:
            return f"the tactile camera has delivered no frame for {silent_s:.0f} s"
        silent_s = self._audio_checker.silent_for_s(now_ns)
        if silent_s is not None and silent_s > DEVICE_DEAD_S:
            return f"the microphone has delivered no audio for {silent_s:.0f} s"
        return None

    def set_monitor(self, enabled: bool) -> None:
        """Switch live headphone monitoring of the contact channel."""
        self.audio.set_monitor(enabled)
        logger.info("live monitoring %s", "on" if enabled else "off")

    def alive(self, within_s: float = 5.0) -> bool:
        """True while the housekeeping loop keeps turning (what the systemd watchdog is fed on)."""
        return time.monotonic() - self._housekeeping_at < within_s

    def _housekeeping(self) -> None:
        while not self._stop.wait(0.5):
            self._housekeeping_at = time.monotonic()
            storage = self.config.storage
            try:
                self._free_now = self._free(storage.data_dir)
            except OSError:
                self._free_now = None
            if self._free_now is not None and self.state != RECORDING:
                low = self._free_now < storage.min_free_mb << 20
                self._set_problem("disk", f"disk low: {self._free_now >> 20} MiB free" if low else None)
            writer = self._writer
            now = self._clock()
            for w in self._frame_checker.stalled(now) + self._audio_checker.stalled(now):
                if writer is not None:
                    writer.add_event("warning", source="stream", message=w)
            self._set_problem("device", self._device_failure(now))
            if self.state not in (RECORDING, FINALIZING):
                self._set_problem("gopro", self._gopro_problem())
            if writer is not None:
                writer.counts.dropped_frames = self._frame_checker.dropped
                if writer.backlog() > 200:  # several seconds of data waiting: the disk is too slow
                    self._set_problem("writer", f"the session writer is {writer.backlog()} items behind")
                else:
                    self._set_problem("writer", None)

    # -- status ------------------------------------------------------------------------------
    def status(self) -> RecorderStatus:
        """A snapshot for the status page and the API."""
        with self._lock:
            writer = self._writer
            hb = self._last_heartbeat
            counts = writer.counts if writer is not None else None
            return RecorderStatus(
                state=self._state, since_utc=self._since, problems=tuple(self._problems.values()),
                warnings=tuple(self._frame_checker.warnings + self._audio_checker.warnings),
                session_id=writer.info.session_id if writer is not None else None,
                elapsed_s=(self._clock() - self._record_start_ns) / 1e9 if writer is not None else 0.0,
                frames=counts.frames if counts else 0, dropped_frames=self._frame_checker.dropped if counts else 0,
                audio_samples=counts.audio_samples if counts else 0,
                audio_overruns=getattr(self.audio, "overruns", 0),
                audio_level_dbfs=dict(self._audio_checker.levels_dbfs),
                audio_clipping=self._audio_checker.clipping,
                mcu_link=self.mcu is not None and self.mcu.session.link_up, mcu_firmware=self._firmware,
                led_state=hb.displayed_state if hb is not None else None,
                led_duty=self._last_duty, reference_brightness=self._last_ref,
                brightness_setpoint=self.config.lighting.setpoint, free_bytes=self._free_now,
                next_kind=self._next_kind, next_task=self._next_task, last_session=self._last_session,
                gopro=self.gopro.status().to_dict() if self.gopro is not None else None,
                degraded=bool(self._problems),
                battery=self._battery_dict(), minutes_left=self._minutes_left(writer),
                start_blocked=None if self._state == RECORDING else self._start_refusal(disk=True),
            )

    def _battery_dict(self) -> dict[str, Any] | None:
        reading = self.battery.reading() if self.battery is not None else None
        return None if reading is None else {"percent": round(reading.percent, 1), "charging": reading.charging}

    def data_rate_bps(self, writer: session_format.SessionWriter | None = None) -> float | None:
        """Bytes per second a session writes: measured while recording, else estimated from the streams."""
        if writer is not None:
            elapsed = (self._clock() - self._record_start_ns) / 1e9
            if elapsed > 5:
                self._measured_rate = writer.bytes_written / elapsed
        if self._measured_rate:
            return self._measured_rate
        jpeg = self.latest_jpeg
        if jpeg is None:
            return None
        audio = self.config.audio
        return (len(jpeg) + 160) * self.config.camera.fps + audio.sample_rate * audio.channels * 2 + 50 * 100

    def _minutes_left(self, writer: session_format.SessionWriter | None) -> float | None:
        rate, free = self.data_rate_bps(writer), self._free_now
        if not rate or free is None:
            return None
        return max(0.0, (free - (self.config.storage.stop_free_mb << 20)) / rate / 60)

    def _versions(self) -> dict[str, Any]:
        fw = self.mcu.session.info.firmware_version if self.mcu is not None and self.mcu.session.info else None
        return {"polyumi": __version__, "mcu_firmware": ".".join(map(str, fw)) if fw else None,
                "numpy": np.__version__}

    def _devices(self) -> dict[str, Any]:
        info = self.mcu.session.info if self.mcu is not None else None
        return {"mcu_board_id": info.board_id if info else None, "camera": type(self.camera).__name__,
                "audio": type(self.audio).__name__, "host": socket.gethostname()}
