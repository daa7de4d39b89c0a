"""The daemon's MCU link against `polyumi firmware sim` over its pty, as the daemon will use it."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import pytest
from support import until

from polyumi.daemon.backends.serial_port import SerialTransport
from polyumi.daemon.devices.mcu import ButtonEvent, McuEvent, McuHeartbeat, McuInfo, McuLink
from polyumi.firmware import wire
from polyumi.firmware.lighting import LightingConfig

E = TypeVar("E")


class SimProcess:
    """`polyumi firmware sim` as a user runs it: pty path on the first line, commands on stdin."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "polyumi", "firmware", "sim"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, bufsize=1,
        )
        assert self.proc.stdout is not None
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/"), f"first line should be the pty, got {self.port!r}"

    def command(self, line: str) -> dict[str, str]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply = self.proc.stdout.readline().strip()
        fields = dict(part.split("=", 1) for part in reply.split(" ") if "=" in part)
        assert "led" in fields, reply
        return fields

    def led(self) -> str:
        return self.command("led")["led"]

    def close(self) -> int:
        self.proc.terminate()
        try:
            return self.proc.wait(timeout=10)
        finally:
            for stream in (self.proc.stdin, self.proc.stdout):
                if stream is not None:
                    stream.close()


@pytest.fixture
def sim() -> Iterator[SimProcess]:
    s = SimProcess()
    try:
        yield s
    finally:
        s.close()


def _link(sim: SimProcess) -> McuLink:
    link = McuLink(lambda: SerialTransport(sim.port))
    link.connect(timeout_s=5.0)
    return link


def _collect(link: McuLink, seconds: float, until: Callable[[list[McuEvent]], bool] | None = None) -> list[McuEvent]:
    """The events of the next `seconds`, or fewer once `until(events)` holds."""
    out: list[McuEvent] = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0 and not (until and until(out)):
        e = link.next_event(timeout=left)
        if e is not None:
            out.append(e)
    return out


def _of(events: list[McuEvent], kind: type[E]) -> list[E]:
    return [e for e in events if isinstance(e, kind)]


def _eventually(check: Callable[[], bool], timeout: float = 3.0) -> bool:
    return until(check, timeout, interval=0.05)


def test_handshake_heartbeats_button_leds_and_garbage(sim: SimProcess) -> None:
    link = _link(sim)
    try:
        info = link.session.info
        assert info is not None
        assert info.firmware_version == (0, 1, 0) and info.protocol_version == (wire.PROTOCOL_VERSION, 0)
        assert info.board_id == "e6614c311b7e5a2f" and info.reset_cause == "power_on"

        beats = _of(_collect(link, 10, until=lambda got: len(_of(got, McuHeartbeat)) >= 2), McuHeartbeat)
        assert len(beats) >= 2, beats  # at 1 Hz
        assert beats[-1].mcu_time_us > beats[0].mcu_time_us
        assert beats[-1].displayed_state == "booting"  # the MCU hears our heartbeats: no link-lost

        sim.command("short")
        events = _collect(link, 2.0)
        presses = _of(events, ButtonEvent)
        assert [p.kind for p in presses] == ["short"], events
        assert presses[0].pressed_at_host is not None
        assert abs(presses[0].pressed_at_host - presses[0].received_at) < 1.0, presses
        assert _of(_collect(link, 1.2), ButtonEvent) == []  # exactly once
        assert link.session.last_heartbeat is not None
        assert link.session.last_heartbeat.pending_events == 0, link.session.last_heartbeat

        link.set_status(wire.STATE_RECORDING)
        assert _eventually(lambda: sim.led() == "recording")
        link.set_lighting(LightingConfig(mode=wire.LIGHTING_FIXED, fixed_duty=0.25))
        assert _eventually(lambda: sim.command("led")["tactile_duty"] == str(int(0.25 * 65535 + 0.5)))

        rng = random.Random(7)
        junk = bytes(rng.randrange(256) for _ in range(10_000))
        for i in range(0, len(junk), 1000):
            link.send_raw(junk[i : i + 1000])
            time.sleep(0.01)
        link.set_status(wire.STATE_READY)
        assert _eventually(lambda: sim.led() == "ready")
        sim.command("long")
        events = _collect(link, 2.0)
        assert [p.kind for p in _of(events, ButtonEvent)] == ["long"], events
        hb = link.session.last_heartbeat
        assert hb is not None and sum(v for k, v in hb.counters.items() if k != "frames_ok") > 0
    finally:
        link.disconnect()


def test_link_loss_fallback_and_pi_restart(sim: SimProcess) -> None:
    link = _link(sim)
    link.set_status(wire.STATE_RECORDING)
    link.set_lighting(LightingConfig(mode=wire.LIGHTING_FIXED, fixed_duty=0.8, safe_duty=0.3))
    assert _eventually(lambda: sim.command("led")["tactile_duty"] == str(int(0.8 * 65535 + 0.5)))
    link.disconnect()  # the Pi goes silent (daemon crash or reboot)
    assert _eventually(lambda: sim.led() == "link_lost", timeout=5.0)
    assert sim.command("led")["tactile_duty"] == str(int(0.3 * 65535 + 0.5))
    seen = set()
    for _ in range(25):  # through both phases of the 0.5 Hz blink: never a half-updated colour
        seen.add(sim.led())
        time.sleep(0.1)
    assert seen == {"link_lost"}, seen
    # The daemon comes back: a new process, a fresh handshake, and its state is restored.
    link = _link(sim)
    try:
        link.set_status(wire.STATE_READY)
        assert _eventually(lambda: sim.led() == "ready")
        sim.command("short")
        assert [p.kind for p in _of(_collect(link, 2.0), ButtonEvent)] == ["short"]
    finally:
        link.disconnect()


def test_watchdog_reboots_a_hung_firmware_and_the_link_recovers(sim: SimProcess) -> None:
    link = _link(sim)
    try:
        first = link.session.info
        assert first is not None
        link.set_status(wire.STATE_READY)
        sim.command("hang")
        infos = _of(_collect(link, 6.0), McuInfo)
        assert infos, "no new handshake after the watchdog reset"
        assert infos[-1].reset_cause == "watchdog" and infos[-1].boot_id != first.boot_id
        assert _eventually(lambda: sim.led() == "ready")  # the daemon re-sent its state
    finally:
        link.disconnect()


def test_sim_prints_the_pty_first_and_exits_cleanly_on_sigterm() -> None:
    s = SimProcess()
    assert os.path.exists(s.port)
    assert s.close() == 0
