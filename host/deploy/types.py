"""The interfaces between the deployment loop and the robots it drives (the MuJoCo twin and the real FR3).

The loop sees only these protocols, so the same code runs a policy in simulation and in the lab:

* `Arm`: an FR3 tracking a time-stamped TCP trajectory with a Cartesian impedance law at 1 kHz
  (`polyumi.host.sim.robot.SimArm` in MuJoCo, `polyumi.host.deploy.franky_arm.FrankyArm` on a real arm);
* `Gripper`: continuous position at 200 Hz in simulation, event-based for the stock Franka Hand;
* `Sensors`: the observation streams the policy sees (wrist and tactile RGB, contact audio);
* `Policy`: anything with `predict(RawObservation) -> (16, 10)`, the interface of `load_policy(...)`.

Frames and units: poses are 4×4 homogeneous matrices of the TCP in the robot's base frame (metres), widths are
metres between the fingers, times are seconds on the robot's clock (`Arm.now()`: simulated time in MuJoCo, a
monotonic clock on the real arm).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from polyumi.learning.data.features import RawObservation

__all__ = ["Arm", "ArmState", "Gripper", "Policy", "SensorFrame", "Sensors", "StopReason", "Trajectory"]


class StopReason(enum.StrEnum):
    """Why the arm stopped; every stop is logged with one of these and ends up in the rollout's metrics."""

    DONE = "done"  # the episode ran to its end (or the task reported success)
    INTERRUPTED = "interrupted"  # Ctrl-C / a stop request
    WORKSPACE = "workspace"  # a target or the TCP left the workspace box or went below the table limit
    SPEED = "speed"  # the TCP moved faster than the speed limit
    JUMP = "jump"  # a commanded target jumped further than the per-step limit
    STALE_CHUNK = "stale_chunk"  # no new chunk within the watchdog's stop timeout
    STALE_SENSOR = "stale_sensor"  # a live sensor stream delivered nothing within the sensor watchdog's timeout
    JOINT_LIMIT = "joint_limit"  # a joint came within its margin of a limit
    EXTERNAL_FORCE = "external_force"  # the estimated external force exceeded the limit
    INFERENCE = "inference"  # the inference server failed and the client gave up
    ROBOT_ERROR = "robot_error"  # the arm or the simulation reported an error


@dataclass(frozen=True)
class ArmState:
    """One sample of the arm's state on the robot's clock."""

    t: float
    tcp_pose: np.ndarray  # (4, 4) base frame
    tcp_twist: np.ndarray  # (6,) [v (m/s), ω (rad/s)], base frame
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad/s
    external_wrench: np.ndarray  # (6,) [f (N), τ (Nm)] the arm estimates at the TCP, base frame
    joint_lower: np.ndarray  # (7,) the model's / robot's joint limits
    joint_upper: np.ndarray  # (7,)


@dataclass(frozen=True)
class Trajectory:
    """Absolute TCP targets at increasing robot-clock times; a backend samples it at its own control rate
    (linear position, slerp rotation: `polyumi.host.deploy.interpolate.sample`). Before `times[0]` the
    backend holds its current command; after `times[-1]` it holds `poses[-1]`."""

    times: np.ndarray  # (K,) strictly increasing, robot clock
    poses: np.ndarray  # (K, 4, 4)
    widths: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) gripper targets, or empty


# Called by Arm.wait_until on every control tick (sim) or state update (real) with the newest state;
# it returns a StopReason to stop the arm (the Arm then stops and raises SafetyStop) or None.
StateMonitor = Callable[[ArmState], StopReason | None]


@runtime_checkable
class Arm(Protocol):
    """An FR3 tracking TCP trajectories with a compliant Cartesian impedance controller."""

    def now(self) -> float:
        """The robot clock (s)."""
        ...

    def state(self) -> ArmState:
        """The newest state sample."""
        ...

    def set_trajectory(self, trajectory: Trajectory) -> None:
        """Replace the tracked trajectory (takes effect on the next control tick)."""
        ...

    def hold(self) -> None:
        """Track the current TCP pose (a trajectory of one point, now)."""
        ...

    def wait_until(self, t: float, *, monitor: StateMonitor | None = None,
                   until: Callable[[], bool] | None = None) -> None:
        """Let the robot clock reach `t` while the controller tracks (sim: steps the physics; real: sleeps).

        Returns early when `until()` becomes true (checked at least every 10 ms of robot time). `monitor` is
        called with each new state; a StopReason from it stops the arm and raises SafetyStop.
        """
        ...

    def stop(self, reason: StopReason) -> None:
        """Stop moving now (hold position, then release the controller); idempotent; logs the reason."""
        ...

    def close(self) -> None:
        """Release the connection / simulation."""
        ...


@runtime_checkable
class Gripper(Protocol):
    """The gripper's fingers: `command` is non-blocking, `width` reads the newest measurement."""

    def command(self, width: float) -> None:
        """Ask for a finger opening (m), clipped to the gripper's range."""
        ...

    def width(self) -> float:
        """The measured finger opening (m)."""
        ...


@dataclass(frozen=True)
class SensorFrame:
    """The newest samples of the gripper's sensors at robot time `t`."""

    t: float
    wrist: np.ndarray  # (H, W, 3) uint8 RGB, the wrist (GoPro) view
    tactile: np.ndarray  # (H, W, 3) uint8 RGB, the tactile finger's internal camera
    audio: np.ndarray  # (N,) float32 in [-1, 1] at 16 kHz: everything since the previous read


@runtime_checkable
class Sensors(Protocol):
    """Renders / reads the observation streams."""

    def read(self) -> SensorFrame:
        """The current frames and the audio since the last read."""
        ...


@runtime_checkable
class Policy(Protocol):
    """`load_policy(run_dir)` satisfies this; so do the scripted experts and the inference-server client."""

    def predict(self, obs: RawObservation) -> np.ndarray:
        """The (16, 10) float32 action chunk for one observation (see polyumi.learning.data.features)."""
        ...

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode."""
        ...
