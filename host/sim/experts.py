"""Scripted experts for the simulated tasks: `types.Policy` implementations that know the task's hidden layout.

They answer exactly like a learned policy — `predict(RawObservation) -> (16, 10)` built with
`features.action_chunk` from the CURRENT pose `obs.poses[-1]` — so their chunks go through the same executor,
safety filter and impedance controller; the demonstrations they generate later are ones a policy can imitate.

Each expert follows a keyframe plan (TCP positions, rotations, a press depth and a finger width per keyframe)
that is built from the pose of the FIRST observation, so it starts wherever the arm is. The plan is indexed by
the expert's clock τ, which it reads off the arm rather than counting calls (the observation carries no time,
and how much of a chunk runs before the next observation depends on the latency):

* at every observation τ moves to the plan time whose pose is closest to the measured TCP pose, searched
  forward from the previous τ over `search_s` (pure pursuit: the chunk then leads the arm from where it really
  is, so a late or early observation never makes the targets jump back or race ahead); within `tolerance_m`
  (the controller's tracking error) and where the pose says nothing (a dwell), a pull toward τ + `period_s`
  (the executor's 3 actions at 10 Hz) decides;
* pressing is a separate offset along `press_axis` (down) that the search ignores: the plan runs at the height
  where the tool just touches the surface and the targets lie `press` deeper, so the impedance spring presses
  with ≈ stiffness × depth while the arm, stopped by the surface, is still on the plan;
* a plan starts with a short hold (`lead_in_s`): the executor skips the actions of a late first chunk, and a
  plan that moved at once would then begin with a jump.

`PushExpert` adds feedback on privileged state: between a keyframe approach and retreat, each chunk pushes from
behind the block's current centre toward the goal. docs/tasks.md has the numbers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from polyumi.host.errors import DeployError
from polyumi.learning.data.features import ACTION_HORIZON, RATE_HZ, RawObservation, action_chunk
from polyumi.learning.geometry import interpolate_poses, make_pose, rotation_angle

logger = logging.getLogger(__name__)

__all__ = [
    "EXECUTE_PERIOD_S",
    "Keyframe",
    "KeyframePlan",
    "PushExpert",
    "PushPlan",
    "ScriptedExpert",
    "WipePlan",
    "push_expert",
    "push_keyframes",
    "task_rotation",
    "wipe_expert",
    "wipe_keyframes",
]

FloatArray = npt.NDArray[np.float64]

#: The executor runs 3 actions of each chunk at 10 Hz before it observes again (ExecutorConfig's defaults).
EXECUTE_PERIOD_S = 3.0 / RATE_HZ
_DOWN = np.array([0.0, 0.0, -1.0])


@dataclass(frozen=True)
class Keyframe:
    """One plan point, reached `duration_s` after the previous one (the first keyframe's duration is ignored)."""

    duration_s: float
    position: FloatArray  # (3,) TCP, base frame, at the touching height (no press)
    rotation: FloatArray  # (3, 3)
    press_m: float = 0.0  # extra target depth along the expert's press axis
    width_m: float = 0.0  # finger opening

    def __post_init__(self) -> None:
        if not np.isfinite(self.duration_s) or self.duration_s < 0:
            raise DeployError(f"keyframe duration: expected a finite value >= 0 s, got {self.duration_s}")
        if np.shape(self.position) != (3,) or np.shape(self.rotation) != (3, 3):
            raise DeployError(
                f"keyframe: expected position (3,) and rotation (3, 3), got {np.shape(self.position)} and "
                f"{np.shape(self.rotation)}"
            )
        if self.press_m < 0 or self.width_m < 0:
            raise DeployError(f"keyframe: expected press and width >= 0, got {self.press_m} and {self.width_m}")


def task_rotation(reference: npt.ArrayLike, direction: npt.ArrayLike) -> FloatArray:
    """A TCP rotation pointing straight down with its y axis (the fingers' axis) along ±`direction` (xy).

    The sign is the one closer to the y axis of the `reference` pose (4, 4), so the wrist turns as little as
    possible.
    """
    d = np.asarray(direction, dtype=np.float64).copy()
    d[2] = 0.0
    d /= max(float(np.linalg.norm(d)), 1e-12)
    if float(d @ np.asarray(reference, dtype=np.float64)[:3, 1]) < 0:
        d = -d
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([np.cross(d, z), d, z])


def move_duration(p0: npt.ArrayLike, r0: npt.ArrayLike, p1: npt.ArrayLike, r1: npt.ArrayLike, *,
                  speed: float, angular_speed: float = 0.8, minimum: float = 0.2) -> float:
    """How long a straight move takes at `speed` (m/s) and `angular_speed` (rad/s), at least `minimum` s."""
    dist = float(np.linalg.norm(np.asarray(p1, dtype=np.float64) - np.asarray(p0, dtype=np.float64)))
    angle = float(rotation_angle(np.asarray(r0, dtype=np.float64).T @ np.asarray(r1, dtype=np.float64)))
    return max(dist / speed, angle / angular_speed, minimum)


@dataclass(frozen=True)
class KeyframePlan:
    """Keyframes on the expert's clock: poses (K, 4, 4) at times (K,), presses (K,) and widths (K,)."""

    times: FloatArray
    poses: FloatArray
    press: FloatArray
    widths: FloatArray

    @classmethod
    def from_keyframes(cls, keyframes: Sequence[Keyframe]) -> KeyframePlan:
        if not keyframes:
            raise DeployError("plan: expected at least one keyframe, got none")
        durations = [0.0] + [max(k.duration_s, 1e-3) for k in keyframes[1:]]
        return cls(
            times=np.cumsum(durations),
            poses=make_pose(np.stack([k.rotation for k in keyframes]), np.stack([k.position for k in keyframes])),
            press=np.array([k.press_m for k in keyframes], dtype=np.float64),
            widths=np.array([k.width_m for k in keyframes], dtype=np.float64),
        )

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def sample(self, t: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Plan poses (M, 4, 4) at the touching height, presses (M,) and widths (M,) at times t (held at the ends)."""
        tq = np.atleast_1d(np.asarray(t, dtype=np.float64))
        poses = interpolate_poses(self.times, self.poses, tq)
        return poses, np.interp(tq, self.times, self.press), np.interp(tq, self.times, self.widths)


Planner = Callable[[FloatArray, float], Sequence[Keyframe]]


class ScriptedExpert:
    """A `types.Policy` following the plan `planner(first_pose, first_width)` (see the module docstring)."""

    def __init__(self, planner: Planner, *, name: str, period_s: float = EXECUTE_PERIOD_S, search_s: float = 1.0,
                 time_weight: float = 0.01, rotation_weight: float = 0.05, tolerance_m: float = 0.005,
                 lead_in_s: float = 0.3, press_axis: npt.ArrayLike = _DOWN) -> None:
        if (period_s <= 0 or search_s < period_s or time_weight <= 0 or rotation_weight < 0 or tolerance_m < 0
                or lead_in_s < 0):
            raise DeployError(f"expert: expected period_s > 0, search_s >= period_s, time_weight > 0 and "
                              f"rotation_weight, tolerance_m, lead_in_s >= 0, got {period_s}, {search_s}, "
                              f"{time_weight}, {rotation_weight}, {tolerance_m}, {lead_in_s}")
        axis = np.asarray(press_axis, dtype=np.float64)
        if axis.shape != (3,) or not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
            raise DeployError(f"expert press axis: expected a non-zero (3,) vector, got {axis}")
        self.name = name
        self._planner = planner
        self._period = float(period_s)
        self._search = np.linspace(0.0, float(search_s), round(search_s * 100) + 1)  # 10 ms grid
        self._time_weight = float(time_weight)  # m per s of departure from the nominal advance
        self._rotation_weight = float(rotation_weight)  # m per rad
        self._tolerance = float(tolerance_m)  # closer than this to the plan counts as on it (tracking error)
        self._axis = axis / np.linalg.norm(axis)
        self._lead_in = float(lead_in_s)
        self._plan: KeyframePlan | None = None
        self._tau = 0.0
        self.calls = 0

    def reset(self, seed: int | None = None) -> None:
        """Forget the plan: the next observation starts a new episode (the experts are deterministic)."""
        del seed
        self._plan = None
        self._tau = 0.0
        self.calls = 0

    @property
    def plan(self) -> KeyframePlan | None:
        return self._plan

    @property
    def tau(self) -> float:
        """The expert's clock: the plan time it last placed the arm at (s)."""
        return self._tau

    def finished(self) -> bool:
        """The arm has reached the end of the plan (the expert now holds the last keyframe)."""
        return self._plan is not None and self._tau >= self._plan.duration_s - 1e-9

    def _locate(self, plan: KeyframePlan, pose: FloatArray) -> float:
        """The plan time (≥ the previous τ) whose pose best matches `pose`, pulled toward τ + period."""
        cand = np.minimum(self._tau + self._search, plan.duration_s)
        poses, _, _ = plan.sample(cand)
        dist = np.linalg.norm(poses[:, :3, 3] - pose[:3, 3], axis=1)
        if self._rotation_weight:
            dist += self._rotation_weight * rotation_angle(np.swapaxes(poses[:, :3, :3], 1, 2) @ pose[:3, :3])
        nominal = min(self._tau + self._period, plan.duration_s)
        cost = np.maximum(dist - self._tolerance, 0.0) + self._time_weight * np.abs(cand - nominal)
        return float(cand[int(np.argmin(cost))])

    def predict(self, obs: RawObservation) -> np.ndarray:
        pose = np.asarray(obs.poses[-1], dtype=np.float64)
        width = float(obs.widths[-1])
        if self._plan is None:
            keys = list(self._planner(pose, width))
            if keys and self._lead_in > 0:
                # Hold first: the executor skips the actions of a late first chunk, and a plan that starts
                # moving at once would then begin with a jump (the safety filter's per-step limit).
                k0 = keys[0]
                keys.insert(1, Keyframe(self._lead_in, k0.position, k0.rotation, k0.press_m, k0.width_m))
            self._plan = KeyframePlan.from_keyframes(keys)
            self._tau = 0.0
            logger.info("%s expert: plan of %d keyframes, %.2f s", self.name, len(self._plan.times),
                        self._plan.duration_s)
        else:
            self._tau = self._locate(self._plan, pose)
        self.calls += 1
        times = self._tau + (np.arange(ACTION_HORIZON, dtype=np.float64) + 1.0) / RATE_HZ
        poses, press, widths = self._plan.sample(times)
        poses[:, :3, 3] += press[:, None] * self._axis
        return action_chunk(poses, widths, pose, width)


# ------------------------------------------------------------------------------------------------- wiping
def _check_plan(plan: object, kind: str, names: tuple[str, ...]) -> None:
    """A plan's distances and durations are finite and >= 0, its speeds > 0 (DeployError naming the field)."""
    for name in names:
        value = getattr(plan, name)
        if not np.isfinite(value) or value < 0 or (name.endswith("speed") and value == 0):
            raise DeployError(f"{kind} plan {name}: expected a finite value >= 0 (speeds > 0), got {value}")


@dataclass(frozen=True)
class WipePlan:
    """What the wiping expert knows (privileged): the line and how the eraser sits on the TCP."""

    line_start: FloatArray  # (3,) base frame, on the board surface
    line_end: FloatArray  # (3,)
    contact_z: float  # TCP height at which the eraser's face touches the board (pointing down)
    rotation: FloatArray  # (3, 3) TCP rotation while wiping (eraser's long side across the line)
    width_m: float  # finger opening holding the eraser
    press_m: float = 0.006  # target depth below the touching height (force ≈ stiffness × depth: ~12 N)
    overshoot_m: float = 0.02  # start and end this far beyond the line's ends (the eraser's half length + margin)
    hover_m: float = 0.05  # approach height above the touching height
    approach_speed: float = 0.15  # m/s in free space
    descend_speed: float = 0.04  # m/s towards the board
    wipe_speed: float = 0.07  # m/s along the line
    settle_s: float = 0.5  # press ramp at the start of the line

    def __post_init__(self) -> None:
        _check_plan(self, "wipe", ("press_m", "overshoot_m", "hover_m", "approach_speed", "descend_speed",
                                   "wipe_speed", "settle_s", "width_m"))


def wipe_keyframes(p: WipePlan, pose: FloatArray, width: float) -> list[Keyframe]:
    """Hover over the line's start → descend to touch → press → wipe to the end → release → lift."""
    del width
    start = np.asarray(p.line_start, dtype=np.float64)
    end = np.asarray(p.line_end, dtype=np.float64)
    d = end - start
    d[2] = 0.0
    d /= max(float(np.linalg.norm(d)), 1e-9)
    a = start - p.overshoot_m * d
    b = end + p.overshoot_m * d
    a[2] = b[2] = p.contact_z
    up = np.array([0.0, 0.0, p.hover_m])
    r = np.asarray(p.rotation, dtype=np.float64)
    p0, r0 = pose[:3, 3].copy(), pose[:3, :3].copy()
    w = p.width_m
    keys = [Keyframe(0.0, p0, r0, 0.0, w)]
    keys.append(Keyframe(move_duration(p0, r0, a + up, r, speed=p.approach_speed, minimum=0.5), a + up, r, 0.0, w))
    keys.append(Keyframe(p.hover_m / p.descend_speed, a, r, 0.0, w))
    keys.append(Keyframe(p.settle_s, a, r, p.press_m, w))
    keys.append(Keyframe(float(np.linalg.norm(b - a)) / p.wipe_speed, b, r, p.press_m, w))
    keys.append(Keyframe(0.3, b, r, 0.0, w))
    keys.append(Keyframe(p.hover_m / p.descend_speed / 2.0, b + up, r, 0.0, w))
    return keys


def wipe_expert(plan: WipePlan) -> ScriptedExpert:
    """The board-wiping expert: presses the eraser onto the board and drags it along the whole line."""
    return ScriptedExpert(lambda pose, width: wipe_keyframes(plan, pose, width), name="wipe")


# ------------------------------------------------------------------------------------------------- pushing
@dataclass(frozen=True)
class PushPlan:
    """What the pushing expert knows (privileged): the block's start, the goal and the pusher's geometry."""

    block_xy: FloatArray  # (2,) block centre at the start
    goal_xy: FloatArray  # (2,)
    contact_offset_m: float  # block centre → paddle TCP distance along the push when the paddle touches
    push_z: float  # TCP height while pushing
    rotation: FloatArray  # (3, 3) TCP rotation while pushing (paddle face across the push)
    width_m: float  # finger opening holding the paddle
    standoff_m: float = 0.04  # start this far behind the touching position
    hover_m: float = 0.06  # approach height above push_z
    approach_speed: float = 0.15
    descend_speed: float = 0.06
    push_speed: float = 0.05
    retreat_m: float = 0.03

    def __post_init__(self) -> None:
        _check_plan(self, "push", ("contact_offset_m", "standoff_m", "hover_m", "approach_speed", "descend_speed",
                                   "push_speed", "retreat_m", "width_m"))


def push_keyframes(p: PushPlan, pose: FloatArray, width: float) -> list[Keyframe]:
    """Hover behind the block → descend → push it in a straight line until its centre is on the goal → back off."""
    del width
    block = np.asarray(p.block_xy, dtype=np.float64)
    goal = np.asarray(p.goal_xy, dtype=np.float64)
    u = goal - block
    u /= max(float(np.linalg.norm(u)), 1e-9)
    z = np.array([p.push_z])
    behind = np.concatenate([block - (p.contact_offset_m + p.standoff_m) * u, z])
    final = np.concatenate([goal - p.contact_offset_m * u, z])
    back = np.concatenate([goal - (p.contact_offset_m + p.retreat_m) * u, z])
    up = np.array([0.0, 0.0, p.hover_m])
    r = np.asarray(p.rotation, dtype=np.float64)
    p0, r0 = pose[:3, 3].copy(), pose[:3, :3].copy()
    w = p.width_m
    keys = [Keyframe(0.0, p0, r0, 0.0, w)]
    keys.append(Keyframe(move_duration(p0, r0, behind + up, r, speed=p.approach_speed, minimum=0.5), behind + up,
                         r, 0.0, w))
    keys.append(Keyframe(p.hover_m / p.descend_speed, behind, r, 0.0, w))
    keys.append(Keyframe(float(np.linalg.norm(final - behind)) / p.push_speed, final, r, 0.0, w))
    keys.append(Keyframe(0.3, final, r, 0.0, w))
    keys.append(Keyframe(p.retreat_m / p.push_speed, back, r, 0.0, w))
    keys.append(Keyframe(p.hover_m / p.descend_speed, back + up, r, 0.0, w))
    return keys


class PushExpert:
    """The closed-loop pushing expert (a `types.Policy`): approach behind the block, then steer it onto the goal.

    Privileged: `block_xy()` reads the block's centre from the simulation at every observation. The approach
    (hover behind the block, descend) and the retreat are keyframe plans (`ScriptedExpert`); in between, every
    chunk pushes from the ideal contact pose behind the block's CURRENT centre along the line to the goal, so
    a block that turns or slides off the line is pushed back toward the goal instead of further away.
    """

    def __init__(self, plan: PushPlan, block_xy: Callable[[], npt.ArrayLike], *, done_m: float = 0.004,
                 steer_m: float = 0.03) -> None:
        if not 0 < done_m < steer_m:
            raise DeployError(f"push expert: expected 0 < done_m < steer_m, got {done_m} and {steer_m}")
        self.name = "push"
        self.p = plan
        self._block_xy = block_xy
        self._done_m = float(done_m)  # the block's centre this close to the goal's: done
        self._steer_m = float(steer_m)  # closer than this the push direction is frozen
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        del seed
        self.phase = "approach"
        self._approach = ScriptedExpert(self._approach_keys, name="push/approach")
        self._retreat = ScriptedExpert(self._retreat_keys, name="push/retreat", lead_in_s=0.0)
        self._rotation = np.asarray(self.p.rotation, dtype=np.float64)
        self._u = self._direction(np.asarray(self.p.block_xy, dtype=np.float64))

    def _direction(self, block: FloatArray) -> FloatArray:
        u = np.asarray(self.p.goal_xy, dtype=np.float64) - block
        return np.asarray(u / max(float(np.linalg.norm(u)), 1e-9), dtype=np.float64)

    def _approach_keys(self, pose: FloatArray, width: float) -> list[Keyframe]:
        del width
        p = self.p
        block = np.asarray(self._block_xy(), dtype=np.float64)
        self._u = u = self._direction(block)
        self._rotation = r = task_rotation(make_pose(self._rotation, np.zeros(3)), np.append(u, 0.0))
        behind = np.append(block - (p.contact_offset_m + p.standoff_m) * u, p.push_z)
        up = np.array([0.0, 0.0, p.hover_m])
        p0, r0 = pose[:3, 3].copy(), pose[:3, :3].copy()
        return [Keyframe(0.0, p0, r0, 0.0, p.width_m),
                Keyframe(move_duration(p0, r0, behind + up, r, speed=p.approach_speed, minimum=0.5), behind + up, r,
                         0.0, p.width_m),
                Keyframe(p.hover_m / p.descend_speed, behind, r, 0.0, p.width_m)]

    def _retreat_keys(self, pose: FloatArray, width: float) -> list[Keyframe]:
        del width
        p = self.p
        p0, r0 = pose[:3, 3].copy(), pose[:3, :3].copy()
        back = p0 - np.append(p.retreat_m * self._u, 0.0)
        up = np.array([0.0, 0.0, p.hover_m])
        return [Keyframe(0.0, p0, r0, 0.0, p.width_m), Keyframe(0.3, p0, r0, 0.0, p.width_m),
                Keyframe(p.retreat_m / p.push_speed, back, r0, 0.0, p.width_m),
                Keyframe(p.hover_m / p.descend_speed, back + up, r0, 0.0, p.width_m)]

    def _push(self, pose: FloatArray, width: float, block: FloatArray) -> np.ndarray:
        p = self.p
        goal = np.asarray(p.goal_xy, dtype=np.float64)
        remaining = float(np.linalg.norm(goal - block))
        if remaining > self._steer_m:  # near the goal the direction to it is noise: keep the last one
            self._u = self._direction(block)
            self._rotation = task_rotation(make_pose(self._rotation, np.zeros(3)), np.append(self._u, 0.0))
        u, rot = self._u, self._rotation
        contact = block - p.contact_offset_m * u  # the TCP when the paddle's face touches the block's centre line
        ahead = float((pose[:2, 3] - contact) @ u)  # > 0 once the block has been pushed into (penetration)
        remaining = float((goal - block) @ u)
        steps = (np.arange(ACTION_HORIZON, dtype=np.float64) + 1.0) / RATE_HZ
        s = np.minimum(min(ahead, 0.0) + p.push_speed * steps, remaining)
        xy = contact[None] + s[:, None] * u[None]
        poses = make_pose(np.broadcast_to(rot, (ACTION_HORIZON, 3, 3)),
                          np.column_stack([xy, np.full(ACTION_HORIZON, p.push_z)]))
        return action_chunk(poses, np.full(ACTION_HORIZON, p.width_m), pose, width)

    def predict(self, obs: RawObservation) -> np.ndarray:
        pose = np.asarray(obs.poses[-1], dtype=np.float64)
        width = float(obs.widths[-1])
        if self.phase == "approach":
            chunk = self._approach.predict(obs)
            if not self._approach.finished():
                return chunk
            self.phase = "push"
            logger.info("push expert: behind the block, pushing")
        if self.phase == "push":
            block = np.asarray(self._block_xy(), dtype=np.float64)
            if float((np.asarray(self.p.goal_xy) - block) @ self._u) > self._done_m:
                return self._push(pose, width, block)
            self.phase = "retreat"
            logger.info("push expert: the block is on the goal, backing off")
        return self._retreat.predict(obs)


def push_expert(plan: PushPlan, block_xy: Callable[[], npt.ArrayLike] | None = None) -> ScriptedExpert | PushExpert:
    """The pushing expert: closed-loop on the block's position when `block_xy` reads it (privileged), else an
    open-loop straight push from the block's start to the goal."""
    if block_xy is not None:
        return PushExpert(plan, block_xy)
    return ScriptedExpert(lambda pose, width: push_keyframes(plan, pose, width), name="push")
