"""The live streams: server-sent events (status, sessions), the multipart tactile preview and live audio.

All are async generators that poll what the recorder already holds (`status()`, the latest
JPEG, the audio periods its capture callback hands on) at a low rate: the recording threads never
wait for a client, nothing is decoded or encoded, and ten clients cost ten cheap polls. The status
snapshot and the sessions listing are shared between clients (one computation per period, whoever
asks first), and blocking calls run in worker threads so the event loop stays free. A stream ends
within one poll period when its client goes away (Starlette cancels it) or when the server stops
(`StreamControl.stopping`).
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import anyio
import anyio.to_thread

from polyumi.daemon.devices.audio import AudioChunk
from polyumi.daemon.recorder import Recorder
from polyumi.daemon.web.sessions import SessionIndex, finite, list_signature

logger = logging.getLogger(__name__)

TICK_S = 0.25  # the event stream's poll period: at most 4 status events per second
STATUS_EVERY_S = 5.0  # a status event at least this often, changed or not
SESSIONS_EVERY_S = 1.0  # how often the sessions listing is looked at
PING_EVERY_S = 15.0
BOUNDARY = "frame"
AUDIO_QUEUE_S = 1.0  # live audio a slow client may fall behind by before its oldest periods are dropped
AUDIO_POLL_S = 0.01


def status_dict(recorder: Recorder) -> dict[str, Any]:
    """`Recorder.status()` as JSON-ready data."""
    result: dict[str, Any] = finite(recorder.status().to_dict())
    return result


class StreamControl:
    """Tells every open stream to end: the server is stopping.

    uvicorn waits for open responses before it exits, and these never end by themselves, so
    `ApiServer` attaches its server here and the streams watch its `should_exit`.
    """

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._servers: list[Any] = []

    def attach(self, server: Any) -> None:
        """Watch a uvicorn.Server's `should_exit`."""
        self._servers.append(server)

    def stop(self) -> None:
        """End the streams now."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """True once the streams must end."""
        return self._stop.is_set() or any(getattr(s, "should_exit", False) for s in self._servers)


class _Shared:
    """One value per period for every client: the first asker after it expires recomputes it."""

    def __init__(self, compute: Callable[[], Any], max_age_s: float) -> None:
        self._compute = compute
        self._max_age_s = max_age_s
        self._lock = threading.Lock()
        self._value: tuple[float, Any] | None = None

    def get(self) -> Any:
        with self._lock:
            value = self._value
            if value is not None and time.monotonic() - value[0] < self._max_age_s:
                return value[1]
            fresh = self._compute()
            self._value = (time.monotonic(), fresh)
            return fresh


def _event(name: str, data: Any) -> bytes:
    """One event; the data is valid JSON (no NaN or Infinity, which `json.dumps` writes by default)."""
    return f"event: {name}\ndata: {json.dumps(finite(data), separators=(',', ':'), allow_nan=False)}\n\n".encode()


class AudioClient:
    """One live-audio client's bounded queue of s16le mono periods, filled on the capture thread.

    The capture thread only appends (never waits); when the client falls `AUDIO_QUEUE_S` behind, the
    oldest period is dropped and counted, so a slow client loses audio instead of stalling the capture.
    """

    def __init__(self, channel: int, periods: int) -> None:
        self.channel = channel
        self.queue: collections.deque[bytes] = collections.deque(maxlen=max(periods, 2))
        self.dropped = 0  # periods lost to a slow client

    def __call__(self, chunk: AudioChunk) -> None:
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append(chunk.samples[:, self.channel].astype("<i2").tobytes())

    def drain(self) -> bytes:
        parts = []
        while self.queue:
            parts.append(self.queue.popleft())
        return b"".join(parts)


class Streams:
    """The generators behind `GET /api/events`, `GET /api/preview` and `GET /api/audio/live` for one recorder."""

    def __init__(self, recorder: Recorder, index: SessionIndex, control: StreamControl, preview_fps: float) -> None:
        self.recorder = recorder
        self.index = index
        self.control = control
        self.preview_period_s = 1.0 / preview_fps
        self._status = _Shared(lambda: status_dict(recorder), TICK_S * 0.8)
        self._sessions = _Shared(index.list, SESSIONS_EVERY_S * 0.8)
        self.open_streams = 0  # for tests and the benchmark

    async def _sleep(self, seconds: float) -> bool:
        """Sleep in short steps; False as soon as the server is stopping."""
        deadline = time.monotonic() + seconds
        while not self.control.stopping:
            left = deadline - time.monotonic()
            if left <= 0:
                return True
            await anyio.sleep(min(left, TICK_S))
        return False

    async def events(self) -> AsyncIterator[bytes]:
        """`event: status` on change (at most 4/s, at least every 5 s), `event: sessions` on change, pings."""
        self.open_streams += 1
        try:
            last_status: dict[str, Any] | None = None
            status_at = sessions_at = 0.0
            ping_at = time.monotonic()
            last_list: list[tuple[Any, ...]] | None = None
            while not self.control.stopping:
                now = time.monotonic()
                status = await anyio.to_thread.run_sync(self._status.get)
                if status != last_status or now - status_at >= STATUS_EVERY_S:
                    yield _event("status", status)
                    last_status, status_at = status, now
                if now - sessions_at >= SESSIONS_EVERY_S:
                    sessions_at = now
                    listing = await anyio.to_thread.run_sync(self._sessions.get)
                    signature = list_signature(listing)
                    if signature != last_list:
                        yield _event("sessions", {"sessions": listing})
                        last_list = signature
                if now - ping_at >= PING_EVERY_S:
                    yield b": ping\n\n"
                    ping_at = now
                if not await self._sleep(TICK_S):
                    break
        finally:
            self.open_streams -= 1

    async def preview(self, fps: float | None = None) -> AsyncIterator[bytes]:
        """The latest tactile JPEG as multipart parts, each new frame once, at most `fps` (default
        `preview_fps`) a second."""
        period_s = self.preview_period_s if fps is None else 1.0 / fps
        self.open_streams += 1
        try:
            sent: bytes | None = None
            while not self.control.stopping:
                jpeg = self.recorder.latest_jpeg  # a reference: nothing is copied, decoded or encoded
                if jpeg is not None and jpeg is not sent:
                    yield (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n"
                           .encode() + jpeg + b"\r\n")
                    sent = jpeg
                if not await self._sleep(period_s):
                    break
        finally:
            self.open_streams -= 1

    async def audio_live(self) -> AsyncIterator[bytes]:
        """The contact channel as raw s16le mono PCM at the capture rate, from the periods captured after the
        client connected. It taps the recorder's capture callback (the device is opened once); each client has
        its own bounded queue (`AudioClient`)."""
        audio = self.recorder.config.audio
        client = AudioClient(audio.contact_channel, math.ceil(AUDIO_QUEUE_S * 1000 / audio.period_ms))
        remove = self.recorder.add_audio_listener(client)
        self.open_streams += 1
        try:
            while not self.control.stopping:
                data = client.drain()
                if data:
                    yield data
                await anyio.sleep(AUDIO_POLL_S)
        finally:
            remove()
            self.open_streams -= 1
            if client.dropped:
                logger.info("live audio client fell behind: %d periods dropped", client.dropped)
