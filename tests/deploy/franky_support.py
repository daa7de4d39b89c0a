"""franky-sim's libfranka-protocol simulator (MuJoCo FR3 + Franka Hand) in a subprocess on a loopback address.

The server speaks libfranka's real TCP/UDP protocol, so `franky.Robot(host)` and `franky.Gripper(host)` talk to
it exactly as to an FR3's control box. It is always killed: on leaving the context, and by the kernel if the
test process itself dies (PR_SET_PDEATHSIG, set in the child before it imports anything).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

# Run in the child: die with the parent, optionally arm the reflex injection, then start franky-sim's own entry
# point with our arguments.
_BOOT = (
    "import ctypes, os, signal, sys, runpy\n"
    "ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG\n"
    "if os.environ.get('POLYUMI_SIM_REFLEX'):\n"
    "    sys.path.insert(0, os.environ['POLYUMI_SIM_REFLEX'])\n"
    "    import franky_support; franky_support.install_reflex()\n"
    "sys.argv = ['franky_sim.run_server'] + sys.argv[1:]\n"
    "runpy.run_module('franky_sim.run_server', run_name='__main__', alter_sys=True)\n"
)
_CARTESIAN_REFLEX = 7  # libfranka's research_interface::robot::Error::kCartesianReflex


def install_reflex() -> None:
    """In the server process: SIGUSR1 makes the simulated arm take a Cartesian reflex, as an FR3 does on a
    collision. franky-sim simulates no errors itself, so this patches its robot server: the running motion is
    answered with `kReflexAborted`, the state reports robot mode Reflex with the cartesian_reflex flag until the
    client runs automatic error recovery. libfranka then raises exactly what it raises on a real arm."""
    from typing import Any

    from franky_sim import franka_robot_protocol as protocol
    from franky_sim.franka_robot_server import FrankaRobotServer
    from franky_sim.franka_server import BaseCommand

    flags = {"pending": False, "active": False}
    signal.signal(signal.SIGUSR1, lambda *_: flags.update(pending=True))
    send_state, robot_state = FrankaRobotServer.send_state, FrankaRobotServer.robot_state
    recovery = protocol.AutomaticErrorRecoveryCommand.handle

    def patched_send_state(self: Any) -> None:
        if flags["pending"]:
            flags.update(pending=False, active=True)
            motion = self.current_motion_id
            self.stop_motion(send_preemption_signal=False)
            if motion:
                BaseCommand.send_response(self._tcp_socket, protocol.RobotCommand.kMove, motion,
                                          protocol.MoveStatus.kReflexAborted)
                self.reset_current_motion_id()
        send_state(self)

    def patched_robot_state(self: Any) -> Any:
        state = robot_state.fget(self)
        if not flags["active"]:
            return state
        errors = tuple(i == _CARTESIAN_REFLEX for i in range(41))
        return state.replace(robot_mode=protocol.RobotMode.kReflex, errors=errors, reflex_reason=errors)

    def patched_recovery(self: Any, server: Any) -> None:
        flags["active"] = False
        recovery(self, server)

    FrankaRobotServer.send_state = patched_send_state
    FrankaRobotServer.robot_state = property(patched_robot_state)
    protocol.AutomaticErrorRecoveryCommand.handle = patched_recovery


_READY = re.compile(r"Connect to the server using '([0-9.]+)'")


@dataclass
class SimServer:
    """A running franky-sim server: `host` is the robot's (and the gripper's) address."""

    process: subprocess.Popen[str]
    host: str = ""
    lines: list[str] = field(default_factory=list)

    def output(self) -> str:
        return "".join(self.lines[-40:])

    def reflex(self) -> None:
        """Make the simulated arm take a Cartesian reflex now (needs `franky_sim_server(reflex=True)`)."""
        self.process.send_signal(signal.SIGUSR1)

    def kill(self) -> None:
        """Kill the server now (SIGKILL) and reap it; idempotent."""
        if self.process.poll() is None:
            self.process.kill()
        with suppress(subprocess.TimeoutExpired):  # SIGKILL is not refused; never hang a test session on it
            self.process.wait(5.0)


def _pump(server: SimServer, ready: threading.Event) -> None:
    """Drain the server's output (a full pipe would block it) and spot its ready line."""
    stream = server.process.stdout
    assert stream is not None
    for line in stream:
        server.lines.append(line)
        match = _READY.search(line)
        if match:
            server.host = match.group(1)
            ready.set()
    ready.set()  # EOF: the server died; the waiter checks poll()


@contextmanager
def franky_sim_server(hostname: str | None = None, *, reflex: bool = False,
                      timeout_s: float = 30.0) -> Iterator[SimServer]:
    """Start `python -m franky_sim.run_server -s mujoco` and yield it once it accepts connections.

    `hostname=None` lets the server bind the first free 127.x.y.z itself (free of races with other test
    processes: it tries the next address when ports 1337/1338 are taken). `reflex=True` arms
    `SimServer.reflex()` (see `install_reflex`).
    """
    args = [sys.executable, "-u", "-c", _BOOT, "-s", "mujoco"]
    if hostname is not None:
        args += ["--hostname", hostname]
    env = dict(os.environ, PYTHONWARNINGS="ignore")  # runpy's "found in sys.modules" warning is noise here
    if reflex:
        env["POLYUMI_SIM_REFLEX"] = str(Path(__file__).resolve().parent)
    process = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                               stdin=subprocess.DEVNULL)
    server = SimServer(process)
    ready = threading.Event()
    pump = threading.Thread(target=_pump, args=(server, ready), name="franky-sim-output", daemon=True)
    pump.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not ready.wait(0.05):
            if time.monotonic() > deadline:
                raise TimeoutError(f"franky-sim did not start within {timeout_s:.0f} s:\n{server.output()}")
        if not server.host:
            raise RuntimeError(f"franky-sim exited with {process.poll()}:\n{server.output()}")
        yield server
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)  # run_server's clean shutdown (closes its sockets)
            with suppress(subprocess.TimeoutExpired):
                process.wait(3.0)
        server.kill()
        pump.join(2.0)
        if process.stdout is not None:
            process.stdout.close()
