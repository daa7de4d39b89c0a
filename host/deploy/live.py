"""The real gripper's sensors for `polyumi deploy --robot fr3`: wrist camera, tactile preview, contact audio.

`LiveSensors` implements `types.Sensors` from three background readers, each keeping only what the 10 Hz loop
needs, so a slow or dead stream never blocks the robot loop:

* `WristCamera`: `cv2.VideoCapture` on a device index, a device path or a URL (the GoPro Hero 12 in webcam
  mode and HDMI capture cards are UVC devices); the newest frame, BGR → RGB. A video file is replayed at its
  own frame rate, looping (desk tests).
* `TactileStream`: the gripper daemon's `GET /api/preview` (multipart JPEG, `Authorization: Bearer TOKEN`,
  docs/web-api.md), decoded with OpenCV; the newest frame.
* `AudioStream`: the daemon's `GET /api/audio/live` (raw s16le mono PCM of the contact channel); a bounded
  ring of float32 samples at 16 kHz, drained by each `read()`.

The HTTP readers reconnect with a backoff after any error (daemon restarted, Wi-Fi gap), except a refused
token (401/429): retrying would only lock this address out (the daemon throttles failed tokens). A stream with
no new data for more than `stale_s` (0.5 s) is stale: `ages()` gives every stream's age, `stale()` the stale
ones, and `read()` logs a warning when a stream goes stale (again every 5 s while it stays so) and when it
recovers. Frames are never invented: a stale stream repeats its last frame (black before the first).
"""

from __future__ import annotations

import contextlib
import http.client
import logging
import math
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from polyumi.host.deploy.types import SensorFrame
from polyumi.host.errors import DeployError

logger = logging.getLogger(__name__)

__all__ = ["AUDIO_RATE", "AudioStream", "LiveSensors", "TactileStream", "WristCamera", "parse_source"]

AUDIO_RATE = 16_000  # what the policy hears (features: the last 0.5 s at 16 kHz)
STALE_S = 0.5
WARN_EVERY_S = 5.0
READ_TIMEOUT_S = 2.0  # an HTTP stream silent this long is reconnected
BACKOFF_S = (0.2, 2.0)  # first and longest wait between reconnections
WRIST_SIZE = (320, 240)  # the black frame before the first one (the sim's sizes)
TACTILE_SIZE = (288, 162)
MAX_PART_BYTES = 8 << 20


def parse_source(source: str | int) -> str | int:
    """A camera source as OpenCV takes it: '0' → device index 0; a path or URL stays a string."""
    if isinstance(source, int):
        return source
    text = source.strip()
    return int(text) if text.isdigit() else text


class Capture(Protocol):
    """What `WristCamera` uses of `cv2.VideoCapture` (tests pass a fake)."""

    def isOpened(self) -> bool: ...  # noqa: N802 (OpenCV's names)

    def read(self) -> tuple[bool, Any]: ...

    def get(self, prop: int) -> float: ...

    def set(self, prop: int, value: float) -> bool: ...

    def release(self) -> None: ...


class _Reader:
    """A daemon thread that keeps the newest data and the time it came (monotonic)."""

    name = "stream"

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.last_t: float | None = None  # when the newest data came
        self.error: str | None = None  # the last failure, for the logs and `start` timeouts
        self.fatal = False  # gave up (a refused token): no more retries
        self.connects = 0  # successful (re)connections

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"live-{self.name}", daemon=True)
        self._thread.start()

    def age(self) -> float:
        """Seconds since the newest data (inf before the first)."""
        last = self.last_t
        return math.inf if last is None else max(self.clock() - last, 0.0)

    def close(self) -> None:
        self._stop.set()
        self._interrupt()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=3.0)

    def _interrupt(self) -> None:
        """Unblock the thread's current read (closes its connection)."""

    def _run(self) -> None:
        backoff = BACKOFF_S[0]
        while not self._stop.is_set():
            try:
                if self._session():
                    backoff = BACKOFF_S[0]
            except _Refused as exc:
                self.error, self.fatal = str(exc), True
                logger.error("%s: %s; not retrying", self.name, exc)
                return
            except Exception as exc:  # any failure: reconnect (the stream's age shows the gap)
                if not self._stop.is_set():
                    message = f"{type(exc).__name__}: {exc}"
                    if message != self.error:
                        logger.warning("%s: %s; reconnecting", self.name, message)
                    self.error = message
            if self._stop.wait(backoff):
                return
            backoff = min(backoff * 2, BACKOFF_S[1])

    def _session(self) -> bool:
        """One connection until it fails or closes; True when it delivered data."""
        raise NotImplementedError


class _Refused(Exception):
    """The daemon refused the token: retrying would only count against the throttle."""


class WristCamera(_Reader):
    """The wrist view from `cv2.VideoCapture(source)`: the newest frame, RGB; reopened after failures."""

    name = "wrist"

    def __init__(self, source: str | int, *, size: tuple[int, int] | None = None,
                 capture: Callable[[str | int], Capture] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
        self.source = parse_source(source)
        self.size = size  # (width, height) to resize to, or None: as captured
        self._capture = capture
        self._frame: np.ndarray | None = None
        self.frames = 0
        self.is_file = isinstance(self.source, str) and Path(self.source).is_file()

    def latest(self) -> np.ndarray | None:
        with self._lock:
            return self._frame

    def _open(self) -> Capture:
        import cv2

        cap: Capture = self._capture(self.source) if self._capture is not None else cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise OSError(f"cannot open the wrist camera {self.source!r} (device index, /dev/videoN or URL)")
        if not self.is_file:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # the newest frame, not a queue of old ones
        return cap

    def _session(self) -> bool:
        import cv2

        cap = self._open()
        self.connects += 1
        fps = cap.get(cv2.CAP_PROP_FPS) if self.is_file else 0.0
        period = 1.0 / fps if fps and math.isfinite(fps) and fps > 0 else 0.0
        got = False
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    if self.is_file and got:
                        return True  # the end of the file: replay it
                    raise OSError(f"the wrist camera {self.source!r} delivered no frame")
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                if self.size is not None and (rgb.shape[1], rgb.shape[0]) != self.size:
                    rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
                with self._lock:
                    self._frame = rgb
                    self.last_t = self.clock()
                self.frames += 1
                got = True
                if period:  # a file: at its own rate, not as fast as it decodes
                    next_t += period
                    if self._stop.wait(max(next_t - time.monotonic(), 0.0)):
                        break
            return got
        finally:
            cap.release()


class _DaemonStream(_Reader):
    """A long GET on the gripper daemon with the Bearer token."""

    path = "/"

    def __init__(self, base_url: str, token: str, *, timeout_s: float = READ_TIMEOUT_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(clock)
        url = urllib.parse.urlsplit(base_url if "//" in base_url else f"http://{base_url}")
        if url.scheme not in ("http", "https") or not url.hostname:
            raise DeployError(f"--gripper: expected the daemon's base URL such as http://gripper.local:8080, "
                              f"got {base_url!r}")
        self.scheme, self.host = url.scheme, url.hostname
        self.port = url.port or (443 if url.scheme == "https" else 80)
        self.prefix = url.path.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        self._conn: http.client.HTTPConnection | None = None

    @property
    def url(self) -> str:
        return f"{self.scheme}://{self.host}:{self.port}{self.prefix}{self.path}"

    def _interrupt(self) -> None:
        conn = self._conn
        if conn is not None:
            sock = conn.sock
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)

    def _get(self, conn: http.client.HTTPConnection) -> http.client.HTTPResponse:
        conn.request("GET", self.prefix + self.path, headers={"Authorization": f"Bearer {self.token}"})
        resp = conn.getresponse()
        if resp.status != 200:
            body = resp.read(2000).decode("utf-8", "replace")
            resp.close()
            if resp.status in (401, 429):
                raise _Refused(f"{self.url}: {resp.status} {body} (check --gripper-token: `polyumi daemon token` "
                               "on the gripper shows it)")
            raise OSError(f"{self.url}: {resp.status} {body}")
        self.connects += 1
        self.error = None
        return resp

    def _session(self) -> bool:
        cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
        conn = cls(self.host, self.port, timeout=self.timeout_s)
        self._conn = conn
        try:
            resp = self._get(conn)
            try:
                return self._consume(resp)
            finally:
                resp.close()
        finally:
            self._conn = None
            conn.close()

    def _consume(self, resp: http.client.HTTPResponse) -> bool:
        raise NotImplementedError


class TactileStream(_DaemonStream):
    """The tactile camera from the daemon's multipart JPEG preview: the newest decoded frame, RGB.

    It asks for `fps` frames a second (`?fps=`, at most the daemon's 10), whatever the gripper's `preview_fps`
    for the phone, so a frame is at most 0.1 s old when the 10 Hz loop reads it.
    """

    name = "tactile"
    path = "/api/preview"

    def __init__(self, base_url: str, token: str, *, fps: float = 10.0, **kwargs: Any) -> None:
        super().__init__(base_url, token, **kwargs)
        if not (math.isfinite(fps) and 0.2 <= fps <= 10):
            raise DeployError(f"tactile fps: expected 0.2..10 frames per second, got {fps}")
        self.path = f"/api/preview?fps={fps:g}"
        self._frame: np.ndarray | None = None
        self.frames = 0
        self.bad_parts = 0

    def latest(self) -> np.ndarray | None:
        with self._lock:
            return self._frame

    def _consume(self, resp: http.client.HTTPResponse) -> bool:
        import cv2

        got = False
        while not self._stop.is_set():
            line = resp.readline(1024)
            if not line:
                return got  # the server ended the stream
            if not line.startswith(b"--"):
                continue  # the CRLF after a part, or preamble
            length = None
            while True:  # the part's headers
                header = resp.readline(1024)
                if not header:
                    return got
                if header in (b"\r\n", b"\n"):
                    break
                name, _, value = header.decode("latin-1").partition(":")
                if name.strip().lower() == "content-length":
                    length = int(value.strip())
            if length is None or not 0 < length <= MAX_PART_BYTES:
                raise OSError(f"{self.url}: a part without a usable Content-Length ({length})")
            jpeg = resp.read(length)
            if len(jpeg) < length:
                return got
            bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                self.bad_parts += 1
                logger.debug("tactile: a part that is not a JPEG (%d bytes)", length)
                continue
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            with self._lock:
                self._frame = rgb
                self.last_t = self.clock()
            self.frames += 1
            got = True
        return got


class AudioStream(_DaemonStream):
    """The contact audio from the daemon's `GET /api/audio/live`: a bounded ring of float32 samples at 16 kHz.

    `drain()` returns everything since the previous call (at most `ring_s`; older samples are dropped and
    counted in `dropped`). A daemon capturing at another rate is resampled linearly to 16 kHz.
    """

    name = "audio"
    path = "/api/audio/live"

    def __init__(self, base_url: str, token: str, *, ring_s: float = 2.0, **kwargs: Any) -> None:
        super().__init__(base_url, token, **kwargs)
        self.capacity = round(ring_s * AUDIO_RATE)
        self._ring = np.zeros(self.capacity, np.float32)
        self._count = 0  # samples held (the newest `_count` ending at `_end`)
        self._end = 0
        self.samples = 0  # received in all (at 16 kHz)
        self.dropped = 0
        self.rate = AUDIO_RATE

    def _push(self, x: np.ndarray) -> None:
        n = len(x)
        if n == 0:
            return
        with self._lock:
            if n >= self.capacity:
                self.dropped += self._count + n - self.capacity
                self._ring[:] = x[-self.capacity:]
                self._end, self._count = 0, self.capacity
            else:
                first = min(n, self.capacity - self._end)
                self._ring[self._end:self._end + first] = x[:first]
                self._ring[:n - first] = x[first:]
                self._end = (self._end + n) % self.capacity
                overflow = self._count + n - self.capacity
                if overflow > 0:
                    self.dropped += overflow
                self._count = min(self._count + n, self.capacity)
            self.samples += n
            self.last_t = self.clock()

    def drain(self) -> np.ndarray:
        """The samples since the previous drain, oldest first (float32 in [-1, 1])."""
        with self._lock:
            n, self._count = self._count, 0
            start = (self._end - n) % self.capacity
            if start + n <= self.capacity:
                return self._ring[start:start + n].copy()
            return np.concatenate([self._ring[start:], self._ring[:self._end]])

    def _consume(self, resp: http.client.HTTPResponse) -> bool:
        rate = int(resp.getheader("X-Sample-Rate") or AUDIO_RATE)
        if resp.getheader("X-Sample-Format", "s16le") != "s16le" or rate <= 0:
            raise _Refused(f"{self.url}: unexpected audio format {resp.getheader('X-Sample-Format')} at {rate} Hz")
        if rate != self.rate:
            logger.warning("audio: the gripper captures at %d Hz; resampling to %d Hz", rate, AUDIO_RATE)
            self.rate = rate
        got = False
        rest = b""
        carry = np.zeros(0, np.float32)
        while not self._stop.is_set():
            data = resp.read1(8192)
            if not data:
                return got
            data = rest + data
            usable = len(data) & ~1
            rest = data[usable:]
            x = np.frombuffer(data[:usable], "<i2").astype(np.float32) / 32768.0
            if rate != AUDIO_RATE:  # linear, per block (a sample of look-behind keeps it continuous)
                x = np.concatenate([carry, x])
                carry = x[-1:]
                n_out = int(len(x) * AUDIO_RATE / rate)
                x = np.interp(np.arange(n_out) * rate / AUDIO_RATE, np.arange(len(x)), x).astype(np.float32)
            self._push(x)
            got = True
        return got


class LiveSensors:
    """`types.Sensors` for the lab: the wrist camera and the gripper daemon's tactile preview and live audio.

    Use `LiveSensors.open(...)` (starts the readers and waits for the first data of each), or build the three
    readers yourself and call `start()`. `clock` is the robot's clock (`Arm.now`), stamped on each frame.
    """

    def __init__(self, wrist: WristCamera, tactile: TactileStream, audio: AudioStream, *,
                 clock: Callable[[], float] = time.monotonic, stale_s: float = STALE_S) -> None:
        if not (math.isfinite(stale_s) and stale_s > 0):
            raise DeployError(f"stale_s: expected > 0 s, got {stale_s}")
        self.wrist, self.tactile, self.audio = wrist, tactile, audio
        self.clock = clock
        self.stale_s = stale_s
        self._stale_since: dict[str, float] = {}
        self._warned_at: dict[str, float] = {}
        self._black_wrist = np.zeros((WRIST_SIZE[1], WRIST_SIZE[0], 3), np.uint8)
        self._black_tactile = np.zeros((TACTILE_SIZE[1], TACTILE_SIZE[0], 3), np.uint8)
        self._started = False

    @classmethod
    def open(cls, wrist_source: str | int, gripper_url: str, token: str, *,
             clock: Callable[[], float] = time.monotonic, stale_s: float = STALE_S, ready_timeout_s: float = 5.0,
             wrist_size: tuple[int, int] | None = None) -> LiveSensors:
        """Start the three readers and wait until each delivered data (DeployError naming the missing ones)."""
        if not token:
            raise DeployError("--gripper-token: the daemon's API token is needed (`polyumi daemon token`)")
        sensors = cls(WristCamera(wrist_source, size=wrist_size), TactileStream(gripper_url, token),
                      AudioStream(gripper_url, token), clock=clock, stale_s=stale_s)
        sensors.start()
        try:
            sensors.wait_ready(ready_timeout_s)
        except BaseException:
            sensors.close()
            raise
        return sensors

    def start(self) -> None:
        if not self._started:
            self._started = True
            for reader in self._readers():
                reader.start()

    def _readers(self) -> tuple[_Reader, ...]:
        return self.wrist, self.tactile, self.audio

    def wait_ready(self, timeout_s: float) -> None:
        """Block until every stream delivered data; DeployError with each missing stream's last error."""
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [r for r in self._readers() if r.last_t is None]
            if not missing:
                return
            if time.monotonic() > deadline or any(r.fatal for r in missing):
                why = "; ".join(f"{r.name}: {r.error or 'no data yet'}" for r in missing)
                raise DeployError(f"the gripper's live sensors did not start within {timeout_s:.0f} s: {why}")
            time.sleep(0.02)

    def ages(self) -> dict[str, float]:
        """Seconds since each stream's newest data ('wrist', 'tactile', 'audio'; inf before the first)."""
        return {r.name: r.age() for r in self._readers()}

    def stale(self) -> list[str]:
        """The streams with no new data for more than `stale_s`."""
        return [name for name, age in self.ages().items() if age > self.stale_s]

    def read(self) -> SensorFrame:
        """The newest wrist and tactile frames (repeated while a stream is stale) and the audio since the last
        read; stale streams are logged."""
        self._check_stale()
        wrist = self.wrist.latest()
        tactile = self.tactile.latest()
        return SensorFrame(t=self.clock(), wrist=self._black_wrist if wrist is None else wrist,
                           tactile=self._black_tactile if tactile is None else tactile, audio=self.audio.drain())

    def _check_stale(self) -> None:
        now = time.monotonic()
        for name, age in self.ages().items():
            if age > self.stale_s:
                self._stale_since.setdefault(name, now)
                if now - self._warned_at.get(name, -math.inf) >= WARN_EVERY_S:
                    self._warned_at[name] = now
                    reader = {r.name: r for r in self._readers()}[name]
                    hint = " (the daemon's [web] preview_fps should be 10)" if name == "tactile" else ""
                    logger.warning("live %s stream stale: no data for %s s%s%s", name,
                                   "ever" if math.isinf(age) else f"{age:.2f}",
                                   f"; last error: {reader.error}" if reader.error else "", hint)
            elif name in self._stale_since:
                gap = now - self._stale_since.pop(name)
                self._warned_at.pop(name, None)
                logger.info("live %s stream back after %.1f s", name, gap)

    def close(self) -> None:
        for reader in self._readers():
            reader.close()

    def __enter__(self) -> LiveSensors:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
