"""The status page in headless Chromium at phone size, against a real server and the simulated gripper.

Start, see the recording, stop, see the session, edit its label, reload with the remembered token, an old QR
link keeps the working token, and a wrong token gets the form, with no console error or CSP violation. The
first screen (360×740) holds the state, the button, the figures and the health strip. Missing values show "—",
screen readers hear each problem once, and a lockout counts down. Screenshots land in
`test-artifacts/status-page/` at the repo root. Skips when /usr/bin/chromium or playwright is missing.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import re
import signal
import threading
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from support import until

from polyumi.daemon.cli import simulated_devices
from polyumi.daemon.config import DaemonConfig, WebSettings, with_overrides
from polyumi.daemon.recorder import READY, Recorder

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "status-page"
TOKEN = "page-test-token-0123456789abcdef"
CSP = "default-src 'self'"
#: The usual process model (zygote, renderers). The browser once hung here now and then: it ran SCHED_FIFO 99,
#: inherited from the test thread that libfranka had made real-time (the FR3 tests run first), and its zygote
#: (spinning in the kernel while reaping a renderer) or the playwright driver (a busy loop) starved their
#: core. FrankyArm now keeps the caller's thread as it was, and conftest fails any test that leaves it
#: real-time.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
WAIT_MS = 15_000  # generous: a loaded 2-core machine runs the gripper, the server and Chromium
#: Starting or closing the browser takes a few seconds at most. Should either still hang, Chromium and the
#: playwright driver are killed past this: a start is tried once more, a close is done.
HANG_TIMEOUT_S = 30.0
logger = logging.getLogger(__name__)


def _config(tmp_path: Path) -> DaemonConfig:
    return with_overrides(DaemonConfig(), storage={"data_dir": tmp_path, "min_free_mb": 1, "stop_free_mb": 0},
                          camera={"warmup_s": 0.5},
                          gopro={"reconnect_min_s": 0.2, "reconnect_max_s": 0.5, "encoding_timeout_s": 3.0})


@pytest.fixture
def server(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, Recorder]]:
    """The simulated gripper behind the real uvicorn server; yields its base URL and the recorder.

    Parametrize indirectly with WebSettings to change the server's settings.
    """
    from polyumi.daemon.web.app import ApiServer, create_app

    settings = getattr(request, "param", WebSettings())
    config = _config(tmp_path / "data")
    with simulated_devices(config) as recorder:
        recorder.start()
        api = ApiServer(create_app(recorder, sim=True, token=TOKEN, settings=settings), "127.0.0.1", 0)
        api.start()
        try:
            assert until(lambda: recorder.state == READY, timeout=45), recorder.status()  # a loaded CI box
            yield f"http://127.0.0.1:{api.bound_port}", recorder
        finally:
            api.stop()
            recorder.shutdown()


def _get(base: str, path: str, token: str = TOKEN) -> Any:
    request = urllib.request.Request(base + path, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Any]:
    """Debian's Chromium through playwright, at phone size, with a fresh profile."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright (python) is not installed")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt install chromium)")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    profile = tmp_path / "chromium-profile"
    for attempt in (1, 2):
        pw = sync_api.sync_playwright().start()
        launch = functools.partial(
            pw.chromium.launch_persistent_context, str(profile), executable_path=str(CHROMIUM), headless=True,
            args=CHROMIUM_ARGS, viewport={"width": 360, "height": 740}, device_scale_factor=2, is_mobile=True,
            has_touch=True, locale="en-US")
        context, hung = _watched(pw, profile, launch)
        if not hung:
            break
        _stop(pw, hung)
        logger.warning("Chromium did not start within %.0f s (attempt %d); killed it", HANG_TIMEOUT_S, attempt)
    else:
        pytest.fail(f"Chromium hung starting, twice (killed after {HANG_TIMEOUT_S:.0f} s each)")
    try:
        yield context
    finally:
        _, hung = _watched(pw, profile, context.close)
        _stop(pw, hung)
        if hung:
            logger.warning("Chromium did not close within %.0f s; killed it and the playwright driver",
                           HANG_TIMEOUT_S)


def _watched(pw: Any, profile: Path, call: Callable[[], Any]) -> tuple[Any, bool]:
    """`call()` and whether it hung: past HANG_TIMEOUT_S Chromium and the driver are killed (`_kill_browser`),
    and the error that the kill makes the call raise is expected. Any other error stops playwright and is raised."""
    hung = threading.Event()

    def fire() -> None:
        hung.set()
        _kill_browser(profile)

    timer = threading.Timer(HANG_TIMEOUT_S, fire)
    timer.start()
    try:
        result = call()
    except Exception:
        if not hung.is_set():
            _stop(pw, False)
            raise
        result = None
    finally:
        timer.cancel()
    return result, hung.is_set()


def _stop(pw: Any, hung: bool) -> None:
    """Stop playwright; after a kill its driver is gone, and the error that says so is expected."""
    try:
        pw.stop()
    except Exception:
        if not hung:
            raise


def _kill_browser(profile: Path) -> None:
    """SIGKILL Chromium (every process started with this profile folder) and this process's playwright driver."""
    me = str(os.getpid())
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            parent = (proc / "stat").read_text().rsplit(")", 1)[1].split()[1]
        except OSError:
            continue
        if str(profile) in cmdline or (parent == me and "run-driver" in cmdline):
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(proc.name), signal.SIGKILL)


def _enforce_csp(context: Any, base: str) -> None:
    """Add the strictest policy, `default-src 'self'`, to the page's own (both are enforced): no inline code,
    no eval, no blob: or data: URLs may be needed."""

    def handle(route: Any) -> None:
        response = route.fetch()
        headers = {k.lower(): v for k, v in response.headers.items()}
        served = headers.get("content-security-policy")
        headers["content-security-policy"] = f"{served}, {CSP}" if served else CSP  # a list: every policy applies
        route.fulfill(response=response, headers=headers)

    context.route(re.compile(re.escape(base) + r"/(\?.*)?(#.*)?$"), handle)


def _on_first_screen(page: Any, selector: str) -> None:
    """The element lies inside the first 740 px of the page (scrolled to the top)."""
    page.evaluate("window.scrollTo(0, 0)")
    box = page.locator(selector).bounding_box()
    assert box is not None, selector
    assert box["y"] >= 0 and box["y"] + box["height"] <= 740, (selector, box)


def _sessions_fetches(page: Any) -> list[str]:
    """The page's GET /api/sessions requests, as they happen."""
    fetched: list[str] = []
    page.on("request", lambda r: fetched.append(r.url) if r.url.split("?")[0].endswith("/api/sessions") else None)
    return fetched


def _number(text: str) -> int:
    return int(re.sub(r"[^0-9]", "", text) or "0")


def _seconds(text: str) -> int:
    parts = [int(p) for p in text.strip().split(":")]
    total = 0
    for p in parts:
        total = total * 60 + p
    return total


def test_the_page_starts_and_stops_a_recording_and_edits_the_session(
        server: tuple[str, Recorder], browser: Any) -> None:
    from playwright.sync_api import expect

    base, recorder = server
    problems: list[str] = []
    _enforce_csp(browser, base)
    page = browser.pages[0] if browser.pages else browser.new_page()
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning")
            else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.set_default_timeout(WAIT_MS)
    sessions_fetched = _sessions_fetches(page)

    # The QR code's link: authorized at once, and the token leaves the address bar.
    page.goto(f"{base}/#token={TOKEN}")
    state = page.locator("#state")
    expect(state).to_have_text(re.compile("ready", re.I))
    assert "token" not in page.url
    assert page.evaluate("localStorage.getItem('polyumi.token')") == TOKEN
    toggle = page.get_by_role("button", name=re.compile("start recording", re.I))
    expect(toggle).to_be_enabled()
    expect(page.locator("#login")).to_be_hidden()
    expect(page.locator("#link")).to_have_text("live")
    expect(page.locator("#gopro-connected")).to_have_text("yes")
    expect(page.locator("#mcu-link")).to_have_text(re.compile("^up"))
    # The first screen: state, figures, the big button and the health strip right under it; no scrolling.
    expect(page.locator("#h-gopro-value")).to_have_text(re.compile(r"^ready · "))
    expect(page.locator("#h-mcu-value")).to_have_text("up")
    expect(page.locator("#h-left-value")).to_have_text(re.compile(r"^[0-9]+ (h [0-9]+ )?min$"))
    for selector in ("#state", "#elapsed", "#frames", "#drops", "#toggle", "#health"):
        _on_first_screen(page, selector)
    next_box = page.locator("#next-heading").bounding_box()
    preview_box = page.locator("#preview-heading").bounding_box()
    assert next_box is not None and preview_box is not None and next_box["y"] > preview_box["y"]
    # Screen readers: one deduplicated live region; the banner and the counters are not live.
    assert page.locator("#announcer").get_attribute("aria-live") == "polite"
    assert page.locator("[aria-live]").count() == page.locator("#announcer, .msg[aria-live]").count()
    page.screenshot(path=str(ARTIFACTS / "first-screen.png"))
    page.screenshot(path=str(ARTIFACTS / "ready.png"), full_page=True)

    # Start: the state, the elapsed time, the frames and the preview follow.
    toggle.tap()
    expect(state).to_have_text(re.compile("recording", re.I))
    stop = page.get_by_role("button", name=re.compile("stop recording", re.I))
    expect(stop).to_be_enabled()
    frames = page.locator("#frames")
    page.wait_for_function("() => Number(document.getElementById('frames').textContent.replace(/\\D/g, '')) > 0",
                           timeout=WAIT_MS)
    first_frames = _number(frames.inner_text())
    first_elapsed = _seconds(page.locator("#elapsed").inner_text())
    page.wait_for_function(
        "([f, e]) => Number(document.getElementById('frames').textContent.replace(/\\D/g, '')) > f"
        " && document.getElementById('elapsed').textContent.split(':').reduce((a, p) => a * 60 + Number(p), 0) > e",
        arg=[first_frames, first_elapsed], timeout=WAIT_MS)
    preview = page.locator("#preview")
    expect(preview).to_be_visible()
    drawn = int(preview.get_attribute("data-frames") or 0)
    page.wait_for_function("n => Number(document.getElementById('preview').dataset.frames) > n", arg=drawn,
                           timeout=WAIT_MS)  # live: frames keep coming
    lit = page.evaluate("() => { const c = document.getElementById('preview');"
                        " const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
                        " let sum = 0; for (let i = 0; i < d.length; i += 4) sum += d[i] + d[i + 1] + d[i + 2];"
                        " return [c.width, c.height, sum / (d.length / 4)]; }")
    assert lit[0] > 0 and lit[1] > 0 and lit[2] > 5, lit  # a decoded picture, not a blank canvas
    sid = recorder.status().session_id
    assert sid is not None
    expect(page.locator("#h-gopro-value")).to_have_text(re.compile(r"^rec · "))
    _on_first_screen(page, "#health")
    page.screenshot(path=str(ARTIFACTS / "first-screen-recording.png"))
    page.screenshot(path=str(ARTIFACTS / "recording.png"), full_page=True)

    # Stop: the new session appears in the list, finished.
    stop.tap()
    expect(page.get_by_role("button", name=re.compile("start recording", re.I))).to_be_enabled()
    item = page.locator(f'li.session[data-session-id="{sid}"]')
    expect(item).to_be_visible()
    expect(item.locator(".badges")).to_contain_text("not synced")
    expect(item.locator(".badges")).not_to_contain_text("recording")
    page.screenshot(path=str(ARTIFACTS / "stopped.png"), full_page=True)

    # Edit its task label and notes; the API has them.
    item.locator("summary").tap()
    item.get_by_label("Task label").fill("wipe the table")
    item.get_by_label("Notes").fill("first try\nsponge slipped")
    item.get_by_role("button", name=re.compile("save", re.I)).tap()
    expect(item.locator(".msg")).to_have_text("Saved.")
    (summary,) = [s for s in _get(base, "/api/sessions")["sessions"] if s["session_id"] == sid]
    assert summary["task"] == "wipe the table" and summary["notes"] == "first try\nsponge slipped"
    expect(item.locator(".session-title")).to_contain_text("wipe the table")
    page.screenshot(path=str(ARTIFACTS / "edited.png"), full_page=True)

    # Reload without the fragment: the remembered token opens the page, the label is still there.
    page.reload()
    expect(state).to_have_text(re.compile("ready", re.I))
    expect(page.locator(f'li.session[data-session-id="{sid}"] .session-title')).to_contain_text("wipe the table")
    # The list came with every stream's first `sessions` event: the page never fetched it by itself.
    assert sessions_fetched == [], sessions_fetched

    assert problems == [], problems

    # A stale QR link (an old token) opened on this page: the remembered token still works and stays.
    page.goto(f"{base}/#token=not-the-old-token")
    expect(page.locator("#notice")).to_contain_text("not accepted")
    expect(state).to_have_text(re.compile("ready", re.I))
    expect(page.locator("#link")).to_have_text("live")
    expect(page.locator("#login")).to_be_hidden()
    assert page.evaluate("localStorage.getItem('polyumi.token')") == TOKEN

    # Forgotten, then a wrong token: the form asks again, nothing is stored.
    page.get_by_role("button", name=re.compile("forget the token", re.I)).tap()
    expect(page.locator("#login")).to_be_visible()
    page.goto(f"{base}/#token=not-the-token")
    login = page.locator("#login")
    expect(login).to_be_visible()
    expect(page.locator("#login-msg")).to_contain_text("not accepted")
    expect(page.locator("#app")).to_be_hidden()
    assert page.evaluate("localStorage.getItem('polyumi.token')") is None
    page.screenshot(path=str(ARTIFACTS / "login.png"), full_page=True)
    # ... and the right one typed in the form opens it again.
    page.get_by_label("Token", exact=True).fill(TOKEN)
    page.get_by_role("button", name=re.compile("open the status page", re.I)).tap()
    expect(state).to_have_text(re.compile("ready", re.I))

    # Chromium logs the wrong token's 401 as a failed resource: expected; nothing else may appear.
    unexpected = [p for p in problems if "status of 401" not in p]
    assert unexpected == [], unexpected


@pytest.mark.parametrize("server", [WebSettings(auth_failures=2, auth_window_s=60)], indirect=True)
def test_too_many_wrong_tokens_make_the_page_say_wait(server: tuple[str, Recorder], browser: Any) -> None:
    from playwright.sync_api import expect

    base, _ = server
    page = browser.pages[0] if browser.pages else browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(WAIT_MS)
    page.goto(f"{base}/")
    expect(page.locator("#login")).to_be_visible()  # no token yet: the form, nothing else was asked
    message = page.locator("#login-msg")
    for attempt in range(3):
        page.get_by_label("Token", exact=True).fill(f"wrong-{attempt}")
        page.get_by_role("button", name=re.compile("open the status page", re.I)).tap()
        expect(message).not_to_have_text(re.compile("Checking"))
    expect(message).to_contain_text("Too many attempts, wait")
    # The right token is refused too until the window passes, and the page says so without asking the server.
    page.get_by_label("Token", exact=True).fill(TOKEN)
    page.get_by_role("button", name=re.compile("open the status page", re.I)).tap()
    expect(message).to_contain_text("Too many attempts, wait")
    expect(page.locator("#app")).to_be_hidden()
    # The wait counts down; no token here ever worked, so the page does not retry by itself.
    expect(message).not_to_contain_text("by itself")
    first = _number(re.search(r"wait ([0-9]+) s", message.inner_text()).group(1))  # type: ignore[union-attr]
    assert 0 < first <= 61, first
    page.wait_for_function("n => Number((/wait ([0-9]+) s/.exec(document.getElementById('login-msg').textContent)"
                           " || [0, 1e9])[1]) < n", arg=first, timeout=WAIT_MS)
    page.screenshot(path=str(ARTIFACTS / "too-many-attempts.png"))
    assert errors == []


@pytest.mark.parametrize("server", [WebSettings(auth_failures=2, auth_window_s=3)], indirect=True)
def test_a_lockout_of_a_working_token_counts_down_and_retries_by_itself(
        server: tuple[str, Recorder], browser: Any) -> None:
    from playwright.sync_api import expect

    base, _ = server
    page = browser.pages[0] if browser.pages else browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(WAIT_MS)
    page.goto(f"{base}/#token={TOKEN}")
    expect(page.locator("#link")).to_have_text("live")
    for attempt in range(3):  # someone else on this address guesses: the address is locked out for 3 s
        with pytest.raises(urllib.error.HTTPError) as refused:
            _get(base, "/api/status", token=f"guess-{attempt}")
        refused.value.close()  # an HTTPError holds the connection open until closed
        assert refused.value.code in (401, 429)
    assert refused.value.code == 429
    page.evaluate("window.dispatchEvent(new Event('online'))")  # the page reconnects now and meets the lockout
    message = page.locator("#login-msg")
    expect(message).to_contain_text(re.compile(r"Too many attempts, wait [0-9]+ s: the page tries again by itself"))
    expect(page.locator("#link")).to_have_text("live", timeout=WAIT_MS)  # the window passed: the remembered token
    expect(page.locator("#app")).to_be_visible()
    expect(page.locator("#login")).to_be_hidden()
    assert errors == []


def _mock_status(**changes: Any) -> dict[str, Any]:
    """A status as a daemon might send it with values missing: null or absent altogether."""
    status: dict[str, Any] = {
        "state": "ready", "elapsed_s": 0, "frames": 0, "dropped_frames": 0, "session_id": None,
        "last_session": None, "problems": [], "warnings": [], "degraded": False, "start_blocked": None,
        "gopro": {"connected": True, "encoding": False, "remaining_space_kb": None, "sd_ok": None,
                  "problem": None, "warnings": [], "reconnects": 0},  # no battery_percent at all
        "battery": {"charging": False},  # no percent
        "minutes_left": 899.7, "reference_brightness": None, "audio_level_dbfs": {"contact": None},
        "audio_clipping": False, "mcu_link": True, "next_kind": "demonstration", "next_task": "",
    }  # no led_duty, brightness_setpoint, free_bytes
    status.update(changes)
    return status


def test_missing_values_show_a_dash_and_each_problem_is_announced_once(
        server: tuple[str, Recorder], browser: Any) -> None:
    """The API answers from the test (playwright routes): the values and the announcements are exact."""
    from playwright.sync_api import expect

    base, _ = server
    statuses = [_mock_status(state="recording", session_id="20250101T000000Z-abcd")]
    statuses += [_mock_status(state="recording", dropped_frames=n, session_id="20250101T000000Z-abcd")
                 for n in (1, 2, 3)]
    statuses[-1]["problems"] = ["the MCU link is lost"]
    for s in statuses:
        s["gopro"]["encoding"] = True
    body = "".join(f"event: status\ndata: {json.dumps(s)}\n\n" for s in statuses)  # and no `sessions` event
    streams: list[int] = []
    summary = {"session_id": "20250101T000000Z-abcd", "kind": "demonstration", "task": "mocked", "notes": "",
               "state": "complete", "start_utc": "2025-01-01T00:00:00Z", "duration_s": 5.0, "size_bytes": 1000,
               "frames": 150, "synced": False, "recovered": False, "discarded": False}

    def events(route: Any) -> None:
        streams.append(1)  # each connection gets the same four events, then the stream ends (a flaky link)
        route.fulfill(status=200, headers={"Content-Type": "text/event-stream"}, body=body)

    browser.route(re.compile(re.escape(base) + r"/api/status$"),
                  lambda route: route.fulfill(status=200, json=_mock_status()))
    browser.route(re.compile(re.escape(base) + r"/api/events$"), events)
    browser.route(re.compile(re.escape(base) + r"/api/sessions$"),
                  lambda route: route.fulfill(status=200, json={"sessions": [summary]}))
    browser.route(re.compile(re.escape(base) + r"/api/preview$"), lambda route: route.fulfill(status=503, json={}))
    browser.add_init_script("window.__spoken = []; document.addEventListener('DOMContentLoaded', () => {"
                            " const el = document.getElementById('announcer'); new MutationObserver(() => {"
                            " if (el.textContent) window.__spoken.push(el.textContent); })"
                            ".observe(el, {childList: true, characterData: true, subtree: true}); });")
    page = browser.pages[0] if browser.pages else browser.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(WAIT_MS)
    sessions_fetched = _sessions_fetches(page)
    page.goto(f"{base}/#token={TOKEN}")

    expect(page.locator("#banner")).to_contain_text("the MCU link is lost")
    expect(page.locator("#gopro-battery")).to_have_text("—")
    expect(page.locator("#gopro-sd")).to_have_text("—")
    expect(page.locator("#battery")).to_have_text("—")
    expect(page.locator("#led-duty")).to_have_text("—")
    expect(page.locator("#brightness")).to_have_text("— (setpoint —)")
    expect(page.locator("#free-disk")).to_have_text("—")
    expect(page.locator("#minutes-left")).to_have_text("about 15 h 0 min")  # 899.7 min, rounded before the split
    expect(page.locator("#h-left-value")).to_have_text("15 h 0 min")
    expect(page.locator("#h-gopro-value")).to_have_text("rec · —")
    expect(page.locator("#h-battery-value")).to_have_text("—")
    text = page.locator("#app").inner_text()
    assert not re.search(r"undefined|null|NaN", text), text

    # No `sessions` event on the stream: the page fetches the list itself after a few seconds.
    mocked = page.locator('li.session[data-session-id="20250101T000000Z-abcd"]')
    expect(mocked).to_contain_text("mocked", timeout=WAIT_MS)
    assert len(sessions_fetched) >= 1
    until(lambda: len(streams) >= 3, timeout=WAIT_MS / 1000)  # the same events came again, twice
    page.wait_for_timeout(300)
    spoken = " | ".join(page.evaluate("window.__spoken"))
    assert spoken.count("Ready.") == 1 and spoken.count("Recording.") == 1, spoken
    assert spoken.count("frames dropped") == 1, spoken  # 1, 2, 3 dropped and again: said once
    assert spoken.count("the MCU link is lost") == 1, spoken  # gone and back within a minute: said once
    page.screenshot(path=str(ARTIFACTS / "missing-values.png"))
    assert errors == []


def test_the_page_has_no_inline_code_and_loads_nothing_from_elsewhere() -> None:
    """What the CSP `default-src 'self'` needs, checked on the files themselves (fast, no browser)."""
    static = Path(__file__).resolve().parents[2] / "daemon" / "web" / "static"
    html = (static / "index.html").read_text(encoding="utf-8")
    assert not re.search(r"<script(?![^>]*\bsrc=)[^>]*>", html), "inline <script>"
    assert not re.search(r"<style\b|\sstyle=|\son[a-z]+=", html), "inline style or event handler"
    assert not re.search(r"(src|href)=\"(https?:)?//", html), "a resource from another origin"
    js = (static / "app.js").read_text(encoding="utf-8")
    assert not re.search(r"\beval\(|new Function\(|innerHTML|EventSource\(", js)
    assert "Authorization" in js and "history.replaceState" in js
