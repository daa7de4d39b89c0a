"""The status page's HTTP API against a recorder on simulated devices (no MCU: degraded, records anyway)."""

from __future__ import annotations

import http.client
import json
import logging
import math
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.testclient import TestClient
from starlette.routing import Mount, Route
from support import sim_recorder
from support import until as _until

from polyumi.daemon.config import DaemonConfig, WebSettings, with_overrides
from polyumi.daemon.devices.audio import AudioConfig
from polyumi.daemon.devices.camera import CameraConfig
from polyumi.daemon.recorder import RECORDING, Recorder
from polyumi.daemon.session import MANIFEST, SESSIONS_DIR, Session
from polyumi.daemon.sim.audio import SimAudioSource
from polyumi.daemon.sim.camera import SimTactileCamera
from polyumi.daemon.state import load_state
from polyumi.daemon.web.app import ApiServer, create_app
from polyumi.daemon.web.auth import AuthThrottle, ensure_token
from polyumi.daemon.web.sessions import SessionIndex

TOKEN = "t0ken-for-the-tests-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
JPEGS = [b"\xff\xd8\xff\xe0first\xff\xd9", b"\xff\xd8\xff\xe0second\xff\xd9"]
SID = "20250101T120000Z-00ff"


def _recorder(tmp_path: Path, frames: list[bytes] = JPEGS) -> Recorder:
    # 20 buffers (1 s): these tests hammer the API from this process, which can hold the camera thread back
    # on a loaded machine; they check the API, and that no frame is lost to it
    return sim_recorder(tmp_path, frames, camera_buffers=20)


def _strict_json(text: str) -> object:
    """JSON as the browser's JSON.parse reads it: NaN and Infinity are errors."""
    def refuse(name: str) -> object:
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[Recorder]:
    rec = _recorder(tmp_path)
    rec.start()
    assert _until(lambda: rec.latest_jpeg is not None, 5)
    try:
        yield rec
    finally:
        rec.shutdown()


def _client(recorder: Recorder, settings: WebSettings | None = None, **kwargs: object) -> TestClient:
    app = create_app(recorder, token=TOKEN, settings=settings or WebSettings(), sim=True)
    return TestClient(app, **kwargs)  # type: ignore[arg-type]


def _record(c: TestClient, seconds: float = 0.6, **body: str) -> str:
    r = c.post("/api/recording/start", headers=AUTH, json=body or None)
    assert r.status_code == 200, r.text
    time.sleep(seconds)
    assert _until(lambda: c.get("/api/status", headers=AUTH).json()["frames"] >= 5, 5)  # 0.25 s of frames at least
    assert c.post("/api/recording/stop", headers=AUTH).status_code == 200
    return str(r.json()["session_id"])


# -- auth ------------------------------------------------------------------------------------------
def test_the_token_is_made_once_and_kept_in_the_state(tmp_path: Path) -> None:
    token = ensure_token(tmp_path)
    assert len(token) >= 32 and load_state(tmp_path)["token"] == token
    assert ensure_token(tmp_path) == token  # a restart keeps it: the phone stays authorized


PUBLIC = {("GET", "/"), ("GET", "/api/health"), ("GET", "/openapi.json")}  # plus /static/... (a mount)
BAD_CREDENTIALS: list[dict[str, str]] = [{}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"},
                                         {"Authorization": TOKEN}, {"Authorization": "Bearer "}]


def _operations(c: TestClient) -> set[tuple[str, str]]:
    """Every (method, path) the app routes, checked against every operation of its OpenAPI schema."""
    routed: set[tuple[str, str]] = set()
    for context in iter_route_contexts(c.app.routes):  # type: ignore[attr-defined]  # included routers too
        route = context.original_route
        if isinstance(route, Mount):
            assert context.path == "/static", f"an unexpected mount {context.path}: add it to the auth test"
        else:
            assert isinstance(route, APIRoute | Route) and context.path and context.methods, route
            routed |= {(m, context.path) for m in context.methods}
    documented = {(m.upper(), path) for path, ops in c.get("/openapi.json").json()["paths"].items() for m in ops}
    assert documented <= routed and routed - documented <= {("GET", "/"), ("GET", "/openapi.json"),
                                                           ("HEAD", "/"), ("HEAD", "/openapi.json")}
    return routed


@pytest.mark.parametrize("public_status", [False, True])
def test_every_route_outside_the_allowlist_needs_the_token(recorder: Recorder, public_status: bool) -> None:
    with _client(recorder, WebSettings(auth_failures=1000, public_status=public_status)) as c:
        assert c.get("/api/health").json() == {"ok": True}
        assert c.get("/openapi.json").json()["info"]["title"] == "PolyUMI gripper"
        assert c.get("/docs").status_code == 404 and c.get("/redoc").status_code == 404  # they load a CDN
        public = PUBLIC | ({("GET", "/api/status")} if public_status else set())
        operations = _operations(c)
        assert len(operations - public) >= 12, operations  # the sim button and every control/data route
        for method, template in sorted(operations):
            path = template.replace("{session_id}", SID)
            for headers in BAD_CREDENTIALS:
                r = c.request(method, path, headers=headers, json={})
                if (method, template) in public or (method == "HEAD" and ("GET", template) in public):
                    assert r.status_code != 401, (method, path, headers, r.text)
                    continue
                assert r.status_code == 401, (method, path, headers, r.text)
                assert r.headers["www-authenticate"] == "Bearer"
                assert method == "HEAD" or "token" in r.json()["detail"]  # a HEAD answer has no body
        for headers in BAD_CREDENTIALS:  # the static files are public
            assert c.get("/static/app.js", headers=headers).status_code != 401
        assert recorder.state != RECORDING  # nothing reached the recorder
        assert c.get("/api/status", headers=AUTH).json()["state"] in ("ready", "degraded")


def test_public_status_when_the_config_allows_it(recorder: Recorder) -> None:
    with _client(recorder, WebSettings(public_status=True)) as c:
        assert c.get("/api/status").status_code == 200
        assert c.get("/api/sessions").status_code == 401  # only the read-only status is public
        assert c.post("/api/recording/start").status_code == 401


def test_failed_authentications_lock_the_client_out(recorder: Recorder) -> None:
    settings = WebSettings(auth_failures=3, auth_window_s=60)
    app = create_app(recorder, token=TOKEN, settings=settings)
    with TestClient(app, client=("10.0.0.7", 5000)) as guesser, TestClient(app, client=("10.0.0.8", 5000)) as other:
        for _ in range(3):
            assert guesser.get("/api/status", headers={"Authorization": "Bearer guess"}).status_code == 401
        r = guesser.get("/api/status", headers={"Authorization": "Bearer guess"})
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 60
        # during the lockout even the right token is refused, and so is everything else
        assert guesser.get("/api/status", headers=AUTH).status_code == 429
        assert guesser.get("/api/health").status_code == 429
        # another address is not affected
        assert other.get("/api/status", headers=AUTH).status_code == 200


def _get(port: int, path: str, headers: dict[str, str], source: str = "127.0.0.1") -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10, source_address=(source, 0))
    try:
        conn.request("GET", path, headers=headers)
        return conn.getresponse().status
    finally:
        conn.close()


def test_x_forwarded_for_is_not_trusted(recorder: Recorder) -> None:
    """A real server on loopback (where uvicorn would trust the header by default, as through a tunnel)."""
    app = create_app(recorder, token=TOKEN, settings=WebSettings(auth_failures=10, auth_window_s=60))
    server = ApiServer(app, "127.0.0.1", 0)
    server.start()
    try:
        # the header names another address each time: the guesses still count against the peer
        codes = [_get(server.port, "/api/status", {"Authorization": "Bearer guess", "X-Forwarded-For": f"10.9.0.{i}"})
                 for i in range(12)]
        assert codes == [401] * 10 + [429] * 2, codes
        assert _get(server.port, "/api/status", {**AUTH, "X-Forwarded-For": "10.9.0.99"}) == 429
        # the header named 127.0.0.2 eleven times: that address is not locked out
        assert app.state.auth.throttle.retry_after("127.0.0.2") is None
        assert all(app.state.auth.throttle.retry_after(f"10.9.0.{i}") is None for i in range(12))
        framed = create_app(recorder, token=TOKEN, settings=WebSettings(auth_failures=10, auth_window_s=60))
        second = ApiServer(framed, "127.0.0.1", 0)
        second.start()
        try:
            for _ in range(11):
                _get(second.port, "/api/status", {"Authorization": "Bearer guess", "X-Forwarded-For": "127.0.0.2"})
            assert framed.state.auth.throttle.retry_after("127.0.0.2") is None
            assert _get(second.port, "/api/status", AUTH, source="127.0.0.2") == 200
            assert _get(second.port, "/api/status", AUTH) == 429  # the peer that guessed
        finally:
            second.stop()
    finally:
        server.stop()


def test_the_lockout_ends_when_the_window_passes() -> None:
    now = [1000.0]
    throttle = AuthThrottle(failures=2, window_s=10, clock=lambda: now[0])
    assert not throttle.failed("a") and not throttle.failed("a")
    now[0] += 11  # those two left the window
    assert not throttle.failed("a") and not throttle.failed("a")
    assert throttle.failed("a")  # the third within 10 s
    assert throttle.retry_after("a") == pytest.approx(10) and throttle.retry_after("b") is None
    now[0] += 9.5
    assert throttle.retry_after("a") == pytest.approx(0.5)
    now[0] += 1
    assert throttle.retry_after("a") is None and not throttle.failed("a")


def test_no_cors(recorder: Recorder) -> None:
    with _client(recorder) as c:
        r = c.get("/api/status", headers={**AUTH, "Origin": "http://evil.example"})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
        pre = c.options("/api/recording/start", headers={
            "Origin": "http://evil.example", "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "authorization,content-type"})
        assert pre.status_code in (401, 405) and not any(h.startswith("access-control-") for h in pre.headers)


# -- headers, page ---------------------------------------------------------------------------------
def test_page_and_security_headers(recorder: Recorder) -> None:
    with _client(recorder) as c:
        page = c.get("/")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert page.headers["x-content-type-options"] == "nosniff"
        assert page.headers["content-security-policy"] == (
            "default-src 'self'; img-src 'self' blob:; style-src 'self'; script-src 'self'; "
            "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
        assert page.headers["referrer-policy"] == "no-referrer" and page.headers["x-frame-options"] == "DENY"
        assert c.get("/api/status", headers=AUTH).headers["cache-control"] == "no-store"
        assert c.get("/api/nothing", headers=AUTH).headers["cache-control"] == "no-store"
        assert c.get("/static/../app.py").status_code == 404  # no way out of the static folder
        assert c.get("/static/%2e%2e/app.py").status_code == 404


# -- control ---------------------------------------------------------------------------------------
def test_start_stop_next_and_monitor(recorder: Recorder) -> None:
    with _client(recorder) as c:
        assert c.put("/api/next", headers=AUTH, json={"kind": "mapping", "task": "shelf"}).json() == {
            "kind": "mapping", "task": "shelf"}
        assert c.put("/api/next", headers=AUTH, json={}).json() == {"kind": "mapping", "task": "shelf"}
        assert c.post("/api/recording/stop", headers=AUTH).status_code == 409  # nothing records
        sid = c.post("/api/recording/start", headers=AUTH).json()["session_id"]
        again = c.post("/api/recording/start", headers=AUTH, json={"kind": "calibration"})
        assert again.status_code == 409 and "recording" in again.json()["detail"]
        status = c.get("/api/status", headers=AUTH).json()
        assert status["state"] == "recording" and status["session_id"] == sid
        assert {"battery", "minutes_left", "free_bytes", "audio_level_dbfs", "next_task"} <= set(status)
        assert _until(lambda: c.get("/api/status", headers=AUTH).json()["frames"] >= 5, 5)
        stopped = c.post("/api/recording/stop", headers=AUTH).json()
        assert stopped["session_id"] == sid and stopped["counts"]["frames"] >= 5
        assert c.post("/api/monitor", headers=AUTH, json={"enabled": True}).json() == {"monitor": True}
        assert c.post("/api/monitor", headers=AUTH, json={"enabled": False}).json() == {"monitor": False}
        for loose in ("maybe", "yes", "true", 1, 0, "on", None):  # only JSON true/false
            assert c.post("/api/monitor", headers=AUTH, json={"enabled": loose}).status_code == 422, loose
    manifest = Session.open(recorder.config.storage.data_dir / SESSIONS_DIR / sid).manifest
    assert manifest["kind"] == "mapping" and manifest["task"] == "shelf"


def test_a_full_disk_is_507(tmp_path: Path) -> None:
    config = with_overrides(DaemonConfig(), storage={"data_dir": tmp_path, "min_free_mb": 100, "stop_free_mb": 0},
                            gopro={"enabled": False})
    rec = Recorder(config, None, SimTactileCamera(CameraConfig(warmup_s=0.2), frames=JPEGS),
                   SimAudioSource(AudioConfig()), free=lambda _path: 5 << 20)
    rec.start()
    try:
        with _client(rec) as c:
            r = c.post("/api/recording/start", headers=AUTH)
            assert r.status_code == 507 and "MiB free" in r.json()["detail"]
    finally:
        rec.shutdown()


def test_sim_button(recorder: Recorder) -> None:
    with _client(recorder) as c:
        assert c.post("/api/sim/button", headers=AUTH, json={"press": "short"}).json() == {"pressed": "short"}
        assert _until(lambda: recorder.state == RECORDING, 5)
        assert c.post("/api/sim/button", headers=AUTH, json={"press": "sideways"}).status_code == 422
        c.post("/api/sim/button", headers=AUTH, json={"press": "short"})
        assert _until(lambda: recorder.state != RECORDING and recorder.status().last_session is not None, 10)
    without = TestClient(create_app(recorder, token=TOKEN))
    assert without.post("/api/sim/button", headers=AUTH, json={"press": "short"}).status_code == 404


# -- sessions --------------------------------------------------------------------------------------
def test_sessions_list_detail_and_patch(recorder: Recorder) -> None:
    with _client(recorder) as c:
        first = _record(c, task="pick cup")
        second = _record(c)
        listed = c.get("/api/sessions", headers=AUTH).json()["sessions"]
        assert [s["session_id"] for s in listed] == [second, first]  # newest first
        s = listed[1]
        assert s["task"] == "pick cup" and s["state"] == "complete" and s["kind"] == "demonstration"
        assert 0.4 < s["duration_s"] < 5 and s["frames"] >= 5 and s["size_bytes"] > 1000
        assert s["synced"] is False and s["recovered"] is False and s["discarded"] is False
        detail = c.get(f"/api/sessions/{first}", headers=AUTH).json()
        assert detail["summary"] == s and detail["manifest"]["session_id"] == first
        patched = c.patch(f"/api/sessions/{first}", headers=AUTH, json={"task": "pick mug", "notes": "a\n\tb"})
        assert patched.status_code == 200 and patched.json()["task"] == "pick mug"
        notes_only = c.patch(f"/api/sessions/{first}", headers=AUTH, json={"notes": "only notes"})
        assert notes_only.json()["task"] == "pick mug"
        manifest = json.loads((recorder.config.storage.data_dir / SESSIONS_DIR / first / MANIFEST).read_text())
        assert manifest["task"] == "pick mug" and manifest["notes"] == "only notes"
        assert manifest["files"]  # the finished session's digests are untouched


@pytest.mark.parametrize("body", [{}, {"task": None}, {"task": "x" * 201}, {"notes": "n" * 5001},
                                  {"task": "bell\x07"}, {"notes": "nul\x00"}, {"task": "\ud800"},
                                  {"task": "gpj.\u202eexe"}, {"notes": "zero\u200bwidth"}, {"task": "\ufeffbom"},
                                  {"notes": "lrm\u200e"}, {"task": "\u2066isolate\u2069"},
                                  {"task": 5}, {"label": "x"}, [1, 2], "text"])
def test_bad_patches_are_422(recorder: Recorder, body: object) -> None:
    with _client(recorder) as c:
        sid = _record(c, 0.3)
        r = c.patch(f"/api/sessions/{sid}", headers={**AUTH, "Content-Type": "application/json"},
                    content=json.dumps(body).encode())
        assert r.status_code == 422, r.text
        assert isinstance(r.json()["detail"], str) and r.json()["detail"]


def test_session_ids_are_validated(recorder: Recorder) -> None:
    with _client(recorder) as c:
        for bad in ["abc", "20250101T120000Z-00FF", "20250101T120000Z-00ff.json", "..", "%2e%2e",
                    "20250101T120000Z-00ff%00"]:
            r = c.get(f"/api/sessions/{bad}", headers=AUTH)
            assert r.status_code in (404, 422), (bad, r.status_code)
            assert isinstance(r.json()["detail"], str)
        assert c.get("/api/sessions/abc", headers=AUTH).status_code == 422
        assert c.get(f"/api/sessions/{SID}%0A", headers=AUTH).status_code == 422  # a trailing newline
        assert c.patch(f"/api/sessions/{SID}%0A", headers=AUTH, json={"task": "x"}).status_code == 422
        unknown = c.get("/api/sessions/20250101T120000Z-00ff", headers=AUTH)
        assert unknown.status_code == 404 and "20250101T120000Z-00ff" in unknown.json()["detail"]
        r = c.patch("/api/sessions/20250101T120000Z-00ff", headers=AUTH, json={"task": "x"})
        assert r.status_code == 404


def test_a_session_still_recording_cannot_be_patched(recorder: Recorder) -> None:
    with _client(recorder) as c:
        sid = c.post("/api/recording/start", headers=AUTH).json()["session_id"]
        try:
            listed = c.get("/api/sessions", headers=AUTH).json()["sessions"]
            assert listed[0]["session_id"] == sid and listed[0]["state"] == "recording"
            assert c.get(f"/api/sessions/{sid}", headers=AUTH).json()["summary"]["state"] == "recording"
            r = c.patch(f"/api/sessions/{sid}", headers=AUTH, json={"task": "too early"})
            assert r.status_code == 409 and "recording" in r.json()["detail"]
        finally:
            c.post("/api/recording/stop", headers=AUTH)
        assert c.patch(f"/api/sessions/{sid}", headers=AUTH, json={"task": "now"}).status_code == 200


def test_a_trailing_newline_is_not_a_session_id(tmp_path: Path) -> None:
    index = SessionIndex(tmp_path)
    for bad in (f"{SID}\n", f"\n{SID}", f"{SID}\n\n", f"{SID}x"):
        with pytest.raises(ValueError, match="not a session id"):
            index.folder(bad)
    _fake_session(tmp_path, SID)
    _fake_session(tmp_path, f"{SID}\n")  # a folder named so is not a session either
    assert [s["session_id"] for s in index.list()] == [SID]


def _fake_session(root: Path, sid: str) -> None:
    folder = root / SESSIONS_DIR / sid
    folder.mkdir(parents=True)
    (folder / MANIFEST).write_text(json.dumps({
        "format": "polyumi-session", "format_version": 1, "session_id": sid, "state": "complete", "kind": "mapping",
        "task": "t", "notes": "", "start": {"monotonic_ns": 0, "utc": "2025-01-01T00:00:00Z"},
        "stop": {"monotonic_ns": 2_000_000_000}, "counts": {"frames": 40},
        "files": {"tactile.mjpeg": {"size": 1000, "sha256": "0"}}, "synced": True}))


def test_listing_many_sessions_reads_each_manifest_once(tmp_path: Path) -> None:
    for i in range(1000):
        _fake_session(tmp_path, f"20250101T{i // 60:02d}{i % 60:02d}00Z-{i:04x}")
    index = SessionIndex(tmp_path)
    listed = index.list()
    assert len(listed) == 1000 and index.reads == 1000
    assert listed[0]["session_id"] == "20250101T163900Z-03e7" and listed[0]["synced"] is True
    assert listed[0]["duration_s"] == 2.0 and listed[0]["size_bytes"] > 1000
    t0 = time.perf_counter()
    again = index.list()
    elapsed = time.perf_counter() - t0
    assert again == listed and index.reads == 1000, "an unchanged manifest is not read again"
    assert elapsed < 2.0, elapsed  # 1000 stat calls (generous: a loaded CI machine)
    index.patch("20250101T000000Z-0000", notes="checked")
    assert index.list()[-1]["notes"] == "checked" and index.reads == 1001


def test_non_finite_numbers_in_a_manifest_become_null(recorder: Recorder) -> None:
    root = recorder.config.storage.data_dir
    folder = root / SESSIONS_DIR / SID
    folder.mkdir(parents=True)
    (folder / MANIFEST).write_text(json.dumps({  # json.dump writes NaN and Infinity unless told not to
        "format": "polyumi-session", "format_version": 1, "session_id": SID, "state": "complete", "kind": "mapping",
        "task": "t", "notes": "", "start": {"monotonic_ns": math.inf, "utc": "2025-01-01T00:00:00Z"},
        "stop": {"monotonic_ns": math.inf}, "counts": {"frames": 3, "audio_samples": math.nan},
        "audio": {"sample_rate": -math.inf}, "lighting": {"duty": [0.5, math.nan, -math.inf]},
        "gopro": {"battery": {"percent": math.nan}}}, allow_nan=True))
    assert "Infinity" in (folder / MANIFEST).read_text() and "NaN" in (folder / MANIFEST).read_text()
    with _client(recorder, raise_server_exceptions=False) as c:
        listed = c.get("/api/sessions", headers=AUTH)
        assert listed.status_code == 200, listed.text
        summary = next(s for s in _strict_json(listed.text)["sessions"] if s["session_id"] == SID)  # type: ignore[index]
        assert summary["duration_s"] is None and summary["frames"] == 3
        detail = c.get(f"/api/sessions/{SID}", headers=AUTH)
        assert detail.status_code == 200, detail.text
        manifest = _strict_json(detail.text)["manifest"]  # type: ignore[index]
        assert manifest["start"]["monotonic_ns"] is None and manifest["lighting"]["duty"] == [0.5, None, None]
        assert manifest["gopro"]["battery"]["percent"] is None
        patched = c.patch(f"/api/sessions/{SID}", headers=AUTH, json={"notes": "checked"})
        assert patched.status_code == 200, patched.text
        assert _strict_json(patched.text)["duration_s"] is None  # type: ignore[index]
        events = _events(c, 2)  # parsed strictly
        sessions = next(data for name, data in events if name == "sessions")
        assert any(s["session_id"] == SID and s["duration_s"] is None
                   for s in sessions["sessions"])  # type: ignore[index]


def test_the_session_list_limit(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)  # never started: the API only reads the data directory
    for i in range(5):
        _fake_session(tmp_path, f"20250101T12000{i}Z-000{i}")
    c = TestClient(create_app(rec, token=TOKEN))
    everything = c.get("/api/sessions", headers=AUTH).json()
    assert everything["total"] == 5 and len(everything["sessions"]) == 5
    two = c.get("/api/sessions?limit=2", headers=AUTH).json()
    assert two == {"sessions": everything["sessions"][:2], "total": 5}  # the newest two
    assert c.get("/api/sessions?limit=1000", headers=AUTH).json() == everything
    for bad in ("0", "-1", "1001", "x", "1.5"):
        r = c.get(f"/api/sessions?limit={bad}", headers=AUTH)
        assert r.status_code == 422 and "limit" in r.json()["detail"], (bad, r.text)


# -- body limits and bad input ---------------------------------------------------------------------
def test_request_size_limits(recorder: Recorder) -> None:
    with _client(recorder) as c:
        big = json.dumps({"task": "x" * 20_000}).encode()
        r = c.post("/api/recording/start", headers={**AUTH, "Content-Type": "application/json"}, content=big)
        assert r.status_code == 413 and "16384" in r.json()["detail"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: the body is cut off while it streams
            yield b'{"notes": "'
            for _ in range(40):
                yield b"n" * 1000
            yield b'"}'

        r = c.post("/api/monitor", headers={**AUTH, "Content-Type": "application/json"}, content=chunks())
        assert r.status_code == 413
        r = c.post("/api/monitor", headers={**AUTH, "Content-Type": "application/json", "Content-Length": "x"},
                   content=b'{"enabled": true}')
        assert r.status_code == 400 and "Content-Length" in r.json()["detail"]
        assert recorder.state != RECORDING


@pytest.mark.parametrize("content", [b"{", b"null", b"[]", b'{"kind": "nap"}', b'{"task": "' + b"x" * 201 + b'"}',
                                     b"\xff\xfe", b'{"kind": "demonstration", "extra": 1}'])
def test_malformed_start_bodies_are_4xx(recorder: Recorder, content: bytes) -> None:
    with _client(recorder) as c:
        r = c.post("/api/recording/start", headers={**AUTH, "Content-Type": "application/json"}, content=content)
        if content == b"null":  # no body: start with the next session's kind and task
            assert r.status_code == 200
            c.post("/api/recording/stop", headers=AUTH)
        else:
            assert r.status_code == 422, r.text
            assert isinstance(r.json()["detail"], str)


def test_an_unexpected_error_is_logged_and_500(recorder: Recorder, monkeypatch: pytest.MonkeyPatch,
                                               caplog: pytest.LogCaptureFixture) -> None:
    def broken() -> None:
        raise RuntimeError("a bug")

    monkeypatch.setattr(recorder, "status", broken)
    with _client(recorder, raise_server_exceptions=False) as c, caplog.at_level(logging.ERROR):
        r = c.get("/api/status", headers=AUTH)
    assert r.status_code == 500 and r.json() == {"detail": "internal error; see the daemon's log"}
    assert any(rec.exc_info and "a bug" in str(rec.exc_info[1]) for rec in caplog.records)


def test_bad_requests_never_disturb_a_recording(recorder: Recorder) -> None:
    with _client(recorder) as c:
        sid = c.post("/api/recording/start", headers=AUTH).json()["session_id"]
        frames_before = recorder.status().frames
        bad: list[tuple[str, str, dict[str, str], bytes]] = [
            ("POST", "/api/recording/start", {}, b""),
            ("POST", "/api/recording/start", AUTH, b"{"),
            ("POST", "/api/recording/start", AUTH, b'{"kind": 5}'),
            ("PUT", "/api/next", AUTH, b'{"kind": "x"}'),
            ("PUT", "/api/next", AUTH, b'{"task": "\\u0000"}'),
            ("PATCH", f"/api/sessions/{sid}", AUTH, b'{"task": "mid-recording"}'),
            ("PATCH", "/api/sessions/..%2f..%2fetc", AUTH, b'{"task": "x"}'),
            ("GET", "/api/sessions/" + "9" * 500, AUTH, b""),
            ("POST", "/api/monitor", AUTH, b"x" * 30_000),
            ("POST", "/api/sim/button", AUTH, b'{"press": "double"}'),
            ("DELETE", "/api/status", AUTH, b""),
            ("GET", "/api/status?x=%ff%fe", {"Authorization": "Bearer \u00e9"}, b""),
        ]
        for _ in range(5):
            for method, path, headers, body in bad:
                sent = {"Content-Type": "application/json", **headers}
                raw = {k.encode(): v.encode("latin-1") for k, v in sent.items()}
                r = c.request(method, path, headers=raw, content=body)
                assert 400 <= r.status_code < 500, (method, path, r.status_code, r.text)
        assert _until(lambda: recorder.status().frames > frames_before, 5)
        status = recorder.status()
        assert status.state == RECORDING and status.session_id == sid and status.frames > frames_before
        assert status.dropped_frames == 0
        stopped = c.post("/api/recording/stop", headers=AUTH).json()
    assert stopped["counts"]["dropped_frames"] == 0
    assert Session.open(recorder.config.storage.data_dir / SESSIONS_DIR / sid).state == "complete"


# -- preview and events ----------------------------------------------------------------------------
def test_preview_jpg(tmp_path: Path, recorder: Recorder) -> None:
    idle = _recorder(tmp_path / "idle")  # never started: no frame yet
    r = TestClient(create_app(idle, token=TOKEN)).get("/api/preview.jpg", headers=AUTH)
    assert r.status_code == 503 and "frame" in r.json()["detail"]
    with _client(recorder) as c:
        r = c.get("/api/preview.jpg", headers=AUTH)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg" and r.content in JPEGS
        assert r.headers["cache-control"] == "no-store"


def _parts(c: TestClient, count: int, deadline_s: float = 20.0,
           path: str = "/api/preview") -> list[tuple[dict[str, str], bytes]]:
    """The first `count` parts of the preview; after `deadline_s` the streams are ended, so this never hangs."""
    parts: list[tuple[dict[str, str], bytes]] = []
    timer = threading.Timer(deadline_s, c.app.state.streams.stop)  # type: ignore[attr-defined]
    timer.start()
    try:
        _read_parts(c, count, parts, path)
    finally:
        timer.cancel()
    return parts


def _read_parts(c: TestClient, count: int, parts: list[tuple[dict[str, str], bytes]],
                path: str = "/api/preview") -> None:
    with c.stream("GET", path, headers=AUTH) as r:
        assert r.status_code == 200
        assert r.headers["content-type"] == "multipart/x-mixed-replace; boundary=frame"
        buf = b""
        for chunk in r.iter_bytes():
            buf += chunk
            while b"\r\n\r\n" in buf:
                head, rest = buf.split(b"\r\n\r\n", 1)
                lines = head.decode().split("\r\n")
                assert lines[0] == "--frame"
                headers = dict(line.split(": ", 1) for line in lines[1:])
                size = int(headers["Content-Length"])
                if len(rest) < size + 2:
                    break
                parts.append((headers, rest[:size]))
                buf = rest[size + 2:]
            if len(parts) >= count:
                return


@pytest.mark.parametrize(("preview_fps", "path"), [
    (10.0, "/api/preview"),  # the daemon's rate
    (0.5, "/api/preview?fps=10"),  # a client's own (polyumi deploy asks for 10): 4 parts at 0.5 fps take 6 s
])
def test_preview_stream(tmp_path: Path, preview_fps: float, path: str) -> None:
    # Every frame a distinct JPEG: the preview sends a frame it has not sent (the camera's 20 fps
    # against the preview's 10 would otherwise land on the same one of two frames again and again).
    unique = [b"\xff\xd8\xff\xe0frame%04d\xff\xd9" % i for i in range(400)]
    rec = _recorder(tmp_path, frames=unique)
    rec.start()
    try:
        assert _until(lambda: rec.latest_jpeg is not None, 5)
        with _client(rec, WebSettings(preview_fps=preview_fps)) as c:
            for bad in ("50", "0.1", "x"):  # a client's rate stays within the daemon's bounds
                assert c.get(f"/api/preview?fps={bad}", headers=AUTH).status_code == 422
            t0 = time.monotonic()
            parts = _parts(c, 4, path=path)
            elapsed = time.monotonic() - t0
        assert len(parts) == 4, f"{len(parts)} parts before the deadline"
        assert all(h["Content-Type"] == "image/jpeg" and body in unique for h, body in parts)
        assert len({body for _, body in parts}) == 4  # each part a new frame
        # at most 10 parts a second: 4 parts take at least 3 periods; far below the 6 s of 0.5 fps
        assert 0.25 <= elapsed < 5.0, elapsed
        assert rec.status().dropped_frames == 0
    finally:
        rec.shutdown()


def test_the_preview_reader_gives_up_at_its_deadline(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    rec.latest_jpeg = JPEGS[0]  # never started: one frame and never another
    with _client(rec, WebSettings(preview_fps=10)) as c:
        t0 = time.monotonic()
        parts = _parts(c, 3, deadline_s=1.0)
        elapsed = time.monotonic() - t0
    assert [body for _, body in parts] == [JPEGS[0]] and elapsed < 10


def _events(c: TestClient, wanted: int, action: object = None) -> list[tuple[str, object]]:
    events: list[tuple[str, object]] = []
    with c.stream("GET", "/api/events", headers=AUTH) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        name = ""
        for line in r.iter_lines():
            if line.startswith("event: "):
                name = line[7:]
            elif line.startswith("data: "):
                events.append((name, _strict_json(line[6:])))
                if len(events) == 2 and callable(action):
                    action()
                if len(events) >= wanted:
                    break
    return events


def test_event_stream_status_and_sessions(recorder: Recorder) -> None:
    with _client(recorder) as c:
        sid = _record(c, 0.3)
        events = _events(c, 2)
        assert events[0][0] == "status" and events[0][1]["state"] in ("ready", "degraded")  # type: ignore[index]
        assert events[1] == ("sessions", {"sessions": c.get("/api/sessions", headers=AUTH).json()["sessions"]})

        def patch() -> None:
            threading.Thread(target=lambda: c.patch(f"/api/sessions/{sid}", headers=AUTH,
                                                    json={"task": "relabelled"})).start()

        seen: list[tuple[str, object]] = []
        with c.stream("GET", "/api/events", headers=AUTH) as r:
            name = ""
            for line in r.iter_lines():
                if line.startswith("event: "):
                    name = line[7:]
                elif line.startswith("data: "):
                    seen.append((name, json.loads(line[6:])))
                    if len(seen) == 2:
                        patch()
                    if name == "sessions" and len(seen) > 2:
                        break
                    assert len(seen) < 100, "no sessions event after the patch"
        last = seen[-1][1]
        assert isinstance(last, dict) and last["sessions"][0]["task"] == "relabelled"
        statuses = [e for e in seen if e[0] == "status"]
        assert len(statuses) >= 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_streams_end_when_the_server_stops(recorder: Recorder) -> None:
    app = create_app(recorder, token=TOKEN)
    server = ApiServer(app, "127.0.0.1", _free_port())
    server.start()
    received: list[bytes] = []
    ended = threading.Event()

    def hold(path: str) -> None:
        req = urllib.request.Request(f"http://127.0.0.1:{server.port}{path}", headers=AUTH)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                while chunk := r.read1(65536):
                    received.append(chunk)
        except OSError:
            pass
        finally:
            ended.set()

    readers = [threading.Thread(target=hold, args=(p,), daemon=True) for p in ("/api/events", "/api/preview")]
    for t in readers:
        t.start()
    try:
        assert _until(lambda: app.state.stream_hub.open_streams == 2 and len(received) >= 2, 10)
    finally:
        t0 = time.monotonic()
        server.stop()
        stopped_in = time.monotonic() - t0
    for t in readers:
        t.join(timeout=10)
    assert not any(t.is_alive() for t in readers) and app.state.stream_hub.open_streams == 0
    assert stopped_in < 2.5, stopped_in  # the streams ended themselves (uvicorn waits for open answers)


def test_a_client_going_away_ends_its_stream(recorder: Recorder) -> None:
    app = create_app(recorder, token=TOKEN)
    server = ApiServer(app, "127.0.0.1", _free_port())
    server.start()
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            s.sendall(f"GET /api/events HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode())
            assert b"200" in s.recv(4096)
            assert _until(lambda: app.state.stream_hub.open_streams == 1, 5)
        assert _until(lambda: app.state.stream_hub.open_streams == 0, 5)
    finally:
        server.stop()
