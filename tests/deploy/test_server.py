"""The wire format, the inference server and its client on loopback, the in-process source, `polyumi serve`."""

from __future__ import annotations

import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from typer.testing import CliRunner

from polyumi.host.deploy import wire
from polyumi.host.deploy.client import ChunkSource, InferenceClient, InProcessSource, parse_url
from polyumi.host.deploy.server import InferenceServer, serve_cmd
from polyumi.host.errors import InferenceError, ServerUnavailable, TransientInferenceError
from polyumi.learning.data.features import AUDIO_SAMPLES, RawObservation


class FakePolicy:
    """Deterministic chunks that depend on the observation, so a reply can be checked against its request."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.seed: int | None = 0
        self.calls = 0
        self.fail = False

    def predict(self, obs: RawObservation) -> np.ndarray:
        self.calls += 1
        if self.fail:
            raise RuntimeError("model on fire")
        if self.delay_s:
            time.sleep(self.delay_s)
        base = float(obs.widths[-1]) + float(np.asarray(obs.poses[-1])[0, 3]) + float(obs.wrist[-1][0, 0, 0])
        return (np.arange(160, dtype=np.float32).reshape(16, 10) * 1e-3 + base + (self.seed or 0)).astype(np.float32)

    def reset(self, seed: int | None = None) -> None:
        self.seed = seed


def make_obs(k: int = 0) -> RawObservation:
    rng = np.random.default_rng(k)
    pose = np.eye(4)
    pose[:3, 3] = [0.5 + 0.01 * k, 0.0, 0.4]
    return RawObservation(
        wrist=[rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(2)],
        tactile=[rng.integers(0, 255, (36, 64, 3), dtype=np.uint8) for _ in range(2)],
        audio=rng.standard_normal(AUDIO_SAMPLES).astype(np.float32) * 0.1,
        poses=[pose, pose], widths=[0.05, 0.05 + 0.001 * k], start_pose=np.eye(4))


def expected(policy: FakePolicy, obs: RawObservation) -> np.ndarray:
    calls = policy.calls
    out = policy.predict(obs)
    policy.calls = calls
    return out


@pytest.fixture
def policy() -> FakePolicy:
    return FakePolicy()


@pytest.fixture
def server(policy: FakePolicy) -> Iterator[InferenceServer]:
    with InferenceServer(policy, port=0, info={"device": "test"}) as srv:
        yield srv


# -- wire ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("array", [
    np.arange(24, dtype=np.float32).reshape(2, 3, 4),
    np.linspace(0, 1, 7),
    np.arange(12, dtype=">f8").reshape(3, 4),  # big-endian: arrives in native order (test below)
    np.array([True, False, True]),
    np.arange(6, dtype=np.uint8).reshape(2, 3),
    np.arange(-3, 3, dtype=np.int64),
    np.array([1 + 2j, 3 - 1j], dtype=np.complex64),
    np.zeros((0, 3), dtype=np.int16),
    np.array(3.5, dtype=np.float32),  # 0-d
    np.arange(20, dtype=np.float64).reshape(4, 5)[:, ::2],  # not contiguous
    np.asfortranarray(np.arange(6, dtype=np.int32).reshape(2, 3)),
], ids=lambda a: f"{a.dtype.str}{a.shape}")
def test_arrays_round_trip(array: np.ndarray) -> None:
    back = wire.unpackb(wire.packb({"a": array, "list": [array]}))
    for got in (back["a"], back["list"][0]):
        assert isinstance(got, np.ndarray) and got.dtype == array.dtype.newbyteorder("=")
        assert got.shape == array.shape and got.dtype.isnative
        np.testing.assert_array_equal(got, array)
        assert got.flags.writeable and got.flags.c_contiguous


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(hnp.arrays(dtype=st.one_of(hnp.boolean_dtypes(), hnp.integer_dtypes(endianness="="),
                                  hnp.unsigned_integer_dtypes(endianness="="), hnp.floating_dtypes(endianness="<"),
                                  hnp.complex_number_dtypes(endianness=">")),
                  shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5)),
       st.integers(min_value=0, max_value=64))
def test_any_numeric_array_round_trips_through_a_split_stream(array: np.ndarray, cut: int) -> None:
    """Property: every numeric dtype and shape comes back equal (NaNs included), however the bytes arrive."""
    stream = wire.encode_frame(wire.packb({"a": array}))
    dec = wire.FrameDecoder()
    cut = min(cut, len(stream))
    (frame,) = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
    got = wire.unpackb(frame)["a"]
    assert got.dtype == array.dtype.newbyteorder("=") and got.shape == array.shape
    np.testing.assert_array_equal(got, array)


def test_scalars_and_plain_values() -> None:
    msg = {"f": np.float32(1.5), "i": np.int64(7), "b": np.bool_(True), "t": (1, 2), "s": "x", "n": None,
           "raw": b"\x00\x01"}
    assert wire.unpackb(wire.packb(msg)) == {"f": 1.5, "i": 7, "b": True, "t": [1, 2], "s": "x", "n": None,
                                             "raw": b"\x00\x01"}


@pytest.mark.parametrize("bad", [np.array([object(), 1], dtype=object), np.array(["a", "b"]),
                                 np.zeros(2, dtype=[("x", "<f4"), ("y", "<i4")]),
                                 np.array(["2026-01-01"], dtype="datetime64[D]")],
                         ids=["object", "unicode", "structured", "datetime"])
def test_refused_arrays_on_encode(bad: np.ndarray) -> None:
    with pytest.raises(InferenceError, match="cannot travel"):
        wire.packb({"x": bad})


def test_refused_on_decode() -> None:
    def ext(header: list[object]) -> bytes:
        out: bytes = msgpack.packb({"x": msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb(header))})
        return out

    with pytest.raises(InferenceError, match="cannot travel"):
        wire.unpackb(ext(["|O", [2], b"\x00" * 16]))  # an object array from a hostile peer
    with pytest.raises(InferenceError, match="needs 16 bytes"):
        wire.unpackb(ext(["<f8", [2], b"\x00" * 15]))
    with pytest.raises(InferenceError, match="malformed array"):
        wire.unpackb(ext(["<f8", [-1], b""]))
    with pytest.raises(InferenceError, match="ext type 9"):
        wire.unpackb(msgpack.packb(msgpack.ExtType(9, b"")))
    with pytest.raises(InferenceError, match="malformed message"):
        wire.unpackb(wire.packb({"a": 1})[:-1])
    with pytest.raises(InferenceError, match="cannot send a"):
        wire.packb({"x": object()})


def _ext(header: list[object]) -> bytes:
    out: bytes = msgpack.packb({"x": msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb(header))})
    return out


@pytest.mark.parametrize("dtype", [">f4", ">f8", ">i4", ">u2", ">c8", "<f4"])
def test_decoded_arrays_are_native(dtype: str) -> None:
    """A big-endian peer's array reaches the policy in this machine's byte order (torch.from_numpy refuses
    anything else), with the same values."""
    array = np.arange(12).astype(dtype).reshape(3, 4)
    got = wire.unpackb(wire.packb({"x": array}))["x"]
    assert got.dtype.isnative and got.dtype == np.dtype(dtype).newbyteorder("=")
    np.testing.assert_array_equal(got, array)
    assert got.flags.writeable and got.flags.c_contiguous


def test_array_headers_are_checked_against_the_frame_limit() -> None:
    """A header announcing more bytes than a frame can hold is refused as such before numpy sees it (2**40 ×
    2**40 elements used to wrap around int64 to 0 bytes and fail only in reshape)."""
    with pytest.raises(InferenceError, match="over the limit"):
        wire.unpackb(_ext(["<f8", [2**40, 2**40], b""]))
    with pytest.raises(InferenceError, match="over the limit"):
        wire.unpackb(_ext(["<f4", [2**62, 4], b""]))
    raw = np.zeros((16, 10), "<f8").tobytes()  # 1280 bytes: fine by default, not under a 1000-byte limit
    assert wire.unpackb(_ext(["<f8", [16, 10], raw]))["x"].shape == (16, 10)
    with pytest.raises(InferenceError, match="1280 bytes, over the limit of 1000"):
        wire.unpackb(_ext(["<f8", [16, 10], raw]), max_frame=1000)
    with pytest.raises(InferenceError, match="malformed array"):
        wire.unpackb(_ext(["<f8", [1] * 40, b"\x00" * 8]))  # more dimensions than numpy takes


def test_frames_split_anywhere() -> None:
    """Three frames fed in two pieces, split at every byte, always come out whole and in order."""
    chunk = np.ones((16, 10), np.float32)
    msgs: list[dict[str, object]] = [{"op": "health"}, {"chunk": chunk}, {}]
    stream = b"".join(wire.encode_frame(wire.packb(m)) for m in msgs)
    for cut in range(len(stream) + 1):
        dec = wire.FrameDecoder()
        frames = dec.feed(stream[:cut]) + dec.feed(stream[cut:])
        assert dec.pending == 0 and len(frames) == 3
        assert wire.unpackb(frames[0]) == msgs[0] and wire.unpackb(frames[2]) == {}
        np.testing.assert_array_equal(wire.unpackb(frames[1])["chunk"], chunk)
    with pytest.raises(InferenceError, match="over the limit"):
        wire.FrameDecoder(max_frame=10).feed(struct.pack(">I", 11))
    with pytest.raises(InferenceError, match="exceeds the limit"):
        wire.encode_frame(b"x" * 11, max_frame=10)


def test_observation_round_trip() -> None:
    obs = make_obs(3)
    back = wire.obs_from_dict(wire.unpackb(wire.packb(wire.obs_to_dict(obs))))
    for name in ("wrist", "tactile", "poses"):
        for a, b in zip(getattr(obs, name), getattr(back, name), strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(back.audio, obs.audio)
    np.testing.assert_array_equal(back.start_pose, obs.start_pose)
    assert back.widths == obs.widths
    body = wire.obs_to_dict(obs)
    del body["audio"]
    with pytest.raises(InferenceError, match="missing audio"):
        wire.obs_from_dict(body)
    with pytest.raises(InferenceError, match="list of arrays"):
        wire.obs_from_dict({**wire.obs_to_dict(obs), "wrist": "nope"})


# -- sources ---------------------------------------------------------------------------------------------------
def test_in_process_source(policy: FakePolicy) -> None:
    source = InProcessSource(policy)
    assert isinstance(source, ChunkSource)
    try:
        obs = make_obs(1)
        fut = source.submit(obs)
        np.testing.assert_array_equal(fut.result(timeout=5), expected(policy, obs))
        assert source.health()["ok"] and source.health()["served"] == 1
        source.reset(4)
        assert policy.seed == 4
        policy.fail = True
        with pytest.raises(InferenceError, match="model on fire"):
            source.submit(obs).result(timeout=5)
    finally:
        source.close()


def test_in_process_source_runs_in_the_background() -> None:
    source = InProcessSource(FakePolicy(delay_s=3.0))
    try:
        t0 = time.perf_counter()
        fut = source.submit(make_obs())
        assert time.perf_counter() - t0 < 1.0 and not fut.done()  # submit() does not wait for the 3 s policy
        assert fut.result(timeout=10).shape == (16, 10)
    finally:
        source.close()


def test_in_process_source_checks_shapes() -> None:
    class Short(FakePolicy):
        def predict(self, obs: RawObservation) -> np.ndarray:
            return np.zeros((8, 10), np.float32)

    source = InProcessSource(Short())
    try:
        with pytest.raises(InferenceError, match="expected shape"):
            source.submit(make_obs()).result(timeout=5)
    finally:
        source.close()


def test_urls() -> None:
    assert parse_url("tcp://10.0.0.2:9000") == ("10.0.0.2", 9000)
    assert parse_url("tcp://gpu-box") == ("gpu-box", 8765)
    for bad in ("http://x:1", "x:1", "tcp://:80", "tcp://x:99999"):
        with pytest.raises(InferenceError):
            parse_url(bad)


# -- server and client -----------------------------------------------------------------------------------------
def test_health_predict_reset(server: InferenceServer, policy: FakePolicy) -> None:
    with InferenceClient(server.url, timeout_s=5.0) as client:
        assert isinstance(client, ChunkSource)
        h = client.health()
        assert h["ok"] is True and h["policy"] == "FakePolicy" and h["device"] == "test" and h["step"] is None
        assert h["served"] == 0 and h["uptime_s"] >= 0 and h["wire"] == wire.WIRE_VERSION
        for k in range(3):
            obs = make_obs(k)
            chunk = client.submit(obs).result(timeout=5)
            assert chunk.dtype == np.float32
            np.testing.assert_array_equal(chunk, expected(policy, obs))
        assert client.health()["served"] == 3 and client.last_server["served"] == 3
        t = client.timings[-1]
        assert 0 <= t.inference_ms <= t.server_ms <= t.rtt_ms and t.request_bytes > 4 * 48 * 64 * 3
        client.reset(7)
        assert policy.seed == 7
        assert client.timing_stats()["count"] == 3 and client.reconnects == 0


def test_errors_reach_the_client(server: InferenceServer, policy: FakePolicy) -> None:
    with InferenceClient(server.url, timeout_s=5.0) as client:
        policy.fail = True
        with pytest.raises(InferenceError, match="RuntimeError: model on fire"):
            client.submit(make_obs()).result(timeout=5)
        policy.fail = False
        assert client.submit(make_obs()).result(timeout=5).shape == (16, 10)  # the server kept serving
        with pytest.raises(InferenceError, match="unknown op"):
            client._call({"op": "dance"})
        with pytest.raises(InferenceError, match="missing"):
            client._call({"op": "predict", "id": 1, "obs": {}})


def test_oversized_frame_is_refused(server: InferenceServer) -> None:
    with socket.create_connection(server.address, timeout=5) as sock:
        sock.sendall(struct.pack(">I", wire.MAX_FRAME + 1))
        reply = wire.recv_message(sock)
        assert "over the limit" in reply["error"]
        assert wire.recv_message(sock) is None  # and the server hung up


def test_a_stalled_request_is_dropped_and_an_idle_connection_is_kept(policy: FakePolicy,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    with InferenceServer(policy, port=0, frame_timeout_s=0.5) as srv, \
            socket.create_connection(srv.address, timeout=10) as stalled, \
            socket.create_connection(srv.address, timeout=10) as idle:
        stalled.sendall(struct.pack(">I", 1000) + b"\x81" * 10)  # 10 of 1000 bytes, then nothing
        t0 = time.monotonic()
        assert stalled.recv(1) == b""  # the server hung up on it ...
        assert 0.4 < time.monotonic() - t0 < 8
        assert any("sent part of a request" in r.message for r in caplog.records)
        time.sleep(0.6)  # ... but an idle connection, longer than the frame timeout, still gets its answer
        wire.send_message(idle, {"op": "health"})
        assert wire.recv_message(idle)["ok"] is True


def test_client_reconnects_after_a_restart(policy: FakePolicy) -> None:
    srv = InferenceServer(policy, port=0).start()
    port = srv.port
    client = InferenceClient(srv.url, timeout_s=5.0, retries=8, backoff_s=0.05, backoff_max_s=0.4)
    try:
        assert client.submit(make_obs()).result(timeout=5).shape == (16, 10)
        srv.stop()  # killed between requests
        restarted: list[InferenceServer] = []

        def restart() -> None:
            time.sleep(0.3)
            restarted.append(InferenceServer(policy, port=port).start())

        thread = threading.Thread(target=restart)
        thread.start()
        chunk = client.submit(make_obs(2)).result(timeout=10)  # retries with backoff until the new server is up
        thread.join()
        np.testing.assert_array_equal(chunk, expected(policy, make_obs(2)))
        assert client.reconnects == 1 and restarted[0].served == 1
        restarted[0].stop()
        client.retries = 1
        with pytest.raises(ServerUnavailable):
            client.submit(make_obs()).result(timeout=10)
    finally:
        client.close()
        srv.stop()


def test_no_server_is_unavailable() -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    with pytest.raises(ServerUnavailable, match="3 attempt"):
        InferenceClient(f"tcp://127.0.0.1:{port}", retries=2, backoff_s=0.01, connect=True)
    assert time.perf_counter() - t0 < 2.0


def test_latency_injection(policy: FakePolicy) -> None:
    with InferenceServer(policy, port=0, delay_s=0.15) as srv, InferenceClient(srv.url, timeout_s=5.0) as client:
        client.submit(make_obs()).result(timeout=5)
        t = client.timings[-1]
        assert t.server_ms >= 150 and t.rtt_ms >= 150 and t.inference_ms < 100

# -- robustness: timeouts, deadlines, close, hung policies -------------------------------------------------
def test_a_timeout_is_transient_and_the_next_request_reconnects(policy: FakePolicy) -> None:
    """One slow reply fails that request with TransientInferenceError (the loop skips the chunk; its watchdog
    decides), drops the connection so the late reply is never read as the next one's, and the next submit
    reconnects. Only `retries + 1` timeouts in a row mean the server is gone."""
    with InferenceServer(policy, port=0, delay_s=0.4) as srv, \
            InferenceClient(srv.url, timeout_s=0.1, retries=2, resize_images=False) as client:
        with pytest.raises(TransientInferenceError, match=r"no reply within 0\.1 s"):
            client.submit(make_obs(1)).result(timeout=5)
        assert client.timeouts == 1 and client._sock is None
        srv.delay_s, client.timeout_s = 0.0, 10.0  # (generous: the test machine may be busy)
        time.sleep(0.4)  # the late reply to obs 1 is sent into the dropped connection
        obs = make_obs(2)
        np.testing.assert_array_equal(client.submit(obs).result(timeout=15), expected(policy, obs))
        assert client.reconnects == 1
        srv.delay_s, client.timeout_s = 0.4, 0.1
        errors = []
        for k in range(3):
            with pytest.raises(InferenceError) as info:
                client.submit(make_obs(k)).result(timeout=5)
            errors.append(type(info.value))
        assert errors == [TransientInferenceError, TransientInferenceError, ServerUnavailable]
        stats = client.timing_stats()
        assert stats["timeouts"] == 4 and stats["failures"] == 4 and stats["count"] == 1


def _trickle_server(stop: threading.Event) -> tuple[socket.socket, threading.Thread]:
    """A peer that reads one request, then sends a valid reply one byte every 20 ms (~15 s in all)."""
    listener = socket.create_server(("127.0.0.1", 0))

    def run() -> None:
        conn, _ = listener.accept()
        with conn:
            request = wire.recv_message(conn)
            frame = wire.encode_frame(wire.packb({"id": request["id"], "chunk": np.zeros((16, 10), np.float32)}))
            for i in range(len(frame)):
                if stop.wait(0.02):
                    return
                try:
                    conn.sendall(frame[i:i + 1])
                except OSError:
                    return

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return listener, thread


def test_the_deadline_covers_the_whole_reply() -> None:
    """A server that trickles its reply (each recv well within timeout_s) still times out at timeout_s."""
    stop = threading.Event()
    listener, thread = _trickle_server(stop)
    port = listener.getsockname()[1]
    try:
        with InferenceClient(f"tcp://127.0.0.1:{port}", timeout_s=0.3, resize_images=False) as client:
            t0 = time.perf_counter()
            with pytest.raises(TransientInferenceError, match=r"no reply within 0\.3 s"):
                client.submit(make_obs()).result(timeout=5)
            assert 0.25 < time.perf_counter() - t0 < 2.0
    finally:
        stop.set()
        thread.join(timeout=2)
        listener.close()


def test_close_does_not_wait_for_a_silent_server() -> None:
    """close() returns at once while a request waits on a server that never answers; the Future then fails.
    (The time bounds here are wide for a loaded machine, and still far below the waits they rule out.)"""
    listener = socket.create_server(("127.0.0.1", 0))  # connections complete in the backlog; nobody answers
    try:
        client = InferenceClient(f"tcp://127.0.0.1:{listener.getsockname()[1]}", timeout_s=10.0,
                                 resize_images=False)
        fut = client.submit(make_obs())
        time.sleep(0.2)
        assert not fut.done()
        t0 = time.perf_counter()
        client.close()
        assert time.perf_counter() - t0 < 3.0
        with pytest.raises(InferenceError, match="closed"):
            fut.result(timeout=5.0)
    finally:
        listener.close()


def test_close_does_not_wait_for_the_reconnection_budget() -> None:
    """With the server gone and long backoffs (5 retries, 1 s each), close() still returns at once."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    client = InferenceClient(f"tcp://127.0.0.1:{port}", timeout_s=2.0, retries=5, backoff_s=1.0,
                             backoff_max_s=1.0, resize_images=False)
    fut = client.submit(make_obs())
    time.sleep(0.2)
    t0 = time.perf_counter()
    client.close()
    assert time.perf_counter() - t0 < 3.0
    with pytest.raises(InferenceError, match="closed"):
        fut.result(timeout=5.0)


def test_close_interrupts_a_connect_to_a_host_that_does_not_answer() -> None:
    """A connect that hangs (here: a listener whose accept queue is full, so SYNs go unanswered) ends with
    close() — not after timeout_s."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(0)
    port = listener.getsockname()[1]
    fillers = []
    for _ in range(2):  # Linux queues backlog + 1 connections
        f = socket.socket()
        f.setblocking(False)
        f.connect_ex(("127.0.0.1", port))
        fillers.append(f)
    time.sleep(0.1)
    probe = socket.socket()
    probe.settimeout(0.3)
    try:
        probe.connect(("127.0.0.1", port))
        hangs = False
    except TimeoutError:
        hangs = True
    finally:
        probe.close()
    try:
        if not hangs:
            pytest.skip("this kernel completes connections beyond the backlog; no hanging connect to test")
        client = InferenceClient(f"tcp://127.0.0.1:{port}", timeout_s=10.0, resize_images=False)
        fut = client.submit(make_obs())
        time.sleep(0.2)
        assert not fut.done()
        t0 = time.perf_counter()
        client.close()
        with pytest.raises(InferenceError, match="closed"):
            fut.result(timeout=5.0)
        assert time.perf_counter() - t0 < 3.0
    finally:
        for f in fillers:
            f.close()
        listener.close()


class HungPolicy(FakePolicy):
    """predict blocks until `release` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.release = threading.Event()

    def predict(self, obs: RawObservation) -> np.ndarray:
        self.release.wait(10)
        return super().predict(obs)


def test_in_process_reset_and_close_do_not_hang_behind_a_hung_policy() -> None:
    policy = HungPolicy()
    source = InProcessSource(policy, reset_timeout_s=0.2)
    try:
        fut = source.submit(make_obs())
        t0 = time.perf_counter()
        with pytest.raises(InferenceError, match=r"reset waited 0\.2 s"):
            source.reset(3)
        assert time.perf_counter() - t0 < 3.0 and policy.seed == 0
        t0 = time.perf_counter()
        source.close()
        assert time.perf_counter() - t0 < 3.0
        with pytest.raises(InferenceError, match="closed"):
            source.submit(make_obs())
    finally:
        policy.release.set()
    assert fut.result(timeout=5).shape == (16, 10)  # the prediction itself still finished


def test_timing_stats() -> None:
    """Both sources report the policy's own time per prediction (what the deploy JSON shows for a blocking
    simulation, whose robot-clock latency is ~0); the client adds server time and the round trip."""
    source = InProcessSource(FakePolicy(delay_s=0.02))
    try:
        assert source.timing_stats() == {"count": 0, "failures": 0, "inference_p50_ms": None,
                                         "inference_p95_ms": None, "inference_max_ms": None}
        for k in range(3):
            source.submit(make_obs(k)).result(timeout=5)
        stats = source.timing_stats()
        assert stats["count"] == 3 and stats["failures"] == 0
        p50, p95 = stats["inference_p50_ms"], stats["inference_p95_ms"]
        assert isinstance(p50, float) and isinstance(p95, float) and 20 <= p50 <= p95 < 1000
    finally:
        source.close()
    policy = FakePolicy(delay_s=0.03)
    with InferenceServer(policy, port=0, delay_s=0.02) as srv, InferenceClient(srv.url, timeout_s=5.0) as client:
        for k in range(3):
            client.submit(make_obs(k)).result(timeout=5)
        stats = client.timing_stats()
        assert stats["count"] == 3 and stats["failures"] == 0 and stats["timeouts"] == 0
        inf, server, rtt = stats["inference_p50_ms"], stats["server_p50_ms"], stats["rtt_p50_ms"]
        assert isinstance(inf, float) and isinstance(server, float) and isinstance(rtt, float)
        assert 30 <= inf < server and server >= 50 and rtt >= server
        assert {"rtt_p95_ms", "server_p95_ms", "inference_p95_ms", "network_p50_ms", "reconnects"} <= set(stats)


# -- polyumi serve with a real checkpoint ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A one-step VisTA run on a small synthetic store (about 2 s on a CPU)."""
    from polyumi.learning.synth import synth_store
    from polyumi.learning.train.config import load_config
    from polyumi.learning.train.loop import train

    root = tmp_path_factory.mktemp("serve")
    store = synth_store(root / "wipe.zarr", kind="wipe", episodes=2, seconds=1.0, seed=0, image_hw=(64, 64))
    cfg = load_config(None, ["preset=tiny", "data.batch_size=4", "data.num_workers=0", "optim.warmup_steps=1",
                             "log_every=1", "val_every=0", "max_steps=1", "data.val_fraction=0.5"], policy="vista")
    return store, train(cfg, store, root / "run").run_dir


SERVE = ("import typer; from polyumi.host.deploy.server import serve_cmd; "
         "app = typer.Typer(); app.command()(serve_cmd); app()")


def test_serve_command(tiny_run: tuple[Path, Path]) -> None:
    """`serve_cmd` in a process of its own answers exactly what load_policy gives in this one, then stops on
    SIGTERM with exit 0."""
    from polyumi.learning.data.features import observation_at
    from polyumi.learning.policy import load_policy
    from polyumi.learning.store.reader import EpisodeStore

    store, run = tiny_run
    obs = observation_at(EpisodeStore(store).episode(0), 0.5)
    rng = np.random.default_rng(0)
    big = RawObservation(wrist=[rng.integers(0, 255, (300, 400, 3), dtype=np.uint8) for _ in obs.wrist],
                         tactile=[rng.integers(0, 255, (270, 480, 3), dtype=np.uint8) for _ in obs.tactile],
                         audio=obs.audio, poses=obs.poses, widths=obs.widths, start_pose=obs.start_pose)
    local = load_policy(run, device="cpu", seed=3)
    want, want_big = local.predict(obs), local.predict(big)
    size = local.config.data.dataset_config().image_size
    with subprocess.Popen([sys.executable, "-c", SERVE, "--checkpoint", str(run), "--port", "0", "--device", "cpu",
                           "--seed", "3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()
            assert line.startswith("serving vista (step 1) on cpu at tcp://127.0.0.1:"), proc.stderr.read() if \
                proc.stderr else line
            with InferenceClient(line.split()[-1], timeout_s=10.0) as client:
                h = client.health()
                assert h["policy"] == "vista" and h["step"] == 1 and h["device"] == "cpu"
                assert h["checkpoint"].endswith("latest.pt") and h["image_size"] == size and h["history"] == 2
                np.testing.assert_array_equal(client.submit(obs).result(timeout=10), want)  # warm-up was undone
                # frames larger than the policy's input are shrunk before sending: exactly the same chunk
                np.testing.assert_array_equal(client.submit(big).result(timeout=10), want_big)
                assert client.timings[-1].request_bytes < 4 * size * size * 3 + 100_000
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_serve_command_reports_a_missing_run(tmp_path: Path) -> None:
    app = typer.Typer()
    app.command()(serve_cmd)
    out = CliRunner().invoke(app, ["--checkpoint", str(tmp_path / "nope")])
    assert out.exit_code == 1 and "no such run folder" in out.output
