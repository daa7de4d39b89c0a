"""The recorder's GoPro link against the simulated camera: connect, preset, keep-alive, begin/end, faults."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from support import until

from polyumi.daemon.config import GoProSettings
from polyumi.daemon.errors import GoProNotConnected, GoProTimeout
from polyumi.daemon.gopro.link import GoProLink, local_time_now
from polyumi.daemon.gopro.protocol import SettingId
from polyumi.daemon.sim.gopro import SimGoPro
from polyumi.daemon.sim.gopro_media import ClipSettings, SimClipRecorder, SimGoProClock

FAST = GoProSettings(reconnect_min_s=0.1, reconnect_max_s=0.4, keepalive_s=0.5, busy_grace_s=0.5,
                     command_timeout_s=2.0, encoding_timeout_s=2.0, connect_timeout_s=3.0, align_clock=False)


@pytest.fixture
def camera(tmp_path: Path) -> Iterator[SimGoPro]:
    clock = SimGoProClock(drift_ppm=35.0)
    media = SimClipRecorder(tmp_path / "sd", clock, ClipSettings())
    with SimGoPro(clock=clock, media=media, keepalive_timeout_s=1.5) as cam:
        yield cam


def _link(camera: SimGoPro, settings: GoProSettings = FAST) -> tuple[GoProLink, list[tuple[str, dict[str, Any]]]]:
    events: list[tuple[str, dict[str, Any]]] = []
    link = GoProLink(camera, camera.address, settings, on_event=lambda kind, details: events.append((kind, details)))
    return link, events


def test_connects_applies_the_preset_and_records_a_clip_with_ordered_evidence(camera: SimGoPro,
                                                                              tmp_path: Path) -> None:
    utc_reads: list[float] = []

    def utc() -> float:
        utc_reads.append(time.time())
        return utc_reads[-1]

    events: list[tuple[str, dict[str, Any]]] = []
    link = GoProLink(camera, camera.address, dataclasses.replace(FAST, align_clock=True), utc_s=utc,
                     on_event=lambda kind, details: events.append((kind, details)))
    with link:
        assert link.wait_connected(10), link.status()
        status = link.status()
        assert status.problem is None and status.sd_ok and status.battery_percent == 87
        assert status.preset is not None
        assert camera.setting(SettingId.FRAMES_PER_SECOND) == status.preset[str(int(SettingId.FRAMES_PER_SECOND))]
        start = link.begin()
        time.sleep(1.0)
        stop = link.end()
    st = start["set_time"]
    assert st["pi_monotonic_ns_before"] <= st["pi_monotonic_ns_after"] <= start["shutter_on_monotonic_ns"]
    assert start["shutter_on_monotonic_ns"] < start["encoding_monotonic_ns"] < stop["shutter_off_monotonic_ns"]
    assert stop["shutter_off_monotonic_ns"] <= stop["stopped_monotonic_ns"]
    # Sent just after a whole second (the camera keeps whole seconds): it waited from the read before for the
    # next one. How soon after it went out depends on this machine's load; the evidence records when.
    asked = utc_reads[utc_reads.index(st["pi_utc_before"]) - 1]
    assert math.floor(asked) + 1 <= st["pi_utc_before"] < math.floor(asked) + 2
    local, tz_min, dst = local_time_now(st["pi_utc_before"])
    assert st["local"] == local.isoformat() and st["tz_offset_min"] == tz_min and st["dst"] == dst
    assert camera.local_time()[0].replace(microsecond=0) >= local  # the camera's clock was set from ours
    assert ("gopro_connected", {"reason": "connected and preset applied", "encoding": False}) in events
    card = tmp_path / "sd" / "DCIM" / "100GOPRO"
    assert until(lambda: bool(list(card.glob("GH01*.truth.json"))), timeout=10)  # written last
    truth = json.loads(next(card.glob("*.truth.json")).read_text())
    assert (card / truth["chapters"][0]["file"]).is_file()  # the clip, with its ground truth beside it


def test_keep_alives_hold_the_link_and_a_drop_reconnects_with_backoff(camera: SimGoPro,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="polyumi.daemon.gopro.link")
    link, events = _link(camera)
    with link:
        assert link.wait_connected(10)
        time.sleep(3.0)  # twice the camera's keep-alive timeout
        assert link.connected and camera.dropped_for_keepalive == 0 and camera.keepalives >= 3
        camera.advertising = False
        camera.drop_link("out of range")
        assert until(lambda: not link.connected, timeout=2)
        assert (link.problem() or "").startswith("GoPro not connected (")
        # attempts after 0.1, 0.2, 0.4, 0.4 s: the backoff doubles up to its maximum
        assert until(lambda: sum("reconnecting in" in m for m in caplog.messages) >= 4, timeout=10)
        camera.advertising = True
        assert until(lambda: link.connected, timeout=10)
        assert link.status().reconnects == 1
    kinds = [k for k, _ in events]
    assert kinds[:3] == ["gopro_connected", "gopro_disconnected", "gopro_connected"]
    delays = [float(m.split("reconnecting in ")[1].split(" s")[0]) for m in caplog.messages if "reconnecting in" in m]
    assert delays[:4] == [0.1, 0.2, 0.4, 0.4], delays


def test_without_keep_alives_the_camera_drops_the_link(camera: SimGoPro) -> None:
    link, _ = _link(camera, dataclasses.replace(FAST, keepalive_s=5.0))
    with link:
        assert link.wait_connected(10)
        assert until(lambda: camera.dropped_for_keepalive >= 1, timeout=6)


@pytest.mark.parametrize(("sd_state", "words"), [("missing", "SD"), ("full", "full")])
def test_a_card_problem_is_reported_in_plain_words(camera: SimGoPro, sd_state: Any, words: str) -> None:
    link, _ = _link(camera)
    with link:
        assert link.wait_connected(10)
        assert link.problem() is None
        camera.set_sd_state(sd_state)
        assert until(lambda: words in (link.problem() or ""), timeout=3), link.problem()
        camera.set_sd_state("ok", remaining_kb=50_000_000)
        assert until(lambda: link.problem() is None, timeout=3), link.problem()


def test_busy_counts_only_when_it_lasts(camera: SimGoPro) -> None:
    link, _ = _link(camera)
    with link:
        assert link.wait_connected(10)
        camera.set_busy(True)
        assert until(lambda: link.status().busy is True, timeout=3)
        assert link.problem() is None  # within busy_grace_s: a camera finishing a file
        assert until(lambda: "busy" in (link.problem() or ""), timeout=3)
        camera.set_busy(False)
        assert until(lambda: link.problem() is None, timeout=3)


def test_an_unreachable_camera_is_a_problem_and_begin_fails_fast(camera: SimGoPro) -> None:
    camera.advertising = False
    link, _ = _link(camera)
    with link:
        assert until(lambda: link.status().last_error is not None, timeout=5)
        assert "not connected" in (link.problem() or "")
        t0 = time.monotonic()
        with pytest.raises(GoProNotConnected):
            link.begin()
        assert time.monotonic() - t0 < 1.0
        camera.advertising = True  # switched on: the backoff loop finds it
        assert until(lambda: link.connected, timeout=5)


def test_no_encoding_within_the_timeout_is_an_error(camera: SimGoPro) -> None:
    camera.start_delay_s = 5.0
    link, _ = _link(camera, dataclasses.replace(FAST, encoding_timeout_s=0.5))
    with link:
        assert link.wait_connected(10)
        with pytest.raises(GoProTimeout, match="encoding"):
            link.begin()


def test_calls_before_start_are_refused() -> None:
    link = GoProLink(SimGoPro(), "F6:DD:9E:12:34:56", FAST)
    with pytest.raises(GoProNotConnected, match="not running"):
        link.end()
