"""The deployment loop's safety rules: what a policy may command and what the arm may do while it tracks.

Three layers, all configured by one `SafetyConfig` (base frame, metres, seconds):

* `SafetyFilter` checks every trajectory BEFORE the arm sees it: targets a little outside the workspace box, or
  that would put the end effector's lowest point (`ee_points`: the fingertips and the held tool, in the TCP
  frame) below the table limit, are clipped onto the limits (`clip_tolerance_m`); targets further out stop the
  arm (`StopReason.WORKSPACE`), and so do targets tilted further than `max_tilt_rad` from pointing down.
  Consecutive targets (the first one against the measured TCP) that jump further than the per-step limit stop
  it too (`StopReason.JUMP`): a policy's bad output never reaches the controller.
* `SafetyMonitor` (`monitor(config)`) watches every state sample the arm reports while it tracks (1 kHz in
  simulation): the TCP outside the box, the end effector's lowest point below the table limit, the tool tilted
  past the cone, too fast, a joint within its margin of a limit, an external force above
  the limit. The arm stops and raises SafetyStop.
* `Watchdog`: no new chunk for `hold_after_s` → hold the current pose (a late chunk resumes), no new chunk for
  `stop_after_s` → `StopReason.STALE_CHUNK`. `SensorWatchdog` does the same for a live sensor stream that
  stopped delivering (`sensor_hold_after_s` / `sensor_stop_after_s` → `StopReason.STALE_SENSOR`).

Every stop is logged at WARNING with the numbers that caused it. The real FR3's own reflexes (joint torque and
Cartesian force thresholds in libfranka) stay armed underneath; these rules stop earlier and say why.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from polyumi.host.deploy.types import ArmState, StopReason, Trajectory
from polyumi.host.errors import DeployError, SafetyStop
from polyumi.learning.errors import unknown_key_message
from polyumi.learning.geometry import pose_inverse, rotation_angle

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Scene

logger = logging.getLogger(__name__)

__all__ = ["BARE_GRIPPER_POINTS", "SafetyConfig", "SafetyFilter", "SafetyMonitor", "SensorWatchdog", "Watchdog",
           "WatchdogState", "ee_points_from_scene", "monitor", "safety_stop", "tilt"]

# The bare PolyUMI gripper's lowest points in the TCP frame (z along the fingers, y the fingers' motion), as built
# in polyumi.host.sim.scene (kept here so the real arm needs no mujoco; a test checks them against the scene):
# the TCP sits 1 cm above the fingertips (TCP_OFFSET), the tactile finger's back plate reaches 2 mm further, the
# pads are 3.4 cm wide (x) and the outer faces are 8.1 cm from the centre line at the full 9 cm opening (y).
FINGERTIP_Z = 0.012
_FX, _FY = 0.017, 0.081
BARE_GRIPPER_POINTS = np.array([[0.0, 0.0, 0.0], *([sx * _FX, sy * _FY, FINGERTIP_Z]
                                                   for sx in (-1, 1) for sy in (-1, 1))])


def _vec3(name: str, value: object) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise DeployError(f"safety.{name}: expected 3 finite numbers (m), got {value!r}")
    return v


@dataclass(frozen=True)
class SafetyConfig:
    """The limits, in the robot's base frame (the FR3's base on the table top, z = 0 at the table).

    The default box (on the TCP) is the FR3's comfortable reach in front of it: 0.2–0.8 m forward, ±0.45 m
    sideways, up to 0.75 m. The table limit keeps the end effector's lowest point 5 mm above the table top: every
    target is checked at all `ee_points` (the TCP frame; default: the bare gripper's fingertip corners and the
    TCP, `BARE_GRIPPER_POINTS`; `polyumi deploy` adds the held tool's corners from the simulated scene,
    `ee_points_from_scene`, or takes them from `--safety FILE.toml` on the real arm). A board or a block on the
    table is above the limit, so pressing on it is allowed. The tilt cone (75° between the tool's z axis and the
    base's −z) stops a policy that slowly turns the tool up or sideways; the tasks' experts stay within ~10°.
    The per-step jump limit (5 cm, 0.35 rad per 0.1 s step, i.e. 0.5 m/s) is twice the interpolator's speed
    limit, so a policy's normal motion never trips it but a flipped sign or a unit error does.
    The speed limit (0.5 m/s, 2 rad/s) is on the MEASURED TCP twist. The force limit (60 N, sustained for
    20 ms so one-tick contact-solver spikes do not trip it) is above what the scripted wiping expert presses
    with (~12 N, raw peaks ~35 N from the sliding contact's chatter in the twin); on the real arm libfranka's
    collision reflexes (FrankyArm's `collision_force_n`, docs/fr3.md) act underneath.
    """

    workspace_min: np.ndarray = field(default_factory=lambda: np.array([0.20, -0.45, 0.0]))
    workspace_max: np.ndarray = field(default_factory=lambda: np.array([0.80, 0.45, 0.75]))
    table_z_limit: float = 0.005  # m: the lowest height of any `ee_points` (the table top is z = 0)
    ee_points: np.ndarray = field(default_factory=BARE_GRIPPER_POINTS.copy)  # (N, 3) m, the TCP frame
    max_tilt_rad: float = math.radians(75.0)  # the tool's z axis against the base's -z (pointing down)
    tilt_tolerance_rad: float = 0.1  # the measured tilt may exceed the cone by this much (tracking error)
    clip_tolerance_m: float = 0.02  # targets at most this far outside are clipped onto the limits; further: stop
    state_tolerance_m: float = 0.02  # the measured TCP may lag/overshoot the (clipped) targets by this much
    max_jump_m: float = 0.05  # per step of 1/rate_hz between consecutive targets
    max_jump_rad: float = 0.35
    rate_hz: float = 10.0  # the step the jump limits refer to
    max_tcp_speed: float = 0.5  # m/s, measured
    max_tcp_angular_speed: float = 2.0  # rad/s, measured
    joint_margin_rad: float = 0.03
    max_external_force: float = 60.0  # N, the norm of the estimated external force at the TCP
    force_window_s: float = 0.02  # the force must stay above the limit this long
    hold_after_s: float = 1.0  # watchdog: no new chunk this long → hold
    stop_after_s: float = 3.0  # watchdog: no new chunk this long → STALE_CHUNK
    sensor_hold_after_s: float = 0.5  # a live sensor stream without new data this long → hold
    sensor_stop_after_s: float = 2.0  # ... this long → STALE_SENSOR

    def __post_init__(self) -> None:
        lo, hi = _vec3("workspace_min", self.workspace_min), _vec3("workspace_max", self.workspace_max)
        if np.any(lo >= hi):
            raise DeployError(f"safety.workspace: expected min < max on every axis, got {lo} and {hi}")
        object.__setattr__(self, "workspace_min", lo)
        object.__setattr__(self, "workspace_max", hi)
        pts = np.asarray(self.ee_points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1 or not np.all(np.isfinite(pts)):
            raise DeployError(f"safety.ee_points: expected (N, 3) finite points in the TCP frame (m), got shape "
                              f"{pts.shape}")
        object.__setattr__(self, "ee_points", pts)
        if not 0 < self.max_tilt_rad <= math.pi:
            raise DeployError(f"safety.max_tilt_rad: expected in (0, pi], got {self.max_tilt_rad}")
        if not self.tilt_tolerance_rad >= 0:
            raise DeployError(f"safety.tilt_tolerance_rad: expected >= 0, got {self.tilt_tolerance_rad}")
        if not lo[2] <= self.table_z_limit < hi[2]:
            raise DeployError(f"safety.table_z_limit: expected inside the box's z range [{lo[2]}, {hi[2]}), "
                              f"got {self.table_z_limit}")
        for name in ("clip_tolerance_m", "state_tolerance_m", "joint_margin_rad", "force_window_s"):
            if not getattr(self, name) >= 0:
                raise DeployError(f"safety.{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("max_jump_m", "max_jump_rad", "rate_hz", "max_tcp_speed", "max_tcp_angular_speed",
                     "max_external_force", "hold_after_s", "sensor_hold_after_s"):
            if not getattr(self, name) > 0:
                raise DeployError(f"safety.{name}: expected > 0, got {getattr(self, name)}")
        if not self.stop_after_s > self.hold_after_s:
            raise DeployError(f"safety.stop_after_s: expected > hold_after_s ({self.hold_after_s}), "
                              f"got {self.stop_after_s}")
        if not self.sensor_stop_after_s > self.sensor_hold_after_s:
            raise DeployError(f"safety.sensor_stop_after_s: expected > sensor_hold_after_s "
                              f"({self.sensor_hold_after_s}), got {self.sensor_stop_after_s}")

    def with_points(self, points: np.ndarray) -> SafetyConfig:
        """This config with `points` (N, 3, TCP frame: a held tool's corners) added to `ee_points`."""
        import dataclasses

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return dataclasses.replace(self, ee_points=np.unique(np.concatenate([self.ee_points, pts]), axis=0))

    @classmethod
    def from_mapping(cls, values: dict[str, Any], source: str = "safety") -> SafetyConfig:
        """A config from a TOML table (`--safety FILE.toml`): the field names, unknown keys refused."""
        names = [f.name for f in fields(cls)]
        for key in values:
            if key not in names:
                raise DeployError(unknown_key_message(f"{source}: {key}", key, names))
        try:
            kwargs: dict[str, Any] = {k: (np.asarray(v, dtype=np.float64) if k in ("workspace_min", "workspace_max",
                                                                                   "ee_points") else float(v))
                                      for k, v in values.items()}
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:
            raise DeployError(f"{source}: {exc}") from exc

    def as_dict(self) -> dict[str, Any]:
        """JSON-able (deploy.json)."""
        return {f.name: (v.tolist() if isinstance(v := getattr(self, f.name), np.ndarray) else v)
                for f in fields(self)}

    @property
    def lower(self) -> np.ndarray:
        """The lowest allowed TCP position: the box's minimum with z raised to the table limit (the TCP is one of
        the `ee_points`)."""
        lo = self.workspace_min.copy()
        lo[2] = max(lo[2], self.table_z_limit)
        return lo


def ee_points_from_scene(scene: Scene) -> np.ndarray:
    """(N, 3) the corners of every end-effector geom's bounding box (the held tool's included) that lie beyond the
    TCP along the fingers, in the TCP frame, from a simulated scene as built (fingers open: the widest case)."""
    tcp = scene.tcp_pose()
    inv = pose_inverse(tcp)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    out = []
    for g in np.asarray(scene.ee_geom_ids, dtype=int).tolist():
        aabb = scene.model.geom_aabb[g]
        local = aabb[:3] + signs * aabb[3:]  # (8, 3) in the geom's frame
        world = local @ scene.data.geom_xmat[g].reshape(3, 3).T + scene.data.geom_xpos[g]
        out.append(world @ inv[:3, :3].T + inv[:3, 3])
    pts = np.concatenate(out) if out else np.zeros((0, 3))
    return np.round(pts[pts[:, 2] > 0.0], 5)


def tilt(rotation: np.ndarray) -> np.ndarray:
    """The angle (rad) between the tool's z axis (the fingers) and the base's -z, for (..., 3, 3) rotations."""
    out: np.ndarray = np.arccos(np.clip(-np.asarray(rotation, dtype=np.float64)[..., 2, 2], -1.0, 1.0))
    return out


def safety_stop(reason: StopReason, detail: str) -> SafetyStop:
    """Log a stop at WARNING (with its numbers) and return the exception to raise."""
    logger.warning("safety stop (%s): %s", reason.value, detail)
    return SafetyStop(reason.value, detail)


def _fmt(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"


class SafetyFilter:
    """Checks and clips every commanded trajectory before it reaches the arm.

    `filter(trajectory, tcp_pose, now)` returns the trajectory with slightly-out targets clipped onto the limits
    (counted in `clipped`), or raises SafetyStop (WORKSPACE, JUMP) and the caller stops the arm.
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.clipped = 0  # targets clipped since construction

    def filter(self, trajectory: Trajectory, tcp_pose: np.ndarray, now: float, *,
               commit_until: float | None = None) -> Trajectory:
        """The checked trajectory; `tcp_pose` at `now` is where the arm is (the first target's jump reference).

        Targets up to `commit_until` (the plan's executed actions; None: all) must pass, or SafetyStop. A later
        target that fails (the chunk's unensembled tail, re-predicted by the next chunk anyway) cuts the
        trajectory short there: the arm holds the last good target if no new chunk comes, and never follows the
        tail out of bounds.
        """
        c = self.config
        poses = np.array(trajectory.poses, dtype=np.float64)
        times = np.asarray(trajectory.times, dtype=np.float64)
        widths = np.asarray(trajectory.widths, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or times.shape != (poses.shape[0],) or times.size == 0:
            raise DeployError(f"safety filter: expected K >= 1 times and (K, 4, 4) poses, got {times.shape} and "
                              f"{poses.shape}")
        if not np.all(np.isfinite(poses)) or not np.all(np.isfinite(times)):
            raise safety_stop(StopReason.WORKSPACE, "a target is not finite (NaN or inf)")
        lo, hi = c.workspace_min, c.workspace_max
        p = poses[:, :3, 3].copy()
        box_excess = np.maximum(np.maximum(lo - p, p - hi), 0.0).max(axis=1)
        clipped = np.clip(p, lo, hi)
        # the end effector's lowest point of each target (the TCP is one of the points): the TCP height it needs
        drop = np.einsum("kj,nj->kn", poses[:, 2, :3], c.ee_points)  # (K, N) each point's z relative to the TCP
        lowest = np.argmin(drop, axis=1)
        z_need = c.table_z_limit - drop[np.arange(len(drop)), lowest]
        deficit = np.maximum(z_need - p[:, 2], 0.0)
        clipped[:, 2] = np.maximum(clipped[:, 2], z_need)
        excess = np.maximum(box_excess, deficit)
        poses[:, :3, 3] = clipped
        tilts = tilt(poses[:, :3, :3])
        ref = np.concatenate([np.asarray(tcp_pose, dtype=np.float64)[None], poses])
        ref_t = np.concatenate([[float(now)], times])
        steps = np.maximum(1.0, np.diff(ref_t) * c.rate_hz)
        dist = np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1) / steps
        angle = rotation_angle((pose_inverse(ref[:-1]) @ ref[1:])[:, :3, :3]) / steps
        bad = (excess > c.clip_tolerance_m) | (tilts > c.max_tilt_rad) | (dist > c.max_jump_m) | (
            angle > c.max_jump_rad)
        if np.any(bad):
            i = int(np.argmax(bad))
            if excess[i] > c.clip_tolerance_m:
                reason = StopReason.WORKSPACE
                if deficit[i] >= box_excess[i]:
                    pt = c.ee_points[lowest[i]]
                    detail = (f"target {i} at t={times[i]:.3f} s, TCP at {_fmt(p[i])} m puts the end effector's "
                              f"lowest point ({_fmt(pt)} m in the TCP frame) {deficit[i] * 1000:.0f} mm below the "
                              f"table limit z = {c.table_z_limit:.3f} m (clip tolerance "
                              f"{c.clip_tolerance_m * 1000:.0f} mm)")
                else:
                    detail = (f"target {i} at t={times[i]:.3f} s, position {_fmt(p[i])} m is outside the workspace "
                              f"box by {box_excess[i] * 1000:.0f} mm (box {_fmt(c.lower)}..{_fmt(hi)} m, clip "
                              f"tolerance {c.clip_tolerance_m * 1000:.0f} mm)")
            elif tilts[i] > c.max_tilt_rad:
                reason = StopReason.WORKSPACE
                detail = (f"target {i} at t={times[i]:.3f} s tilts the tool {math.degrees(tilts[i]):.0f} deg from "
                          f"pointing down (limit {math.degrees(c.max_tilt_rad):.0f} deg)")
            else:
                reason = StopReason.JUMP
                if i == 0:
                    detail = (f"the plan starts {dist[0] * steps[0]:.3f} m / {angle[0] * steps[0]:.3f} rad from "
                              f"the measured TCP at t={times[0]:.3f} s: {dist[0]:.3f} m / {angle[0]:.3f} rad per "
                              f"step (tracking error, or a chunk far from where the arm is; limits "
                              f"{c.max_jump_m} m, {c.max_jump_rad} rad per {1 / c.rate_hz:.2f} s)")
                else:
                    detail = (f"target {i} at t={times[i]:.3f} s jumps {dist[i]:.3f} m / {angle[i]:.3f} rad per "
                              f"step from target {i - 1} (limits {c.max_jump_m} m, {c.max_jump_rad} rad per "
                              f"{1 / c.rate_hz:.2f} s)")
            if i == 0 or commit_until is None or times[i] <= commit_until + 1e-9:
                raise safety_stop(reason, detail)
            logger.info("safety: the plan's tail is cut at target %d of %d (%s): %s", i, len(times), reason.value,
                        detail)
            poses, times, excess = poses[:i], times[:i], excess[:i]
            widths = widths[:i] if widths.size else widths
        n_clip = int(np.count_nonzero(excess > 0))
        if n_clip:
            self.clipped += n_clip
            logger.info("safety: clipped %d of %d targets onto the workspace limits (at most %.1f mm outside)",
                        n_clip, len(times), float(excess.max()) * 1000)
        return Trajectory(times=times, poses=poses, widths=widths)


class SafetyMonitor:
    """A `StateMonitor`: called with every state sample, returns the StopReason of the first broken rule.

    The box is the filter's (targets are clipped onto it) widened by `state_tolerance_m` for tracking error.
    `last_detail` says what tripped (the arm puts it into its SafetyStop; it is logged here at WARNING).
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self.last_detail = ""
        self._force_since: float | None = None
        self.peak_force = 0.0
        self.peak_speed = 0.0
        tol = config.state_tolerance_m
        self._lo = tuple(float(v) - tol for v in config.lower)
        self._hi = tuple(float(v) + tol for v in config.workspace_max)
        self._points_t = np.ascontiguousarray(config.ee_points.T)  # (3, N)
        self._reach = float(np.linalg.norm(config.ee_points, axis=1).max())  # no point is further from the TCP
        self._floor = config.table_z_limit - tol
        self._cos_tilt = math.cos(min(config.max_tilt_rad + config.tilt_tolerance_rad, math.pi))

    def reset(self) -> None:
        """Forget the force history and peaks (a new episode)."""
        self._force_since = None
        self.peak_force = 0.0
        self.peak_speed = 0.0

    def _stop(self, reason: StopReason, detail: str) -> StopReason:
        self.last_detail = detail
        logger.warning("safety stop (%s): %s", reason.value, detail)
        return reason

    def __call__(self, state: ArmState) -> StopReason | None:
        # Called every control tick (1 kHz): scalar arithmetic on a few elements (~1/3 the cost of numpy
        # reductions on 3- and 7-vectors); the message is only formatted when a rule trips.
        c = self.config
        tcp = state.tcp_pose
        x, y, z = float(tcp[0, 3]), float(tcp[1, 3]), float(tcp[2, 3])
        lo, hi = self._lo, self._hi
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            where = "below the table limit" if z < lo[2] else "outside the workspace box"
            return self._stop(StopReason.WORKSPACE, f"TCP at [{x:.3f}, {y:.3f}, {z:.3f}] m is {where} at "
                              f"t={state.t:.3f} s (box {_fmt(np.array(lo))}..{_fmt(np.array(hi))} m with "
                              f"{c.state_tolerance_m * 1000:.0f} mm tolerance)")
        lowest = z if z - self._reach >= self._floor else z + float((tcp[2, :3] @ self._points_t).min())
        if lowest < self._floor:
            return self._stop(StopReason.WORKSPACE, f"the end effector's lowest point is at z = {lowest:.3f} m, below "
                              f"the table limit {c.table_z_limit:.3f} m (TCP at [{x:.3f}, {y:.3f}, {z:.3f}] m, "
                              f"t={state.t:.3f} s, {c.state_tolerance_m * 1000:.0f} mm tolerance)")
        if -float(tcp[2, 2]) < self._cos_tilt:
            return self._stop(StopReason.WORKSPACE, f"the tool is tilted "
                              f"{math.degrees(math.acos(max(-1.0, min(1.0, -float(tcp[2, 2]))))):.0f} deg from "
                              f"pointing down at t={state.t:.3f} s (limit {math.degrees(c.max_tilt_rad):.0f} deg + "
                              f"{math.degrees(c.tilt_tolerance_rad):.0f} deg tolerance)")
        tw = state.tcp_twist.tolist()
        v = math.sqrt(tw[0] * tw[0] + tw[1] * tw[1] + tw[2] * tw[2])
        w = math.sqrt(tw[3] * tw[3] + tw[4] * tw[4] + tw[5] * tw[5])
        self.peak_speed = max(self.peak_speed, v)
        if v > c.max_tcp_speed or w > c.max_tcp_angular_speed:
            return self._stop(StopReason.SPEED, f"TCP speed {v:.3f} m/s, {w:.2f} rad/s at t={state.t:.3f} s "
                              f"(limits {c.max_tcp_speed} m/s, {c.max_tcp_angular_speed} rad/s)")
        margin = c.joint_margin_rad
        for j, (q, lower, upper) in enumerate(zip(state.q.tolist(), state.joint_lower.tolist(),
                                                  state.joint_upper.tolist(), strict=True)):
            room = min(q - lower, upper - q)
            if room < margin:
                return self._stop(StopReason.JOINT_LIMIT, f"joint {j + 1} at {q:.3f} rad is {room:.3f} rad from "
                                  f"its limit [{lower:.3f}, {upper:.3f}] at t={state.t:.3f} s (margin {margin} rad)")
        wr = state.external_wrench.tolist()
        f = math.sqrt(wr[0] * wr[0] + wr[1] * wr[1] + wr[2] * wr[2])
        self.peak_force = max(self.peak_force, f)
        if f > c.max_external_force:
            if self._force_since is None:
                self._force_since = state.t
            if state.t - self._force_since >= c.force_window_s - 1e-9:
                return self._stop(StopReason.EXTERNAL_FORCE,
                                  f"external force {f:.1f} N above {c.max_external_force} N for "
                                  f"{(state.t - self._force_since) * 1000:.0f} ms at t={state.t:.3f} s")
        else:
            self._force_since = None
        return None


def monitor(config: SafetyConfig) -> SafetyMonitor:
    """The state monitor for `Arm.wait_until` (a fresh one per episode)."""
    return SafetyMonitor(config)


class SensorWatchdog:
    """Live sensor streams (`LiveSensors.ages()`): the oldest stream's age past `sensor_hold_after_s` → hold (no
    new observation is sent, arriving chunks are dropped), past `sensor_stop_after_s` → STALE_SENSOR. A policy
    must not act on a frozen image."""

    def __init__(self, config: SafetyConfig) -> None:
        self.hold_after_s = config.sensor_hold_after_s
        self.stop_after_s = config.sensor_stop_after_s
        self.state = WatchdogState.RUN
        self.holds = 0
        self.detail = ""

    def check(self, ages: dict[str, float]) -> WatchdogState:
        """The verdict for the streams' ages (s since their newest data); transitions logged at WARNING."""
        name, age = max(ages.items(), key=lambda kv: kv[1], default=("", 0.0))
        if age >= self.stop_after_s:
            self.detail = f"the {name} stream delivered nothing for {age:.2f} s (stop after {self.stop_after_s} s)"
            if self.state is not WatchdogState.STOP:
                logger.warning("safety stop (%s): %s", StopReason.STALE_SENSOR.value, self.detail)
            self.state = WatchdogState.STOP
        elif age >= self.hold_after_s:
            if self.state is WatchdogState.RUN:
                logger.warning("sensor watchdog: the %s stream delivered nothing for %.2f s (hold after %.2f s): "
                               "holding the current pose", name, age, self.hold_after_s)
                self.holds += 1
            self.state = WatchdogState.HOLD
        else:
            if self.state is WatchdogState.HOLD:
                logger.info("sensor watchdog: the streams are fresh again; resuming")
            self.state = WatchdogState.RUN
        return self.state


class WatchdogState(enum.StrEnum):
    RUN = "run"
    HOLD = "hold"
    STOP = "stop"


class Watchdog:
    """The stale-chunk watchdog on the robot clock: `feed(t)` at every applied chunk, `check(t)` before waiting.

    Holding (rather than finishing the newest chunk's unensembled tail) after `hold_after_s` keeps the arm where
    it is once the plan is old; a late chunk resumes it. After `stop_after_s` it is a stop (STALE_CHUNK).
    """

    def __init__(self, config: SafetyConfig) -> None:
        self.hold_after_s = config.hold_after_s
        self.stop_after_s = config.stop_after_s
        self.last_feed = 0.0
        self.state = WatchdogState.RUN
        self.holds = 0

    def reset(self, t: float) -> None:
        """Start watching at `t` (the episode's start)."""
        self.last_feed = float(t)
        self.state = WatchdogState.RUN
        self.holds = 0

    def feed(self, t: float) -> None:
        """A new chunk was applied at `t`."""
        if self.state is WatchdogState.HOLD:
            logger.info("watchdog: a chunk arrived after %.2f s; resuming", t - self.last_feed)
        self.last_feed = float(t)
        self.state = WatchdogState.RUN

    @property
    def hold_deadline(self) -> float:
        return self.last_feed + self.hold_after_s

    @property
    def stop_deadline(self) -> float:
        return self.last_feed + self.stop_after_s

    def check(self, t: float) -> WatchdogState:
        """The state at `t`; logs the transitions to hold and to stop at WARNING."""
        age = t - self.last_feed
        if age >= self.stop_after_s - 1e-9:
            if self.state is not WatchdogState.STOP:
                logger.warning("safety stop (%s): no new chunk for %.2f s (stop after %.2f s)",
                               StopReason.STALE_CHUNK.value, age, self.stop_after_s)
            self.state = WatchdogState.STOP
        elif age >= self.hold_after_s - 1e-9 and self.state is WatchdogState.RUN:
            logger.warning("watchdog: no new chunk for %.2f s (hold after %.2f s): holding the current pose",
                           age, self.hold_after_s)
            self.state = WatchdogState.HOLD
            self.holds += 1
        return self.state

    def stop_error(self, t: float) -> SafetyStop:
        """The SafetyStop for a stale chunk at `t` (already logged by `check`)."""
        return SafetyStop(StopReason.STALE_CHUNK.value,
                          f"no new chunk for {t - self.last_feed:.2f} s (stop after {self.stop_after_s:.2f} s)")
