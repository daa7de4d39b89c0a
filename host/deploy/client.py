"""Where the robot loop gets its chunks: a policy in this process or the inference server over TCP.

Both implement `ChunkSource`: `submit(obs)` returns at once with a Future, so the loop keeps the arm tracking
(`arm.wait_until(..., until=future.done)`) while the policy runs; one request is in flight at a time.

* `InProcessSource(policy)`: the policy in one worker thread (the scripted experts, a checkpoint on this
  machine's GPU, the tests). `reset` waits at most `reset_timeout_s` behind a prediction in flight.
* `InferenceClient("tcp://HOST:PORT")`: `polyumi serve` on the GPU machine. A broken connection is
  reopened with exponential backoff (`retries` attempts per request). A whole reply that does not arrive
  within `timeout_s` of sending (a deadline for the request, not for each recv) fails that request with
  TransientInferenceError: the connection is dropped (a late reply cannot be mistaken for the next one) and
  the next submit reconnects, so the loop skips the chunk and its watchdog decides. ServerUnavailable — the
  server is gone — when the reconnection attempts are spent or `retries + 1` requests in a row got no reply.
  Round-trip and server timings are recorded per request (`timing_stats()`).

Errors, for the loop: TransientInferenceError = skip this chunk, keep executing; ServerUnavailable or any other
InferenceError (the policy failed, a malformed reply) = stop the episode.

Usage:
    source = InferenceClient("tcp://gpu-box:8765", timeout_s=1.0)
    future = source.submit(observation)      # concurrent.futures.Future[np.ndarray] of shape (16, 10)
    chunk = future.result()                  # or InferenceError / ServerUnavailable
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import logging
import math
import os
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable
from urllib.parse import urlsplit

import numpy as np

from polyumi.host.deploy import wire
from polyumi.host.deploy.types import Policy
from polyumi.host.errors import InferenceError, ServerUnavailable, TransientInferenceError
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, RawObservation, resize_image
from polyumi.learning.errors import LearningError

logger = logging.getLogger(__name__)

__all__ = ["ChunkSource", "InProcessSource", "InferenceClient", "RequestTiming", "check_chunk", "parse_url",
           "percentiles"]

DEFAULT_PORT = 8765
#: How often a connect in progress checks whether close() was called.
_POLL_S = 0.05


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


def percentiles(name: str, values_ms: Iterable[float]) -> dict[str, float | None]:
    """`{name}_p50_ms`, `{name}_p95_ms`, `{name}_max_ms` of the finite values (None when there are none, so
    the dict stays strict JSON)."""
    a = np.asarray([v for v in values_ms if math.isfinite(v)], dtype=np.float64)
    if not a.size:
        return {f"{name}_p50_ms": None, f"{name}_p95_ms": None, f"{name}_max_ms": None}
    return {f"{name}_p50_ms": float(np.percentile(a, 50)), f"{name}_p95_ms": float(np.percentile(a, 95)),
            f"{name}_max_ms": float(a.max())}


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
    """A policy run in one worker thread of this process.

    reset_timeout_s: how long `reset` waits behind a prediction in flight before it gives up with an
    InferenceError (a hung policy must not hang the next episode; the thread itself cannot be killed).
    """

    def __init__(self, policy: Policy, horizon: int = ACTION_HORIZON, *, reset_timeout_s: float = 10.0) -> None:
        if reset_timeout_s <= 0:
            raise InferenceError(f"InProcessSource: reset_timeout_s must be > 0, got {reset_timeout_s}")
        self.policy = policy
        self.horizon = horizon
        self.reset_timeout_s = reset_timeout_s
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        self._served = 0
        self._failures = 0
        self._closed = False
        self._started = time.monotonic()
        self.inference_ms: deque[float] = deque(maxlen=1000)

    def _predict(self, obs: RawObservation) -> np.ndarray:
        t0 = time.perf_counter()
        try:
            try:
                out = self.policy.predict(obs)
            except InferenceError:
                raise
            except Exception as exc:  # a policy's own failure reaches the loop as the documented error
                raise InferenceError(f"{type(self.policy).__name__}.predict failed: {exc}") from exc
            chunk = check_chunk(out, self.horizon)
        except InferenceError:
            self._failures += 1
            raise
        self.inference_ms.append((time.perf_counter() - t0) * 1e3)
        self._served += 1
        return chunk

    def _check_open(self) -> None:
        if self._closed:
            raise InferenceError(f"InProcessSource({type(self.policy).__name__}) is closed")

    def submit(self, obs: RawObservation) -> Future[np.ndarray]:
        self._check_open()
        return self._pool.submit(self._predict, obs)

    def health(self) -> dict[str, Any]:
        return {"ok": True, "mode": "in-process", "policy": type(self.policy).__name__, "served": self._served,
                "uptime_s": time.monotonic() - self._started}

    def _reset(self, seed: int | None) -> None:
        try:
            self.policy.reset(seed)
        except InferenceError:
            raise
        except Exception as exc:
            raise InferenceError(f"{type(self.policy).__name__}.reset failed: {exc}") from exc

    def reset(self, seed: int | None = None) -> None:
        """Reseed the policy after any prediction in flight; InferenceError when that one does not end within
        reset_timeout_s (the reset is then cancelled, or runs when the prediction ends)."""
        self._check_open()
        future = self._pool.submit(self._reset, seed)
        try:
            future.result(timeout=self.reset_timeout_s)
        except FutureTimeout as exc:
            future.cancel()
            raise InferenceError(f"{type(self.policy).__name__}: reset waited {self.reset_timeout_s} s behind a "
                                 "prediction that has not returned (a hung policy?)") from exc

    def timing_stats(self) -> dict[str, float | int | None]:
        """The policy's own time per prediction over the last 1000 (ms: inference_p50/p95/max_ms), with the
        counts of predictions served and failed — JSON-able, for the deploy report."""
        return {"count": self._served, "failures": self._failures, **percentiles("inference", self.inference_ms)}

    def close(self) -> None:
        """Cancel queued work and return at once: a prediction in flight finishes (or hangs) on its own."""
        self._closed = True
        self._pool.shutdown(wait=False, cancel_futures=True)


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

    timeout_s: the deadline for one request, from sending it to the last byte of its reply (and for a
    connection to open); past it the request fails with TransientInferenceError and the connection is
    dropped. retries: reconnection attempts per request after a broken connection, waiting backoff_s,
    2·backoff_s, … (at most backoff_max_s) between them; also how many requests in a row may time out before
    the server counts as gone (ServerUnavailable). connect=True opens the connection now (ServerUnavailable if
    the server is not there). close() returns at once, also while a request waits on a dead host.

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
        self._closing = threading.Event()  # wakes backoff sleeps and connects in progress
        self.timings: deque[RequestTiming] = deque(maxlen=1000)
        self._opened = 0
        self.timeouts = 0  # requests that got no reply within timeout_s
        self._timeouts_in_a_row = 0
        self.failures = 0  # predictions that raised (any InferenceError)
        self.last_server: dict[str, Any] = {}
        if connect:
            with self._lock:
                self._connect_with_retries()

    # -- the connection ------------------------------------------------------------------------------------
    @property
    def reconnects(self) -> int:
        """Connections opened after the first (each one a broken or dropped connection recovered)."""
        return max(self._opened - 1, 0)

    def _open(self) -> socket.socket:
        """A connected socket within timeout_s, checking every 50 ms whether close() was called (a blocking
        connect to a host that does not answer could not be interrupted)."""
        host, port = self.address
        deadline = time.monotonic() + self.timeout_s
        last: OSError = OSError(f"no address for {host}")
        for family, kind, proto, _, addr in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM):
            sock = socket.socket(family, kind, proto)
            try:
                sock.setblocking(False)
                err = sock.connect_ex(addr)
                with selectors.DefaultSelector() as sel:
                    sel.register(sock, selectors.EVENT_WRITE)
                    while err in (errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
                        if self._closing.is_set():
                            raise ConnectionAbortedError(f"InferenceClient({self.url}) closed while connecting")
                        left = deadline - time.monotonic()
                        if left <= 0:
                            raise TimeoutError(f"connect to {host}:{port} took over {self.timeout_s} s")
                        if sel.select(min(left, _POLL_S)):
                            err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
                if err:
                    raise OSError(err, os.strerror(err))
                sock.setblocking(True)
                return sock
            except OSError as exc:
                sock.close()
                last = exc
        raise last

    def _connect(self) -> socket.socket:
        sock = self._open()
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
        if attempt and self._closing.wait(min(self.backoff_s * 2.0 ** (attempt - 1), self.backoff_max_s)):
            raise ConnectionAbortedError(f"InferenceClient({self.url}) closed")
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

    def _closed_error(self) -> InferenceError:
        return InferenceError(f"InferenceClient({self.url}) is closed")

    def _timed_out(self, message: dict[str, Any], exc: TimeoutError) -> InferenceError:
        """A request without a reply in time: transient, unless `retries + 1` in a row had none."""
        self._drop()  # a late reply must not be read as the next request's; the next request reconnects
        self.timeouts += 1
        self._timeouts_in_a_row += 1
        what = f"inference server {self.url}: no reply within {self.timeout_s} s (op {message.get('op')})"
        if self._timeouts_in_a_row > self.retries:
            return ServerUnavailable(f"{what}, {self._timeouts_in_a_row} requests in a row")
        logger.warning("%s; dropped the connection, the next request reconnects", what)
        return TransientInferenceError(what)

    def _request(self, message: dict[str, Any]) -> tuple[dict[str, Any], int, float]:
        """Send one message and read its reply, reconnecting on a broken connection; (reply, bytes, rtt s)."""
        last: Exception | None = None
        for attempt in range(self.retries + 1):
            if self._closing.is_set():
                raise self._closed_error()
            try:
                sock = self._attempt(attempt)
            except OSError as exc:
                if self._closing.is_set():
                    raise self._closed_error() from exc
                last = exc
                logger.debug("connect to %s failed (attempt %d): %s", self.url, attempt + 1, exc)
                continue
            if self._closing.is_set():  # close() came while connecting: it could not shut this socket down
                self._drop()
                raise self._closed_error()
            t0 = time.perf_counter()
            try:
                deadline = time.monotonic() + self.timeout_s  # the whole request, however the bytes trickle in
                sent = wire.send_message(sock, message, self.max_frame, deadline=deadline)
                reply = wire.recv_message(sock, self.max_frame, deadline=deadline)
            except TimeoutError as exc:
                raise self._timed_out(message, exc) from exc
            except OSError as exc:  # reset, broken pipe, closed mid-frame (or by close())
                self._drop()
                if self._closing.is_set():
                    raise self._closed_error() from exc
                last = exc
                logger.warning("connection to %s broke (%s); reconnecting", self.url, exc)
                continue
            except InferenceError:
                self._drop()
                raise
            rtt = time.perf_counter() - t0
            if reply is None:  # the server closed the connection between messages (it restarted)
                self._drop()
                if self._closing.is_set():
                    raise self._closed_error()
                last = ConnectionError("closed by the server")
                logger.warning("%s closed the connection; reconnecting", self.url)
                continue
            if not isinstance(reply, dict):
                self._drop()
                raise InferenceError(f"inference server {self.url}: expected a map, got {type(reply).__name__}")
            self._timeouts_in_a_row = 0  # the server answers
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
        try:
            return self._predict_once(obs)
        except InferenceError:
            self.failures += 1
            raise

    def _predict_once(self, obs: RawObservation) -> np.ndarray:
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
            raise self._closed_error()
        return self._pool.submit(self._predict, obs)

    def _call(self, message: dict[str, Any]) -> dict[str, Any]:
        if self._closed:
            raise self._closed_error()
        with self._lock:
            reply, _, _ = self._request(message)
        return reply

    def health(self) -> dict[str, Any]:
        """The server's health reply (ok, policy, device, step, uptime_s, served, …); waits for a prediction
        in flight, as the connection carries one request at a time."""
        return self._call({"op": "health"})

    def reset(self, seed: int | None = None) -> None:
        self._call({"op": "reset", "seed": seed})

    def timing_stats(self) -> dict[str, float | int | None]:
        """p50 / p95 / max (ms) over the last 1000 predictions of the policy's own time (inference_*), the
        server's receipt-to-reply time (server_*), the round trip (rtt_*) and their difference (network_*),
        with counts: predictions answered, failed, timed out, reconnections — JSON-able, for the deploy report."""
        t = list(self.timings)
        return {"count": len(t), "failures": self.failures, "timeouts": self.timeouts, "reconnects": self.reconnects,
                **percentiles("inference", (x.inference_ms for x in t)),
                **percentiles("server", (x.server_ms for x in t)),
                **percentiles("rtt", (x.rtt_ms for x in t)),
                **percentiles("network", (x.network_ms for x in t))}

    def close(self) -> None:
        """Return at once: cancel queued requests and shut the socket down, which ends a request in flight
        (its Future raises InferenceError) — also when it waits on a dead host."""
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)  # wakes a recv in the worker; close() alone would not
        self._pool.shutdown(wait=False, cancel_futures=True)
        if self._lock.acquire(timeout=0.2):  # else the worker is still unwinding and drops it itself
            try:
                self._drop()
            finally:
                self._lock.release()

    def __enter__(self) -> InferenceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
