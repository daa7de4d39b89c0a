"""Shared fixtures; `--hardware-port PORT` opts in to the tests that need a real Pico."""

from __future__ import annotations

import gc
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# The MicroPython-compatible firmware tests import their helpers as top-level modules, as the
# unix-port runner does.
sys.path.insert(0, str(REPO / "tests" / "firmware" / "mp"))
sys.path.insert(0, str(REPO / "tests"))  # support.py
# ... and `board.py` runs against the simulated `machine` module, as on the unix port.
sys.path.insert(0, str(REPO / "firmware" / "unix"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware-port", default=None, help="serial port of a real gripper MCU (opt-in tests)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware-port"):
        return
    skip = pytest.mark.skip(reason="needs a real board: pass --hardware-port PORT")
    for item in items:
        if item.get_closest_marker("hardware") is not None:
            item.add_marker(skip)


@pytest.fixture
def hardware_port(request: pytest.FixtureRequest) -> str:
    port = request.config.getoption("--hardware-port")
    assert isinstance(port, str)
    return port


@pytest.fixture(scope="module", autouse=True)
def _collect_all_garbage_after_each_module() -> Iterator[None]:
    """A full collection once a module's fixtures are gone (what `_collect_garbage_after_each_test` froze
    included), then freeze the survivors again."""
    yield
    gc.unfreeze()
    gc.collect()
    gc.freeze()


@pytest.fixture(autouse=True)
def _collect_garbage_after_each_test() -> Iterator[None]:
    """Collect after every test, so a leaked socket or file warns (as an error) in the test that leaked it,
    not in whichever test the garbage collector happens to run in later.

    What survives is frozen (`gc.freeze`), so each collection looks only at what the test just made: a full
    collection of the session's heap (torch, MuJoCo, hypothesis...) took up to 1 s a test late in the run,
    a third of the suite's time."""
    yield
    gc.collect()
    gc.freeze()


@pytest.fixture(autouse=True)
def _the_test_thread_stays_unprivileged() -> Iterator[None]:
    """Fail the test after which the test thread runs real-time (libfranka raises the thread that calls it to
    SCHED_FIFO 99): every process the suite starts later would inherit it, and a busy one (a browser, a
    simulator) would starve the rest of its core for minutes."""
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    yield
    after = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    if after != before:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))  # the next tests run as before
        pytest.fail(f"the test thread's scheduling changed from (policy, priority) {before} to {after}")
