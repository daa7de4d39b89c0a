"""Where the robot loop gets its chunks: a policy in this process or the inference server over TCP.

Both implement `ChunkSource`: `submit(obs)` returns at once with a Future, so the loop keeps the arm tracking
(`arm.wait_until(..., until=future.done)`) while the policy runs; one request is in flight at a time.

* `InProcessSource(policy)`: the policy in one worker thread (the scripted experts, a checkpoint on this
  machine's GPU, the tests).
* `InferenceClient("tcp://HOST:PORT")`: `polyumi serve` on the GPU machine. A broken connection is
  reopened with exponential backoff (`retries` attempts per request); a reply that does not come within
  `timeout_s` is an InferenceError (the connection is dropped, so a late reply cannot be mistaken for the next
  one); when the retries are spent, ServerUnavailable. Round-trip and server timings are recorded per request.

Usage:
    source = InferenceClient("tcp://gpu-box:8765", timeout_s=1.0)
    future = source.submit(observation)      # concurrent.futures.Future[np.ndarray] of shape (16, 10)
    chunk = future.result()                  # or InferenceError / ServerUnavailable
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import socket
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable
from urllib.parse import urlsplit

import numpy as np

from polyumi.host.deploy import wire
from polyumi.host.deploy.types import Policy
from polyumi.host.errors import InferenceError, ServerUnavailable
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, RawObservation, resize_image
from polyumi.learning.errors import LearningError

logger = logging.getLogger(__name__)

__all__ = ["ChunkSource", "InProcessSource", "InferenceClient", "RequestTiming", "check_chunk", "parse_url"]

DEFAULT_PORT = 8765


@runtime_checkable
class ChunkSource(Protocol):
    """Asynchronous action chunks for observations (see the module docstring)."""

    def submit(self, obs: RawObservation) -> Future[np.ndarray]:
        """Start predicting the (16, 10) float32 chunk for `obs`; the Future raises InferenceError on failure."""
        ...

    def health(self) -> dict[str, Any]:
        """What the policy side reports (at least "ok"; the server adds policy, device, step, uptime, served)."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode (reseeds the policy's sampling)."""
        ...

    def close(self) -> None:
        """Stop the worker and release the connection; idempotent."""
        ...


def check_chunk(chunk: Any, horizon: int = ACTION_HORIZON) -> np.ndarray:
    """The chunk as a (horizon, 10) float32 array; InferenceError for a wrong shape or non-finite values."""
    try:
        a = np.asarray(chunk, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise InferenceError(f"chunk: not a numeric array ({exc})") from exc
    if a.shape != (horizon, ACTION_DIM):
        raise InferenceError(f"chunk: expected shape ({horizon}, {ACTION_DIM}), got {a.shape}")
    if not np.isfinite(a).all():
        raise InferenceError("chunk: non-finite values")
    return a


@dataclass(frozen=True)
class RequestTiming:
    """One predict round trip (ms). server_ms: receipt to reply on the server; inference_ms: the policy alone;
    network_ms: round trip minus server time (transfer, encoding, queueing)."""

    rtt_ms: float
    server_ms: float
    inference_ms: float
    network_ms: float
    request_bytes: int


class InProcessSource:
    """A policy run in one worker thread of this process."""

    def __init__(self, policy: Policy, horizon: int = ACTION_HORIZON) -> None:
        self.policy = policy
        self.horizon = horizon
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._served = 0
        self._started = time.monotonic()
        self.inference_ms: deque[float] = deque(maxlen=1000)

    def _predict(self, obs: RawObservation) -> np.ndarray:
        t0 = time.perf_counter()
        try:
            out = self.policy.predict(obs)
        except InferenceError:
            raise
        except Exception as exc:  # a policy's own failure reaches the loop as the documented error
            raise InferenceError(f"{type(self.policy).__name__}.predict failed: {exc}") from exc
        chunk = check_chunk(out, self.horizon)
        self.inference_ms.append((time.perf_counter() - t0) * 1e3)
        self._served += 1
        return chunk

    def submit(self, obs: RawObservation) -> Future[np.ndarray]:
        return self._pool.submit(self._predict, obs)

    def health(self) -> dict[str, Any]:
        return {"ok": True, "mode": "in-process", "policy": type(self.policy).__name__, "served": self._served,
                "uptime_s": time.monotonic() - self._started}

    def reset(self, seed: int | None = None) -> None:
        self._pool.submit(self.policy.reset, seed).result()  # after any prediction in flight

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def parse_url(url: str) -> tuple[str, int]:
    """(host, port) of `tcp://HOST:PORT` (the port defaults to 8765); InferenceError otherwise."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError as exc:
        raise InferenceError(f"server URL {url!r}: bad port ({exc})") from exc
    if parts.scheme != "tcp" or not parts.hostname or parts.path not in ("", "/"):
        raise InferenceError(f"server URL {url!r}: expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:{DEFAULT_PORT}")
    return parts.hostname, DEFAULT_PORT if port is None else port


class InferenceClient:
    """A ChunkSource backed by `polyumi serve` (see the module docstring).

    timeout_s: the longest wait for one reply (and for a connection to open). retries: reconnection attempts
    per request after a broken connection, waiting backoff_s, 2·backoff_s, … (at most backoff_max_s) between
    them. connect=True opens the connection now (ServerUnavailable if the server is not there).

    resize_images: shrink the camera frames to the policy's image size (from the server's health) with
    `features.resize_image` before sending. Exact — the policy's own resize of an already-resized frame is the
    identity — and it keeps a request small: four 2.7K / 1.2 MP frames are ~30 MB raw, ~0.6 MB at 224².
    """

    def __init__(self, url: str, timeout_s: float = 2.0, retries: int = 5, *, backoff_s: float = 0.05,
                 backoff_max_s: float = 1.0, max_frame: int = wire.MAX_FRAME, connect: bool = False,
                 horizon: int = ACTION_HORIZON, resize_images: bool = True) -> None:
        if timeout_s <= 0 or retries < 0 or backoff_s < 0 or backoff_max_s < backoff_s:
            raise InferenceError(f"InferenceClient: expected timeout_s > 0, retries >= 0 and 0 <= backoff_s <= "
                                 f"backoff_max_s, got {timeout_s}, {retries}, {backoff_s}, {backoff_max_s}")
        self.url = url
        self.address = parse_url(url)
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self.max_frame = max_frame
        self.horizon = horizon
        self.resize_images = resize_images
        self._image_size: int | None = None
        self._asked_size = not resize_images
        self._sock: socket.socket | None = None
        self._ids = itertools.count(1)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference-client")
        self._lock = threading.Lock()  # one request on the socket at a time (worker and direct calls)
        self._closed = False
        self.timings: deque[RequestTiming] = deque(maxlen=1000)
        self._opened = 0
        self.last_server: dict[str, Any] = {}
        if connect:
            with self._lock:
                self._connect_with_retries()

    # -- the connection ------------------------------------------------------------------------------------
    @property
    def reconnects(self) -> int:
        """Connections opened after the first (each one a broken or dropped connection recovered)."""
        return max(self._opened - 1, 0)

    def _connect(self) -> socket.socket:
        sock = socket.create_connection(self.address, timeout=self.timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(self.timeout_s)
        self._sock = sock
        self._opened += 1
        if self._opened > 1:
            logger.info("connected to %s again (connection %d)", self.url, self._opened)
            self._asked_size = not self.resize_images  # a restarted server may serve another policy
        return sock

    def _drop(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def _attempt(self, attempt: int) -> socket.socket:
        """The open connection, or a new one after the backoff for this attempt (OSError when that fails)."""
        if self._sock is not None:
            return self._sock
        if attempt:
            time.sleep(min(self.backoff_s * 2.0 ** (attempt - 1), self.backoff_max_s))
        return self._connect()

    def _unavailable(self, last: Exception | None) -> ServerUnavailable:
        return ServerUnavailable(f"inference server {self.url} unavailable after {self.retries + 1} attempt(s): "
                                 f"{last}")

    def _connect_with_retries(self) -> None:
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                self._attempt(attempt)
                return
            except OSError as exc:
                last = exc
        raise self._unavailable(last)

    def _request(self, message: dict[str, Any]) -> tuple[dict[str, Any], int, float]:
        """Send one message and read its reply, reconnecting on a broken connection; (reply, bytes, rtt s)."""
        if self._closed:
            raise InferenceError(f"InferenceClient({self.url}) is closed")
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            try:
                sock = self._attempt(attempt)
            except OSError as exc:
                last = exc
                logger.debug("connect to %s failed (attempt %d): %s", self.url, attempt + 1, exc)
                continue
            t0 = time.perf_counter()
            try:
                sent = wire.send_message(sock, message, self.max_frame)
                reply = wire.recv_message(sock, self.max_frame)
            except TimeoutError as exc:
                self._drop()  # a late reply must not be read as the next request's
                raise InferenceError(f"inference server {self.url}: no reply within {self.timeout_s} s "
                                     f"(op {message.get('op')})") from exc
            except OSError as exc:  # reset, broken pipe, closed mid-frame
                self._drop()
                last = exc
                logger.warning("connection to %s broke (%s); reconnecting", self.url, exc)
                continue
            except InferenceError:
                self._drop()
                raise
            rtt = time.perf_counter() - t0
            if reply is None:  # the server closed the connection between messages (it restarted)
                self._drop()
                last = ConnectionError("closed by the server")
                logger.warning("%s closed the connection; reconnecting", self.url)
                continue
            if not isinstance(reply, dict):
                self._drop()
                raise InferenceError(f"inference server {self.url}: expected a map, got {type(reply).__name__}")
            if "error" in reply:
                raise InferenceError(f"inference server {self.url}: {reply['error']}")
            return reply, sent, rtt
        raise self._unavailable(last)

    # -- ChunkSource ---------------------------------------------------------------------------------------
    def _body(self, obs: RawObservation) -> dict[str, Any]:
        """The observation as sent: frames pre-resized to the policy's image size when the server gives one."""
        if not self._asked_size:
            size = self._request({"op": "health"})[0].get("image_size")
            self._image_size = size if isinstance(size, int) and size > 0 else None
            self._asked_size = True
        body = wire.obs_to_dict(obs)
        size = self._image_size
        if size is not None:
            try:
                for name in ("wrist", "tactile"):
                    body[name] = [resize_image(f, size) if min(f.shape[:2]) > size else f for f in body[name]]
            except LearningError as exc:
                raise InferenceError(f"observation: {exc}") from exc
        return body

    def _predict(self, obs: RawObservation) -> np.ndarray:
        rid = next(self._ids)
        with self._lock:
            reply, sent, rtt = self._request({"op": "predict", "id": rid, "obs": self._body(obs),
                                              "sent_t": time.time()})
        if reply.get("id") != rid:
            with self._lock:
                self._drop()
            raise InferenceError(f"inference server {self.url}: reply for request {reply.get('id')}, "
                                 f"expected {rid}")
        chunk = check_chunk(reply.get("chunk"), self.horizon)
        timing = reply.get("timing") or {}
        try:
            server_ms = (float(timing["end_t"]) - float(timing["recv_t"])) * 1e3
            inference_ms = float(timing["inference_ms"])
        except (KeyError, TypeError, ValueError):
            server_ms = inference_ms = float("nan")
        rtt_ms = rtt * 1e3
        self.timings.append(RequestTiming(rtt_ms=rtt_ms, server_ms=server_ms, inference_ms=inference_ms,
                                          network_ms=rtt_ms - server_ms, request_bytes=sent))
        if isinstance(reply.get("server"), dict):
            self.last_server = reply["server"]
        return chunk

    def submit(self, obs: RawObservation) -> Future[np.ndarray]:
        if self._closed:
            raise InferenceError(f"InferenceClient({self.url}) is closed")
        return self._pool.submit(self._predict, obs)

    def _call(self, message: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            reply, _, _ = self._request(message)
        return reply

    def health(self) -> dict[str, Any]:
        """The server's health reply (ok, policy, device, step, uptime_s, served, …); waits for a prediction
        in flight, as the connection carries one request at a time."""
        return self._call({"op": "health"})

    def reset(self, seed: int | None = None) -> None:
        self._call({"op": "reset", "seed": seed})

    def timing_stats(self) -> dict[str, float]:
        """Median and p95 of the recorded round trips (ms), and the median inference time."""
        if not self.timings:
            return {"count": 0}
        rtt = np.asarray([t.rtt_ms for t in self.timings])
        inf = np.asarray([t.inference_ms for t in self.timings])
        return {"count": float(rtt.size), "rtt_median_ms": float(np.median(rtt)),
                "rtt_p95_ms": float(np.percentile(rtt, 95)), "inference_median_ms": float(np.nanmedian(inf))
                if np.isfinite(inf).any() else float("nan")}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._pool.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            self._drop()

    def __enter__(self) -> InferenceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
