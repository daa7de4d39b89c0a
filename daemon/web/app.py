"""The daemon's HTTP API and the status page (docs/web-api.md).

Every route only reads `Recorder.status()` / `Recorder.latest_jpeg`, taps the captured audio or
calls a `Recorder` method; the web layer owns no hardware. Control and data endpoints need the
Bearer token. Bad input of any kind gets a 4xx with a plain-words `detail`: request bodies are
capped by a pure ASGI middleware (413), models bound every field (422), daemon errors map onto
409/503/507, and a locked-out client gets 429 before anything runs. No CORS: a page from another
origin cannot read the answers, and a preflight is never granted.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import operator
import threading
import types
import typing
import unicodedata
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictBool, create_model, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from polyumi.daemon.config import MAX_PREVIEW_FPS, MIN_PREVIEW_FPS, WebSettings
from polyumi.daemon.errors import DaemonError, DiskFullError, StateError
from polyumi.daemon.recorder import Recorder, RecorderStatus
from polyumi.daemon.web import auth
from polyumi.daemon.web.export import export_router
from polyumi.daemon.web.sessions import SESSION_ID_PATTERN, SessionIndex, SessionNotFound, finite, valid_id
from polyumi.daemon.web.streams import BOUNDARY, StreamControl, Streams, status_dict

logger = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
CSP = ("default-src 'self'; img-src 'self' blob:; style-src 'self'; script-src 'self'; "
       "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
PAGE_HEADERS = [(b"x-content-type-options", b"nosniff"), (b"content-security-policy", CSP.encode()),
                (b"referrer-policy", b"no-referrer"), (b"x-frame-options", b"DENY")]
TASK_MAX = 200
NOTES_MAX = 5000
SESSIONS_LIMIT_MAX = 1000
Kind = Literal["demonstration", "mapping", "calibration"]


# -- request and answer models ---------------------------------------------------------------------
def _plain_text(value: str) -> str:
    """Reject control characters (tab and newline excepted), lone surrogates and format characters.

    Format characters (category Cf: bidi overrides such as U+202E, zero-width spaces and joiners)
    make a label display as something other than what it holds.
    """
    for ch in value:
        if ch not in "\n\t" and unicodedata.category(ch) in ("Cc", "Cs", "Cf"):
            raise ValueError(f"control or format character U+{ord(ch):04X} is not allowed (only newline and tab)")
    return value


Task = Annotated[str, Field(max_length=TASK_MAX, description="Task label, at most 200 characters."),
                 AfterValidator(_plain_text)]
Notes = Annotated[str, Field(max_length=NOTES_MAX, description="Free notes, at most 5000 characters."),
                  AfterValidator(_plain_text)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StartRequest(_Body):
    """Optional kind and task label of the session to start (else the next session's)."""

    kind: Kind | None = None
    task: Task | None = None


class NextRequest(_Body):
    """Kind and task label of the next session; a field left out stays as it is."""

    kind: Kind | None = None
    task: Task | None = None


class MonitorRequest(_Body):
    """Live headphone monitoring of the contact channel."""

    enabled: StrictBool  # "yes", 1 or "true" are refused (422), not read as true


class PatchRequest(_Body):
    """New task label and/or notes of a finished session."""

    task: Task | None = None
    notes: Notes | None = None

    @model_validator(mode="after")
    def _something(self) -> PatchRequest:
        if self.task is None and self.notes is None:
            raise ValueError("give task, notes or both")
        return self


class Press(_Body):
    """A simulated button press."""

    press: Literal["short", "long"]


class ErrorDetail(BaseModel):
    """Every error answer."""

    detail: str


class Health(BaseModel):
    ok: bool


class Started(BaseModel):
    session_id: str


class Stopped(BaseModel):
    session_id: str
    counts: dict[str, Any]


class NextSession(BaseModel):
    kind: str
    task: str


class MonitorState(BaseModel):
    monitor: bool


class Pressed(BaseModel):
    pressed: str


class SessionSummary(BaseModel):
    """One entry of the session list."""

    session_id: str
    kind: str
    task: str
    notes: str
    state: str
    start_utc: str | None
    duration_s: float | None
    size_bytes: int
    frames: int
    synced: bool
    recovered: bool
    discarded: bool


class SessionList(BaseModel):
    sessions: list[SessionSummary]
    total: int = Field(description="Sessions in all, also when `limit` leaves some out.")


class SessionDetail(BaseModel):
    summary: SessionSummary
    manifest: dict[str, Any]


def _nullable_floats(hint: Any) -> Any:
    """`hint` with every `float` made `float | None`: the API sends non-finite numbers as null."""
    if hint is float:
        return float | None
    args = typing.get_args(hint)
    if not args:
        return hint
    origin = typing.get_origin(hint)
    if origin in (types.UnionType, typing.Union):
        return functools.reduce(operator.or_, (_nullable_floats(a) for a in args))
    return origin[tuple(_nullable_floats(a) for a in args)]


def _status_model() -> type[BaseModel]:
    """The OpenAPI model of `GET /api/status`, made from `RecorderStatus` so the two cannot drift apart."""
    hints = typing.get_type_hints(RecorderStatus)
    fields: dict[str, Any] = {f.name: (_nullable_floats(hints[f.name]), ...)
                              for f in dataclasses.fields(RecorderStatus)}
    model: type[BaseModel] = create_model("Status", __config__=ConfigDict(extra="allow"),
                                          __doc__="`RecorderStatus` (daemon/recorder.py); fields may be added.",
                                          **fields)
    return model


Status = _status_model()


def _err(description: str) -> dict[str, Any]:
    return {"model": ErrorDetail, "description": description}


AUTH_ERRORS: dict[int | str, dict[str, Any]] = {
    401: _err("Missing or wrong token (`WWW-Authenticate: Bearer`)."),
    429: _err("Too many failed authentications from this address (`Retry-After`)."),
}
BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    400: _err("The body could not be read."),
    413: _err("The body is larger than `max_body_bytes`."),
    422: _err("The body or a parameter is invalid; `detail` says which and why."),
}
ID_ERRORS: dict[int | str, dict[str, Any]] = {
    404: _err("No such session."),
    422: _err("The session id does not have the form YYYYMMDDTHHMMSSZ-xxxx."),
}
SessionId = Annotated[str, PathParam(pattern=SESSION_ID_PATTERN, description="YYYYMMDDTHHMMSSZ-xxxx",
                                     examples=["20250101T120000Z-00ff"])]


# -- pure ASGI middleware --------------------------------------------------------------------------
class BodyTooLarge(HTTPException):
    """A request body beyond `max_body_bytes`."""

    def __init__(self, limit: int) -> None:
        super().__init__(status_code=413, detail=f"request body larger than {limit} bytes")


class BodyLimitMiddleware:
    """413 for a declared Content-Length over the limit; a streamed body is cut off at the limit."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = [v for k, v in scope["headers"] if k == b"content-length"]
        if declared:
            try:
                length = int(declared[0])
                if length < 0 or len(set(declared)) > 1:
                    raise ValueError
            except ValueError:
                await _reject(scope, receive, send, 400, "invalid Content-Length header")
                return
            if length > self.max_bytes:
                await _reject(scope, receive, send, 413, f"request body larger than {self.max_bytes} bytes")
                return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:  # read outside a route's body parsing (which answers 413 itself)
            if started:
                raise
            await _reject(scope, receive, send, 413, str(exc.detail))


class HeadersMiddleware:
    """`Cache-Control: no-store` on API answers and the page; security headers on everything."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope.get("path", "")
        cache = b"no-cache" if path.startswith("/static/") else b"no-store"

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"cache-control"]
                headers += [(b"cache-control", cache), *PAGE_HEADERS]
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


async def _reject(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
    await JSONResponse({"detail": detail}, status_code=status, headers={"Connection": "close"})(scope, receive, send)


# -- error answers ---------------------------------------------------------------------------------
def _safe(text: str, limit: int = 2000) -> str:
    """Text any client can decode (user input may hold lone surrogates), bounded."""
    text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _validation_detail(exc: RequestValidationError) -> str:
    parts = []
    for error in exc.errors()[:10]:
        loc_parts = list(error.get("loc", ()))
        msg = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        if error.get("type") == "json_invalid":  # the location's last part is the character offset
            at = loc_parts.pop() if len(loc_parts) > 1 else "?"
            msg = f"invalid JSON at character {at} ({error.get('ctx', {}).get('error', 'decode error')})"
        loc = ".".join(str(p)[:60] for p in loc_parts)
        parts.append(f"{loc}: {msg}" if loc else msg)
    return _safe("; ".join(parts) or "invalid request")


def _install_error_handlers(app: FastAPI) -> None:
    async def validation(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, RequestValidationError)
        return JSONResponse({"detail": _validation_detail(exc)}, status_code=422)

    async def http_error(_request: Request, exc: Exception) -> Response:
        assert isinstance(exc, StarletteHTTPException)
        if exc.status_code in (204, 304):
            return Response(status_code=exc.status_code, headers=exc.headers)
        return JSONResponse({"detail": _safe(str(exc.detail))}, status_code=exc.status_code, headers=exc.headers)

    async def daemon_error(_request: Request, exc: Exception) -> Response:
        code = 409 if isinstance(exc, StateError) else 507 if isinstance(exc, DiskFullError) else 503
        if code == 503:
            logger.warning("API: %s: %s", type(exc).__name__, exc)
        return JSONResponse({"detail": _safe(str(exc))}, status_code=code)

    async def not_found(_request: Request, exc: Exception) -> Response:
        return JSONResponse({"detail": _safe(str(exc.args[0]) if exc.args else "not found")}, status_code=404)

    async def unexpected(request: Request, exc: Exception) -> Response:
        logger.error("API: %s %s failed", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"detail": "internal error; see the daemon's log"}, status_code=500)

    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(DaemonError, daemon_error)
    app.add_exception_handler(SessionNotFound, not_found)
    app.add_exception_handler(Exception, unexpected)


# -- routes ----------------------------------------------------------------------------------------
def _json(content: Any, status_code: int = 200) -> JSONResponse:
    """A JSON answer; NaN and infinities (a manifest may hold them) become null rather than a 500."""
    return JSONResponse(finite(content), status_code=status_code)


_PRESSES = threading.Lock()


def _checked(session_id: str) -> str:
    """The id, checked again in Python (fullmatch) on top of the path pattern."""
    if not valid_id(session_id):
        raise HTTPException(status_code=422, detail="session_id: expected the form YYYYMMDDTHHMMSSZ-xxxx")
    return session_id


def _press(recorder: Recorder, kind: str) -> None:
    try:
        with _PRESSES:  # one at a time, as the real button's presses come from the MCU thread
            recorder.press(kind)
    except Exception:  # off the request thread: nobody else would see it
        logger.exception("simulated %s press failed", kind)


def _control_router(recorder: Recorder, index: SessionIndex, streams: Streams, sim: bool) -> APIRouter:
    router = APIRouter(prefix="/api", dependencies=[Depends(auth.require_token)], responses=AUTH_ERRORS)

    @router.post("/recording/start", response_model=Started, summary="Start a recording",
                 responses={**BODY_ERRORS, 409: _err("The state forbids it (detail says why)."),
                            503: _err("The session could not be created."), 507: _err("The disk is full.")})
    def start(body: Annotated[StartRequest | None, Body()] = None) -> Response:
        sid = recorder.start_recording(kind=body.kind if body else None, task=body.task if body else None,
                                       source="api")
        return _json({"session_id": sid})

    @router.post("/recording/stop", response_model=Stopped, summary="Stop the recording",
                 responses={409: _err("Nothing is recording."), 503: _err("Finalizing failed.")})
    def stop() -> Response:
        manifest = recorder.stop_recording(source="api")
        return _json({"session_id": manifest["session_id"], "counts": manifest["counts"]})

    @router.put("/next", response_model=NextSession, summary="Kind and task of the next session",
                responses=BODY_ERRORS)
    def set_next(body: NextRequest) -> Response:
        recorder.set_next(kind=body.kind, task=body.task)
        s = recorder.status()
        return _json({"kind": s.next_kind, "task": s.next_task})

    @router.post("/monitor", response_model=MonitorState, summary="Live headphone monitoring",
                 responses={**BODY_ERRORS, 503: _err("The audio device refused.")})
    def monitor(body: MonitorRequest) -> Response:
        recorder.set_monitor(body.enabled)
        return _json({"monitor": body.enabled})

    @router.get("/sessions", response_model=SessionList, summary="The sessions, newest first",
                responses={422: _err("`limit` is not an integer from 1 to 1000.")})
    def sessions(limit: Annotated[int | None, Query(ge=1, le=SESSIONS_LIMIT_MAX,
                                                    description="At most this many (the newest).")] = None
                 ) -> Response:
        listed = index.list()
        return _json({"sessions": listed if limit is None else listed[:limit], "total": len(listed)})

    @router.get("/sessions/{session_id}", response_model=SessionDetail, summary="One session and its manifest",
                responses={**ID_ERRORS, 503: _err("The manifest is unreadable.")})
    def session(session_id: SessionId) -> Response:
        summary, manifest = index.get(_checked(session_id))
        return _json({"summary": summary, "manifest": manifest})

    @router.patch("/sessions/{session_id}", response_model=SessionSummary, summary="Edit the task label or notes",
                  responses={**BODY_ERRORS, **ID_ERRORS, 409: _err("The session is still being recorded."),
                             503: _err("The manifest could not be written.")})
    def patch_session(session_id: SessionId, body: PatchRequest) -> Response:
        fields = {k: v for k, v in (("task", body.task), ("notes", body.notes)) if v is not None}
        return _json(index.patch(_checked(session_id), **fields))

    @router.get("/preview.jpg", summary="The latest tactile frame", response_class=Response,
                responses={200: {"content": {"image/jpeg": {}}, "description": "A JPEG."},
                           503: _err("No frame yet.")})
    def preview_jpg() -> Response:
        jpeg = recorder.latest_jpeg
        if jpeg is None:
            raise HTTPException(status_code=503, detail="no tactile frame yet")
        return Response(jpeg, media_type="image/jpeg")

    @router.get("/preview", summary="Live tactile preview (multipart JPEG)", response_class=StreamingResponse,
                responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}},
                                 "description": "One JPEG part per new frame, at most `fps` a second."}})
    async def preview(fps: Annotated[float | None, Query(
            ge=MIN_PREVIEW_FPS, le=MAX_PREVIEW_FPS,
            description="Frames per second for this client (default: the daemon's `preview_fps`); "
                        "`polyumi deploy` asks for 10")] = None) -> Response:
        return StreamingResponse(streams.preview(fps), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}")

    @router.get("/audio/live", summary="Live contact audio (raw s16le mono PCM)", response_class=StreamingResponse,
                responses={200: {"content": {"application/octet-stream": {}},
                                 "description": "The contact channel as it is captured: little-endian int16, "
                                                "mono, at `X-Sample-Rate` (16000 by default)."}})
    async def audio_live() -> Response:
        audio = recorder.config.audio
        return StreamingResponse(streams.audio_live(), media_type="application/octet-stream",
                                 headers={"X-Sample-Rate": str(audio.sample_rate), "X-Channels": "1",
                                          "X-Sample-Format": "s16le", "X-Accel-Buffering": "no"})

    @router.get("/events", summary="Live status and session list (server-sent events)",
                response_class=StreamingResponse,
                responses={200: {"content": {"text/event-stream": {}},
                                 "description": "`status` and `sessions` events, `: ping` comments."}})
    async def events() -> Response:
        return StreamingResponse(streams.events(), media_type="text/event-stream",
                                 headers={"X-Accel-Buffering": "no"})

    if sim:
        @router.post("/sim/button", response_model=Pressed, summary="Simulated button press (simulation only)",
                     responses=BODY_ERRORS)
        def button(body: Press) -> Response:
            # A press stops a recording, which waits for the writer: answer at once, press off-thread.
            threading.Thread(target=_press, args=(recorder, body.press), name="sim-press", daemon=True).start()
            return _json({"pressed": body.press})

    return router


def _status_router(recorder: Recorder, public: bool) -> APIRouter:
    router = APIRouter(prefix="/api", dependencies=[] if public else [Depends(auth.require_token)],
                       responses={} if public else AUTH_ERRORS)

    @router.get("/status", response_model=Status, summary="The gripper's live status")
    def status() -> Response:
        return _json(status_dict(recorder))

    return router


def _page_router() -> APIRouter:
    router = APIRouter()

    @router.get("/", include_in_schema=False)
    def page() -> Response:
        index = STATIC_DIR / "index.html"
        if not index.is_file():
            raise HTTPException(status_code=404, detail="the status page is not installed")
        return FileResponse(index, media_type="text/html")

    @router.get("/api/health", response_model=Health, summary="Liveness (no details, no token)")
    def health() -> Response:
        return _json({"ok": True})

    return router


def create_app(recorder: Recorder, *, token: str, settings: WebSettings = WebSettings(),
               sim: bool = False) -> FastAPI:
    """The FastAPI application for one recorder; `sim` adds `POST /api/sim/button`."""
    app = FastAPI(title="PolyUMI gripper", version="1", docs_url=None, redoc_url=None,
                  description="The gripper's status and control API; see docs/web-api.md.")
    throttle = auth.AuthThrottle(settings.auth_failures, settings.auth_window_s)
    control = StreamControl()
    index = SessionIndex(recorder.config.storage.data_dir, recording=lambda: _recording(recorder))
    streams = Streams(recorder, index, control, settings.preview_fps)
    app.state.auth = auth.TokenAuth(token, throttle)
    app.state.streams = control
    app.state.sessions = index
    app.state.stream_hub = streams
    _install_error_handlers(app)
    app.include_router(_page_router())
    app.include_router(_status_router(recorder, settings.public_status))
    app.include_router(_control_router(recorder, index, streams, sim))
    app.include_router(export_router(recorder, recorder.config.storage.data_dir))  # sync (docs/sync.md)
    app.mount("/static", StaticFiles(directory=STATIC_DIR, check_dir=False), name="static")
    # Outermost last: headers on every answer, then the lockout, then the body cap.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(auth.LockoutMiddleware, throttle=throttle)
    app.add_middleware(HeadersMiddleware)
    return app


def _recording(recorder: Recorder) -> tuple[str | None, float, int]:
    s = recorder.status()
    return s.session_id, s.elapsed_s, s.frames


class ApiServer:
    """uvicorn in a background thread, stopped with the daemon."""

    def __init__(self, app: FastAPI, host: str, port: int) -> None:
        import uvicorn

        # proxy_headers=False: uvicorn would otherwise take the client address from X-Forwarded-For
        # on connections from 127.0.0.1, and a local tunnel would let anyone dodge the throttle or
        # lock out an address of their choice. The throttle keys on the TCP peer only.
        self._server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning",
                                                     access_log=False, lifespan="off", proxy_headers=False,
                                                     timeout_graceful_shutdown=3))
        control = getattr(app.state, "streams", None)
        if isinstance(control, StreamControl):  # open streams end when the server stops
            control.attach(self._server)
        # Run off the main thread, uvicorn leaves the signals to the daemon (SIGTERM finalizes first).
        self._thread = threading.Thread(target=self._server.run, name="api", daemon=True)
        self.host, self.port = host, port

    @property
    def bound_port(self) -> int:
        """The port actually listened on (useful with port 0)."""
        for server in getattr(self._server, "servers", []):
            for sock in server.sockets:
                return int(sock.getsockname()[1])
        return self.port

    def start(self, timeout_s: float = 10.0) -> None:
        """Serve; returns once the socket listens."""
        import time

        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise OSError(f"the API server could not listen on {self.host}:{self.port}")
            time.sleep(0.02)
        self.port = self.bound_port  # with port 0, the one the system chose
        logger.info("API on http://%s:%d", self.host, self.port)

    def stop(self) -> None:
        """Stop serving; open streams end first."""
        self._server.should_exit = True
        self._thread.join(timeout=5)
