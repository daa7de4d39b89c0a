"""The daemon's sans-I/O MCU session against the real firmware core, on simulated clocks."""

from __future__ import annotations

import random

import pytest
from helpers_mp import Rig

from polyumi.daemon.devices.mcu import (
    ButtonEvent,
    LightingReport,
    LinkChange,
    McuClock,
    McuEvent,
    McuHeartbeat,
    McuInfo,
    McuLink,
    McuSession,
)
from polyumi.daemon.errors import McuHandshakeError, McuNotConnected
from polyumi.firmware import wire
from polyumi.firmware.app import Firmware
from polyumi.firmware.lighting import LightingConfig


class Bench:
    """A McuSession and a Firmware wired back to back through a channel that can lose bytes."""

    def __init__(self, loss: float = 0.0, seed: int = 1, connect: bool = True) -> None:
        self.rig = Rig()
        self.t = 100.0
        self.session = McuSession(clock=lambda: self.t)
        self.rng = random.Random(seed)
        self.loss = loss
        self.events: list[McuEvent] = []
        if connect:
            self.session.connection_made()

    def _lossy(self, data: bytes) -> bytes:
        if not self.loss:
            return data
        return bytes(b for b in data if self.rng.random() >= self.loss)

    def press(self, hold_s: float) -> None:
        """A bouncy press and release while the loop keeps running."""
        for level in (0, 1):
            for _ in range(3):
                self.rig.board.drive_button(level)
                self.rig.board.drive_button(1 - level)
            self.rig.board.drive_button(level)
            self.run(hold_s if level == 0 else 0.05)

    def run(self, seconds: float, step_ms: int = 5) -> list[McuEvent]:
        new: list[McuEvent] = []
        for _ in range(int(seconds * 1000 / step_ms)):
            self.t += step_ms / 1000
            self.rig.ticks.advance_ms(step_ms)
            out, timer_events = self.session.poll()
            new += timer_events
            if out:
                self.rig.fw.receive(self._lossy(out))
            back = self.rig.fw.step()
            if back:
                new += self.session.receive(self._lossy(back))
        self.events += new
        return new


def _of(events: list[McuEvent], kind: type) -> list:  # type: ignore[type-arg]
    return [e for e in events if isinstance(e, kind)]


def test_handshake_sends_the_desired_state() -> None:
    b = Bench()
    b.session.set_status(wire.STATE_READY)
    events = b.run(0.5)
    infos = _of(events, McuInfo)
    assert len(infos) == 1 and infos[0].firmware_version == (0, 1, 0)
    assert b.session.link_up
    assert b.rig.fw.led.requested == wire.STATE_READY


def test_exactly_once_button_events_over_a_lossy_link() -> None:
    b = Bench(loss=0.02, seed=3)
    b.run(2.0)
    assert b.session.info is not None
    for _ in range(5):
        b.press(0.1)
        b.run(1.5)
    presses = _of(b.events, ButtonEvent)
    produced = b.rig.fw.endpoint.outbox
    assert len(presses) == 5, (len(presses), produced.retransmits)
    assert produced.retransmits > 0  # the loss really cost frames, and they were resent
    assert all(p.kind == "short" for p in presses)


def test_mcu_reboot_is_detected_and_state_restored() -> None:
    b = Bench()
    b.session.set_status(wire.STATE_RECORDING)
    b.session.set_lighting(LightingConfig(mode=wire.LIGHTING_FIXED, fixed_duty=0.7))
    b.run(1.5)
    first = b.session.info
    assert first is not None
    b.rig.fw = Firmware(b.rig.board, b.rig.clock)  # the watchdog rebooted it: state lost
    assert b.rig.fw.led.requested == wire.STATE_BOOTING
    events = b.run(2.5)
    infos = _of(events, McuInfo)
    assert infos and infos[-1].boot_id != first.boot_id
    changes = [(c.up, c.reason) for c in _of(events, LinkChange)]
    assert [up for up, _ in changes] == [False, True], changes  # down, then up again
    assert "rebooted" in changes[0][1]
    assert b.rig.fw.led.requested == wire.STATE_RECORDING
    assert b.rig.board.duty == int(0.7 * 65535 + 0.5)


def test_a_press_made_before_the_daemon_connects_arrives_with_the_handshake() -> None:
    b = Bench(connect=False)
    b.press(0.1)
    b.run(1.0)
    assert _of(b.events, ButtonEvent) == []
    b.session.connection_made()
    events = b.run(0.1)  # well under one 250 ms retry: it came in the same read as HELLO_REPLY
    assert [type(e).__name__ for e in events if isinstance(e, McuInfo | ButtonEvent)] == ["McuInfo", "ButtonEvent"]


def test_silence_is_reported_as_link_loss_and_recovers() -> None:
    b = Bench()
    b.run(1.0)
    fw = b.rig.fw
    b.rig.fw = type("Dead", (), {"receive": lambda self, d: None, "step": lambda self: b""})()
    lost = _of(b.run(3.5), LinkChange)
    assert lost and lost[0].up is False and not b.session.link_up
    b.rig.fw = fw
    b.run(1.5)
    assert b.session.link_up


def test_lighting_reports_and_clock_mapping() -> None:
    b = Bench()
    b.session.set_lighting(LightingConfig(mode=wire.LIGHTING_CLOSED_LOOP, setpoint=0.5))
    b.run(1.5)
    for frame in range(1, 11):
        b.session.send_brightness(frame, 0.3)
        b.run(0.05)
    reports = _of(b.events, LightingReport)
    assert [r.frame_id for r in reports] == list(range(1, 11))
    assert reports[-1].duty > reports[0].duty  # too dark: the loop raises the duty
    hb = _of(b.events, McuHeartbeat)[-1]
    host = b.session.mcu_clock.to_host(hb.mcu_time_us)
    assert host is not None and abs(host - hb.received_at) < 0.02


def test_mcu_clock_takes_the_smallest_delay() -> None:
    clock = McuClock()
    assert clock.to_host(5) is None
    clock.observe(1_000_000, 10.030)  # 30 ms late
    clock.observe(2_000_000, 11.002)  # 2 ms late
    clock.observe(3_000_000, 12.050)
    assert clock.to_host(4_000_000) == pytest.approx(13.002)


def test_invalid_setpoints_are_refused_on_the_pi() -> None:
    s = McuSession()
    with pytest.raises(ValueError, match="status state"):
        s.set_status(wire.STATE_LINK_LOST)
    with pytest.raises(ValueError, match="duty_min"):
        s.set_lighting(LightingConfig(duty_min=0.8, duty_max=0.2))


class _SilentTransport:
    def __init__(self) -> None:
        self.written = b""
        self.closed = False

    def read(self, size: int = 4096) -> bytes:
        return b""

    def write(self, data: bytes) -> None:
        self.written += data

    def close(self) -> None:
        self.closed = True


def test_link_refuses_use_before_connect_and_reports_a_silent_mcu() -> None:
    t = _SilentTransport()
    link = McuLink(lambda: t)
    with pytest.raises(McuNotConnected):
        link.set_status(wire.STATE_READY)
    with pytest.raises(McuHandshakeError, match="did not answer HELLO"):
        link.connect(timeout_s=1.5)
    assert t.closed
    frames = wire.Decoder(wire.HOST_TO_MCU).feed(t.written)
    assert sum(1 for f in frames if f.type == wire.HELLO) >= 2  # it retried
