"""The PiSugar battery backend against the simulated pisugar-server (a real TCP server on loopback)."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
from collections.abc import Callable, Iterator

import pytest
from support import until

from polyumi.daemon.backends.pisugar import PiSugarBattery
from polyumi.daemon.devices.battery import Battery
from polyumi.daemon.sim.pisugar import SimPiSugarServer

MakeBattery = Callable[..., PiSugarBattery]


@pytest.fixture
def server() -> Iterator[SimPiSugarServer]:
    with SimPiSugarServer(percent=87.5, charging=False, drain_per_s=0.0) as sim:
        yield sim


@pytest.fixture
def make_battery() -> Iterator[MakeBattery]:
    """Batteries that are stopped (their connection closed) after the test."""
    made: list[PiSugarBattery] = []

    def make(address: str, **kwargs: float) -> PiSugarBattery:
        made.append(PiSugarBattery(address, **kwargs))
        return made[-1]

    yield make
    for battery in made:
        battery.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_reads_level_and_charging_flag(server: SimPiSugarServer, make_battery: MakeBattery) -> None:
    battery = make_battery(server.address, poll_s=0.05)
    _: Battery = battery  # it implements the protocol
    battery.start()
    try:
        assert until(lambda: battery.reading() is not None, 10)
        reading = battery.reading()
        assert reading is not None and reading.percent == pytest.approx(87.5) and reading.charging is False
        server.set(percent=42.0, charging=True)
        assert until(lambda: (r := battery.reading()) is not None and r.charging is True and r.percent < 50, 10)
    finally:
        battery.stop()
    battery.stop()  # idempotent


def test_the_simulated_battery_drains_and_charges(make_battery: MakeBattery) -> None:
    with SimPiSugarServer(percent=50.0, drain_per_s=1000.0, charge_per_s=1000.0) as sim:
        assert until(lambda: sim.percent == 0.0, 5)
        reading = make_battery(sim.address).poll()
        assert reading is not None and reading.percent == 0.0
        sim.set(charging=True)
        assert until(lambda: sim.percent == 100.0, 5)
        reading = make_battery(sim.address).poll()
        assert reading is not None and reading.percent == 100.0 and reading.charging is True


def test_no_server_is_none_and_logged_once(caplog: pytest.LogCaptureFixture, make_battery: MakeBattery) -> None:
    battery = make_battery(f"127.0.0.1:{_free_port()}", poll_s=0.02, timeout_s=0.5)
    with caplog.at_level(logging.DEBUG, logger="polyumi.daemon.backends.pisugar"):
        for _ in range(5):
            assert battery.poll() is None
    assert battery.reading() is None
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "no PiSugar server" in warnings[0].getMessage()


def test_server_down_then_back(server: SimPiSugarServer, caplog: pytest.LogCaptureFixture,
                               make_battery: MakeBattery) -> None:
    battery = make_battery(server.address, poll_s=0.05, timeout_s=0.5)
    battery.start()
    try:
        assert until(lambda: battery.reading() is not None, 10)
        with caplog.at_level(logging.INFO, logger="polyumi.daemon.backends.pisugar"):
            server.stop()
            assert until(lambda: battery.reading() is None, 10)
            server.set(percent=60.0)
            server.start()  # the same port again
            assert until(lambda: (r := battery.reading()) is not None and r.percent == pytest.approx(60.0), 10)
        messages = [r.getMessage() for r in caplog.records]
        assert sum("no PiSugar server" in m for m in messages) == 1
        assert any("answers again" in m for m in messages)
    finally:
        battery.stop()


def test_malformed_answers_are_ignored(server: SimPiSugarServer, make_battery: MakeBattery) -> None:
    battery = make_battery(server.address, timeout_s=0.5)
    good = battery.poll()
    assert good is not None and good.percent == pytest.approx(87.5)
    server.malformed = True
    assert battery.poll() == good  # garbage does not replace the last good reading
    battery.stale_s = 0.0
    assert until(lambda: battery.poll() is None, 5)  # ... but it goes stale
    server.malformed = False
    again = battery.poll()
    assert again is not None and again.percent == pytest.approx(87.5) and again.charging is False


def test_button_events_between_answers_are_skipped(server: SimPiSugarServer, make_battery: MakeBattery) -> None:
    battery = make_battery(server.address, timeout_s=0.5)
    assert battery.poll() is not None  # connected
    server.push_event("single")
    server.push_event("long")
    reading = battery.poll()
    assert reading is not None and reading.percent == pytest.approx(87.5) and reading.charging is False


def test_a_silent_server_times_out_to_none(server: SimPiSugarServer, make_battery: MakeBattery) -> None:
    server.silent = True
    battery = make_battery(server.address, timeout_s=0.2)
    assert battery.poll() is None
    assert server.requests >= 1
    server.silent = False
    battery.timeout_s = 5.0  # the next answer may come late on a loaded machine; it must come
    assert battery.poll() is not None  # reconnected after the timeout


def test_unknown_charging_answer_keeps_the_level(make_battery: MakeBattery) -> None:
    class NoCharging(SimPiSugarServer):
        def _answer(self, request: str) -> str:
            return "battery_charging: not supported" if request.endswith("battery_charging") else \
                super()._answer(request)

    with NoCharging(percent=33.0, drain_per_s=0.0) as sim:
        reading = make_battery(sim.address).poll()
    assert reading is not None and reading.percent == pytest.approx(33.0) and reading.charging is None


def test_a_garbage_flood_resets_the_connection(make_battery: MakeBattery) -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(1)
        battery = make_battery(f"127.0.0.1:{listener.getsockname()[1]}", timeout_s=2.0)
        result: list[object] = []

        t = threading.Thread(target=lambda: result.append(battery.poll()))
        t.start()
        conn, _ = listener.accept()
        with conn:
            with contextlib.suppress(OSError):
                conn.sendall(b"x" * 10_000)  # no newline: not a line of the protocol
            t.join(timeout=10)
    assert result == [None] and battery.reading() is None


@pytest.mark.parametrize("address", ["8423", "host:", ":x"])
def test_bad_address_is_refused(address: str) -> None:
    with pytest.raises(ValueError, match="host:port"):
        PiSugarBattery(address)
