"""The stock Franka Hand behind `types.Gripper`: event-based, because the hand has no real-time position control.

A policy asks for a new width every 100 ms (and the loop interpolates it at every tick), but the Franka Hand
only takes blocking `move`/`grasp` commands that run to completion (~0.3–1.6 s for a stroke). Streaming widths
at it would queue stale commands behind each other, so:

* a deadband drops commands within `deadband_m` of the newest accepted target (jitter of a learned policy);
* at most one command is in flight; while the hand is busy, a new target replaces the pending one (the newest
  command wins) and is sent as soon as the hand is free;
* opening uses `move` (position, speed-limited); closing uses `grasp` with the force limit and epsilons as
  wide as the stroke, so stopping on an object counts as success and the hand keeps squeezing with `force_n`.

A worker thread sends the commands and refreshes the measured width every `poll_s`, so `command` and `width`
never block the 10 Hz loop. A command that does not finish within `command_timeout_s` frees the hand (the
simulator never answers a preempted command; a stuck hand must not stall the policy). A lost connection is
sticky: the next `command` raises RobotError.
"""

from __future__ import annotations

import logging
import threading
import time
from types import TracebackType
from typing import Any

from polyumi.host.errors import RobotError

logger = logging.getLogger(__name__)

__all__ = ["FrankaHand"]


class FrankaHand:
    """`types.Gripper` for the Franka Hand at `host` (the robot's FCI address) through franky's Gripper.

    `speed_m_s`: finger speed for moves and grasps (the hand allows up to 0.1 m/s of opening; franky-sim caps
    it at 0.05). `force_n`: grasping force. `homing=True` runs the hand's homing first (after changing fingers).
    Counters for the logs and tests: `sent`, `ignored` (inside the deadband), `superseded` (replaced while
    pending), `failed` (commands the hand refused or that timed out).
    """

    def __init__(self, host: str, *, speed_m_s: float = 0.05, force_n: float = 20.0, deadband_m: float = 0.005,
                 poll_s: float = 0.02, command_timeout_s: float | None = None, homing: bool = False) -> None:
        for name, value in (("speed_m_s", speed_m_s), ("force_n", force_n), ("poll_s", poll_s)):
            if not value > 0:
                raise RobotError(f"FrankaHand: {name} must be > 0, got {value}")
        if not deadband_m >= 0:
            raise RobotError(f"FrankaHand: deadband_m must be >= 0, got {deadband_m}")
        try:
            import franky
        except ImportError as exc:  # pragma: no cover - franky-control is a dependency
            raise RobotError("the Franka Hand backend needs franky-control: pip install franky-control") from exc
        self._franky: Any = franky
        self.host = host
        self.speed_m_s = float(speed_m_s)
        self.force_n = float(force_n)
        self.deadband_m = float(deadband_m)
        self.poll_s = float(poll_s)
        try:
            self._gripper: Any = franky.Gripper(host)
            if homing:
                logger.info("Franka Hand at %s: homing", host)
                self._gripper.homing()
            state = self._gripper.state
        except self._errors() as exc:
            raise RobotError(f"Franka Hand at {host}: cannot connect ({type(exc).__name__}: {exc}); check that the "
                             "hand is mounted and enabled in Desk and that FCI is active (docs/fr3.md)") from exc
        self.max_width = float(state.max_width)
        if not self.max_width > 0:
            raise RobotError(f"Franka Hand at {host}: max width {self.max_width} m; home the hand (homing=True)")
        self.command_timeout_s = (self.max_width / self.speed_m_s + 3.0 if command_timeout_s is None
                                  else float(command_timeout_s))
        self._width = float(state.width)
        self._target = self._width  # the newest accepted target (in flight or done)
        self._pending: float | None = None
        self._in_flight: float | None = None
        self._error: str | None = None
        self._closed = False
        self._cond = threading.Condition()
        self.sent = self.ignored = self.superseded = self.failed = 0
        self._thread = threading.Thread(target=self._run, name="franka-hand", daemon=True)
        self._thread.start()
        logger.info("Franka Hand at %s: width %.4f m of %.4f m, deadband %.1f mm", host, self._width,
                    self.max_width, 1e3 * self.deadband_m)

    def _errors(self) -> tuple[type[BaseException], ...]:
        f = self._franky
        return (f.Exception, f.GripperException, RuntimeError)

    # --- types.Gripper -----------------------------------------------------------------------------------------

    def command(self, width: float) -> None:
        """Ask for an opening (m), clipped to [0, max_width]; non-blocking, deadbanded, newest wins."""
        if self._error is not None:
            raise RobotError(self._error)
        if self._closed:
            raise RobotError(f"Franka Hand at {self.host}: used after close()")
        w = min(max(float(width), 0.0), self.max_width)
        with self._cond:
            if abs(w - self._target) < self.deadband_m:
                self.ignored += 1
                return
            self._target = w
            if self._in_flight is not None and abs(w - self._in_flight) < self.deadband_m:
                if self._pending is not None:  # back to what the hand is doing already
                    self.superseded += 1
                self._pending = None
                return
            if self._pending is not None:
                self.superseded += 1
            self._pending = w
            self._cond.notify()

    def width(self) -> float:
        """The measured opening (m), refreshed by the worker every `poll_s`."""
        return self._width

    # --- state -------------------------------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        """Whether a command is in flight or waiting."""
        with self._cond:
            return self._in_flight is not None or self._pending is not None

    @property
    def target(self) -> float:
        """The newest accepted target width (m)."""
        return self._target

    @property
    def error(self) -> str | None:
        return self._error

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until no command is in flight or pending (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout_s
        while self.busy:
            if self._error is not None or time.monotonic() > deadline:
                return False
            time.sleep(self.poll_s / 2)
        return True

    # --- the worker --------------------------------------------------------------------------------------------

    def _refresh(self) -> None:
        self._width = float(self._gripper.width)

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    if self._closed:
                        return
                    if self._pending is None:
                        self._cond.wait(self.poll_s)
                    width, self._pending = self._pending, None
                    self._in_flight = width
                if width is None:
                    self._refresh()
                    continue
                try:
                    self._execute(width)
                finally:
                    with self._cond:
                        self._in_flight = None
        except self._errors() as exc:
            self._error = f"Franka Hand at {self.host}: connection lost ({type(exc).__name__}: {exc})"
            logger.error("%s", self._error)

    def _execute(self, width: float) -> None:
        """Send one move (opening) or grasp (closing) and wait for it while refreshing the width."""
        g = self._gripper
        closing = width < self._width
        start = time.monotonic()
        self.sent += 1
        try:
            if closing:
                future = g.grasp_async(width, self.speed_m_s, self.force_n, self.max_width, self.max_width)
            else:
                future = g.move_async(width, self.speed_m_s)
            while not future.wait(self.poll_s):
                self._refresh()
                if self._closed:
                    return
                if time.monotonic() - start > self.command_timeout_s:
                    self.failed += 1
                    logger.warning("Franka Hand: %s to %.4f m did not finish within %.1f s; sending the next "
                                   "command", "grasp" if closing else "move", width, self.command_timeout_s)
                    return
            ok = bool(future.get())
        except self._franky.CommandException as exc:
            self.failed += 1
            logger.warning("Franka Hand: %s to %.4f m refused: %s", "grasp" if closing else "move", width, exc)
            ok = False
        self._refresh()
        logger.debug("Franka Hand: %s to %.4f m %s in %.2f s (at %.4f m)", "grasp" if closing else "move", width,
                     "done" if ok else "failed", time.monotonic() - start, self._width)

    def close(self) -> None:
        """End the worker (a command in flight completes on the hand) and drop the connection; idempotent.

        The connection is released here, not whenever the object is garbage-collected: franky-sim's hand
        server serves one client at a time, so a lingering connection blocks the next `FrankaHand`."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(2.0 + self.poll_s)
        if not self._thread.is_alive():
            self._gripper = None  # the last reference: libfranka closes the socket

    def __enter__(self) -> FrankaHand:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
