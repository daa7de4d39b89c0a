"""Simulated contact-rich tasks for the MuJoCo twin, with their scoring and scripted experts (docs/tasks.md).

A task contributes fixtures to the scene (`fixtures()`: the board and line, the block and goal, and the tool on
the end effector, randomized from the task's seed), finds its ids in the compiled scene (`bind`), keeps score
from a 1 kHz physics hook (`on_step`, decimated: it runs inside the controller's loop), and says when the
episode is over (`done`) and how it went (`metrics`: JSON-able, with "success" = "full" | "partial" | "failure"
and a numeric "score"). Use:

    task = make_task("wipe", seed)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    arm = SimArm(scene, on_step=[audio.on_step, task.on_step])
    run_episode(arm, ..., task=task, start_pose=task.start_pose(scene))

* `WipeTask` ("wipe"): the paper's board wiping. A ~25 cm ink line (position, angle and length slightly
  randomized) on a whiteboard; an eraser held between the fingers. Ink is erased where the eraser's felt lies on
  it while it presses the board with more than `erase_force_n`; erased ink turns transparent, so the wrist camera
  sees the progress. Scored as in the paper, failure first: failure when board contact was lost (no contact
  for longer than `contact_loss_s` after the first contact, before the line was complete — or no contact at
  all), even if the line ends erased; else full success when the complete line is erased (every segment, each
  sampled at its ends, centre and both ink edges: `full_fraction` = 1.0); else partial (contact kept, ink left).
* `PushTask` ("push"): push a block across the table into a goal disc with a paddle held between the fingers.
  The pusher must keep the block's face in contact and steer it; full when the block's centre ends within
  `goal_radius_m` of the goal, partial when it ends at least half-way there, failure otherwise — and failure,
  whatever the end state, when the block tipped over at any time or left the table.
"""

from __future__ import annotations

import abc
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import numpy.typing as npt

from polyumi.host.errors import DeployError
from polyumi.host.sim.experts import (
    PushExpert,
    PushPlan,
    ScriptedExpert,
    WipePlan,
    push_expert,
    task_rotation,
    wipe_expert,
)
from polyumi.host.sim.scene import SLIDING_SOLIMP
from polyumi.learning.geometry import axis_angle_matrix, make_pose, quat_from_matrix

if TYPE_CHECKING:
    from polyumi.host.sim.scene import Fixture, Scene, SceneHandles

logger = logging.getLogger(__name__)

__all__ = [
    "TASKS",
    "PushConfig",
    "PushTask",
    "Task",
    "WipeConfig",
    "WipeTask",
    "make_task",
]

FloatArray = npt.NDArray[np.float64]
_GEOM = mujoco.mjtGeom
_SUCCESS = ("full", "partial", "failure")


def _quat(rotation: FloatArray) -> list[float]:
    return [float(v) for v in quat_from_matrix(rotation)]


def _yaw(angle: float) -> FloatArray:
    return axis_angle_matrix(np.array([0.0, 0.0, 1.0]), angle)


def _home_tcp(scene: Scene) -> FloatArray:
    """The TCP pose at the scene's home posture (computed on a scratch copy: the scene's state is untouched)."""
    d = mujoco.MjData(scene.model)
    d.qpos[:] = scene.model.qpos0
    d.qpos[scene.arm_qpos_adr] = scene.config.home_q
    mujoco.mj_kinematics(scene.model, d)
    return make_pose(d.site_xmat[scene.tcp_site_id].reshape(3, 3).copy(), d.site_xpos[scene.tcp_site_id].copy())


def _geom_id(scene: Scene, name: str) -> int:
    index = int(mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, name))
    if index < 0:
        raise DeployError(f"task: the scene has no geom {name!r}: was it built with this task's fixtures()?")
    return index


def _geom_mask(scene: Scene, geoms: list[int]) -> npt.NDArray[np.bool_]:
    mask = np.zeros(scene.model.ngeom, dtype=bool)
    mask[geoms] = True
    return mask


def _pair_force(scene: Scene, tool: npt.NDArray[np.bool_], other: int, buf: FloatArray) -> float:
    """The total normal force (N) of the active contacts between the `tool` geoms (a mask over all geoms) and
    the `other` geom."""
    d = scene.data
    if d.ncon == 0:
        return 0.0
    g = d.contact.geom
    hits = np.flatnonzero((tool[g[:, 0]] & (g[:, 1] == other)) | (tool[g[:, 1]] & (g[:, 0] == other)))
    total = 0.0
    for i in hits:
        mujoco.mj_contactForce(scene.model, d, int(i), buf)
        total += max(float(buf[0]), 0.0)
    return total


class _ContactLog:
    """Contact bookkeeping at the check rate: first touch, total contact time, the longest gap, forces.

    The normal force is low-passed (first order, `filter_s`) before any threshold: a tool sliding under
    friction on MuJoCo's default soft contacts chatters at ~100–300 Hz (0 ↔ 2× the mean force; the task's sliding
    surfaces use `SLIDING_SOLIMP`, which removes it, but a learned policy may still tap or bounce), which is not
    a loss of contact; the filtered force is the mean the tool presses with.
    """

    def __init__(self, filter_s: float) -> None:
        self.filter_s = filter_s
        self.force = 0.0  # filtered normal force (N)
        self.first: float | None = None
        self.last: float | None = None
        self.time_s = 0.0
        self.max_gap_s = 0.0
        self.force_sum = 0.0
        self.force_max = 0.0
        self.samples = 0
        self.touches = 0  # separate contact episodes

    def update(self, t: float, force: float, threshold: float, dt: float, count_gaps: bool) -> bool:
        """Feed the raw normal force at time t (every dt); returns whether the tool is in contact."""
        alpha = dt / (self.filter_s + dt)
        self.force += alpha * (force - self.force)
        touching = self.force >= threshold
        if touching:
            if self.first is None:
                self.first = t
            if self.last is None or t - self.last > dt * 1.5:
                self.touches += 1
            if count_gaps and self.last is not None:
                self.max_gap_s = max(self.max_gap_s, t - self.last - dt)
            self.last = t
            self.time_s += dt
            self.force_sum += self.force
            self.force_max = max(self.force_max, self.force)
            self.samples += 1
        return touching

    def open_gap(self, now: float) -> float:
        return 0.0 if self.last is None else max(now - self.last, 0.0)

    def as_dict(self, t0: float) -> dict[str, Any]:
        return {
            "first_contact_s": None if self.first is None else round(self.first - t0, 3),
            "contact_time_s": round(self.time_s, 3),
            "touches": self.touches,
            "mean_normal_force_n": round(self.force_sum / self.samples, 3) if self.samples else 0.0,
            "max_normal_force_n": round(self.force_max, 3),
        }


class Task(abc.ABC):
    """A simulated task (see the module docstring). One instance is one episode's layout, drawn from `seed`."""

    name: str
    duration_s: float

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._scene: Scene | None = None

    @abc.abstractmethod
    def fixtures(self) -> list[Fixture]:
        """What to add to the scene (the same list for the same seed)."""

    @abc.abstractmethod
    def bind(self, scene: Scene) -> None:
        """Find the task's ids in the compiled scene and reset the score (call again after `scene.reset`)."""

    @abc.abstractmethod
    def on_step(self, scene: Scene) -> None:
        """The 1 kHz physics hook (`SimArm(on_step=[...])`); cheap: decimated inside."""

    @abc.abstractmethod
    def metrics(self) -> dict[str, Any]:
        """JSON-able: "success" ("full" | "partial" | "failure"), "score" (float) and task details."""

    @abc.abstractmethod
    def done(self) -> bool:
        """The episode may end now (the task is solved and the tool has let go)."""

    @abc.abstractmethod
    def expert(self) -> ScriptedExpert | PushExpert:
        """The scripted expert for this layout (a `types.Policy`); after `bind`."""

    def start_pose(self, scene: Scene) -> FloatArray:
        """Where every episode starts: the TCP at the scene's home posture (the paper's fixed initial
        configuration; the layout, not the start, is randomized)."""
        return _home_tcp(scene)

    def _bound(self) -> Scene:
        if self._scene is None:
            raise DeployError(f"task {self.name!r}: call bind(scene) first")
        return self._scene


# ------------------------------------------------------------------------------------------------------ wipe
@dataclass(frozen=True)
class WipeConfig:
    """The board, the line's randomization, the eraser and the scoring rules (m, s, N, rad)."""

    duration_s: float = 20.0
    board_center: tuple[float, float] = (0.50, 0.0)  # xy on the table, in front of the robot
    board_half: tuple[float, float, float] = (0.20, 0.20, 0.006)  # a whiteboard tile, 12 mm thick
    line_length: float = 0.25  # the paper's ≈ 25 cm
    length_jitter: float = 0.02  # ± uniform
    position_jitter: float = 0.03  # ± uniform on x and y of the line's centre
    angle_jitter: float = math.radians(10.0)  # ± uniform about the nominal direction (across the robot, y)
    segments: int = 50  # the line is erased (turns transparent) in this many pieces (5 mm each)
    ink_half_width: float = 0.003  # a 6 mm marker stroke
    eraser_half: tuple[float, float] = (0.03, 0.012)  # felt footprint: 6 cm across the stroke, 2.4 cm along it
    eraser_height: float = 0.03  # TCP → felt face; the felt reaches 2 cm beyond the fingertips
    felt_thickness: float = 0.008
    felt_friction: float = 0.35
    erase_force_n: float = 2.0  # the felt erases only while pressing harder than this (total normal force)
    contact_force_n: float = 0.5  # "in contact" for the scoring
    force_filter_s: float = 0.02  # time constant of the low-pass on the normal force (see _ContactLog)
    face_tolerance: float = 0.0015  # ink within this distance of the felt's face counts as under it
    full_fraction: float = 1.0  # full success at or above this erased fraction of segments (all: "complete")
    contact_loss_s: float = 0.5  # no contact for longer than this (after the first, before complete) = lost
    release_s: float = 0.3  # done: the line is erased and the eraser has been off the board this long
    check_every: int = 5  # physics steps between two checks (5 ms at 1 kHz)
    press_m: float = 0.006  # the expert's target depth below the board (≈ 12 N at the default 2000 N/m)
    grip_squeeze_m: float = 0.004  # the expert closes the fingers this far below the handle's thickness (~6 N)

    def __post_init__(self) -> None:
        positive = ("duration_s", "line_length", "ink_half_width", "eraser_height", "felt_thickness",
                    "erase_force_n", "contact_force_n", "contact_loss_s", "release_s", "force_filter_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise DeployError(f"WipeConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("length_jitter", "position_jitter", "angle_jitter", "face_tolerance", "press_m"):
            if not getattr(self, name) >= 0:
                raise DeployError(f"WipeConfig.{name}: expected >= 0, got {getattr(self, name)}")
        if self.segments < 2 or self.check_every < 1:
            raise DeployError(f"WipeConfig: expected segments >= 2 and check_every >= 1, got {self.segments} and "
                              f"{self.check_every}")
        if not 0 < self.full_fraction <= 1:
            raise DeployError(f"WipeConfig.full_fraction: expected in (0, 1], got {self.full_fraction}")
        if not self.felt_thickness < self.eraser_height:
            raise DeployError("WipeConfig: the felt must be thinner than the eraser is tall")
        reach = (self.line_length + self.length_jitter) / 2 + self.position_jitter + self.eraser_half[1]
        if reach > min(self.board_half[:2]):
            raise DeployError(f"WipeConfig: the line (up to {reach:.3f} m from the board's centre) must fit on the "
                              f"board (half size {self.board_half[:2]})")


class WipeTask(Task):
    """Erase a ~25 cm line from a whiteboard with an eraser held in the gripper (the paper's board wiping)."""

    name = "wipe"

    BOARD = "wipe_board"
    FELT = "wipe_eraser_felt"
    HANDLE = "wipe_eraser_handle"
    FELT_RIB = "wipe_eraser_rib{}"
    INK = "wipe_ink_{:03d}"

    def __init__(self, seed: int, config: WipeConfig | None = None) -> None:
        super().__init__(seed)
        self.config = WipeConfig() if config is None else config
        c = self.config
        self.duration_s = c.duration_s
        rng = np.random.default_rng(self.seed)
        length = c.line_length + rng.uniform(-c.length_jitter, c.length_jitter)
        center = np.array(c.board_center) + rng.uniform(-c.position_jitter, c.position_jitter, 2)
        angle = math.pi / 2 + rng.uniform(-c.angle_jitter, c.angle_jitter)  # nominal: along y, across the robot
        direction = np.array([math.cos(angle), math.sin(angle)])
        self.length = float(length)
        self.angle = float(angle)
        self._center_xy = center
        self._dir_xy = direction
        self._erased = np.zeros(c.segments, dtype=bool)
        self._covered = np.zeros((c.segments, 9), dtype=bool)  # which of each segment's ink_samples were wiped
        self._erase_t = np.full(c.segments, np.nan)
        self._buf = np.zeros(6)
        self._reset_score(0.0)

    # -- layout ---------------------------------------------------------------------------------------------
    def board_top(self, table_z: float) -> float:
        return table_z + 2 * self.config.board_half[2]

    def line_ends(self, table_z: float) -> tuple[FloatArray, FloatArray]:
        """The line's start and end (3,) on the board's surface."""
        z = self.board_top(table_z)
        half = self.length / 2 * self._dir_xy
        return np.append(self._center_xy - half, z), np.append(self._center_xy + half, z)

    def ink_centers(self, table_z: float) -> FloatArray:
        """(segments, 3) the centres of the line's pieces, on the board's surface."""
        a, b = self.line_ends(table_z)
        u = (np.arange(self.config.segments) + 0.5) / self.config.segments
        return a[None] + u[:, None] * (b - a)[None]

    def ink_samples(self, table_z: float) -> FloatArray:
        """(segments, 9, 3) the points that must all lie under the pressing felt for a segment to count as
        erased: its two ends and its centre along the line, each on the stroke's centre line and both edges.
        Neighbouring segments share their end points, so a segment is never erased by a felt that only clipped
        its middle, and the line's two ends must be reached."""
        c = self.config
        a, b = self.line_ends(table_z)
        u = (np.arange(c.segments)[:, None] + np.array([0.0, 0.5, 1.0])[None]) / c.segments  # (segments, 3)
        along = a[None, None] + u[..., None] * (b - a)[None, None]  # (segments, 3, 3)
        normal = np.array([-self._dir_xy[1], self._dir_xy[0], 0.0]) * c.ink_half_width
        across = np.array([-1.0, 0.0, 1.0])[:, None] * normal[None]  # (3, 3)
        points: FloatArray = (along[:, :, None, :] + across[None, None]).reshape(c.segments, 9, 3)
        return points

    def fixtures(self) -> list[Fixture]:
        return [self._add_board, self._add_eraser]

    def _add_board(self, spec: mujoco.MjSpec, handles: SceneHandles) -> None:
        del spec
        c = self.config
        z0 = handles.table_top_z
        handles.world.add_geom(name=self.BOARD, type=_GEOM.mjGEOM_BOX, size=[*c.board_half],
                               pos=[*c.board_center, z0 + c.board_half[2]], rgba=[0.96, 0.96, 0.94, 1.0],
                               friction=[0.3, 0.005, 0.0001], solimp=[*SLIDING_SOLIMP])
        seg = self.length / c.segments
        rot = _yaw(self.angle)  # box x along the line
        for i, p in enumerate(self.ink_centers(z0)):
            # Visual only; it pokes 0.4 mm out of the board so the cameras see it above the white surface.
            handles.world.add_geom(name=self.INK.format(i), type=_GEOM.mjGEOM_BOX,
                                   size=[seg / 2 + 2e-4, c.ink_half_width, 3e-4], pos=[p[0], p[1], p[2] + 1e-4],
                                   quat=_quat(rot), rgba=[0.08, 0.12, 0.55, 1.0], contype=0, conaffinity=0,
                                   mass=0.0, density=0.0)

    def _add_eraser(self, spec: mujoco.MjSpec, handles: SceneHandles) -> None:
        del spec
        c = self.config
        hx, hy = c.eraser_half
        felt_half = c.felt_thickness / 2
        # In the tool mount's (= TCP's) frame: z along the fingers (down at home), y across the fingers. The
        # handle reaches 2 cm up between the finger pads (the gripper closes on its 2·hy thickness).
        top = -0.02
        handle_half = (c.eraser_height - c.felt_thickness - top) / 2
        handles.tool_mount.add_geom(name=self.HANDLE, type=_GEOM.mjGEOM_BOX, size=[hx, hy, handle_half],
                                    pos=[0, 0, top + handle_half], rgba=[0.55, 0.38, 0.2, 1.0], mass=0.05)
        handles.tool_mount.add_geom(name=self.FELT, type=_GEOM.mjGEOM_BOX, size=[hx, hy, felt_half],
                                    pos=[0, 0, c.eraser_height - felt_half], rgba=[0.2, 0.2, 0.22, 1.0],
                                    mass=0.01, contype=0, conaffinity=0)
        # The felt collides through three capsules along x filling its footprint (hidden, geom group 3): a
        # capsule on the board's box gives steady line contacts, where box-on-box faces chatter between corner
        # contacts when they are almost parallel.
        r = c.felt_thickness / 2
        along_x = _quat(axis_angle_matrix(np.array([0.0, 1.0, 0.0]), math.pi / 2))
        for i, y in enumerate((-(hy - r), 0.0, hy - r)):
            handles.tool_mount.add_geom(name=self.FELT_RIB.format(i), type=_GEOM.mjGEOM_CAPSULE, size=[r, hx - r, 0],
                                        pos=[0, y, c.eraser_height - r], quat=along_x, group=3,
                                        rgba=[0.2, 0.2, 0.22, 1.0], mass=0.0, density=0.0,
                                        friction=[c.felt_friction, 0.005, 0.0001],
                                        solimp=[*SLIDING_SOLIMP])

    # -- runtime --------------------------------------------------------------------------------------------
    def bind(self, scene: Scene) -> None:
        c = self.config
        self._scene = scene
        self._board = _geom_id(scene, self.BOARD)
        self._ribs = _geom_mask(scene, [_geom_id(scene, self.FELT_RIB.format(i)) for i in range(3)])
        self._ink_ids = np.array([_geom_id(scene, self.INK.format(i)) for i in range(c.segments)])
        self._ink_rgba = scene.model.geom_rgba[self._ink_ids].copy()
        self._ink_rgba[:, 3] = 1.0
        scene.model.geom_rgba[self._ink_ids] = self._ink_rgba
        self._ink_pos = self.ink_samples(scene.config.table_height)
        self._covered[:] = False
        self._erased[:] = False
        self._erase_t[:] = np.nan
        self._reset_score(scene.time)

    def _reset_score(self, t0: float) -> None:
        self._t0 = t0
        self._now = t0
        self._tick = 0
        self._contact = _ContactLog(self.config.force_filter_s)
        self._complete_t: float | None = None  # when the erased fraction first reached full_fraction
        # Contact gaps count from the first contact until the line is complete (then the eraser may lift).

    def on_step(self, scene: Scene) -> None:
        self._tick += 1
        if self._tick % self.config.check_every:
            return
        c = self.config
        t = scene.time
        self._now = t
        raw = _pair_force(scene, self._ribs, self._board, self._buf)
        self._contact.update(t, raw, c.contact_force_n, c.check_every * float(scene.model.opt.timestep),
                             count_gaps=self._complete_t is None)
        if self._contact.force < c.erase_force_n or self._erased.all():
            return
        d = scene.data
        todo = np.flatnonzero(~self._erased)
        site = scene.tcp_site_id
        local = (self._ink_pos[todo] - d.site_xpos[site]) @ d.site_xmat[site].reshape(3, 3)  # the TCP's frame
        hx, hy = c.eraser_half
        under = ((np.abs(local[..., 0]) <= hx) & (np.abs(local[..., 1]) <= hy)
                 & (np.abs(local[..., 2] - c.eraser_height) <= c.face_tolerance))  # (todo, 9)
        if not under.any():
            return
        self._covered[todo] |= under
        hit = todo[self._covered[todo].all(axis=1)]
        if not hit.size:
            return
        self._erased[hit] = True
        self._erase_t[hit] = t
        scene.model.geom_rgba[self._ink_ids[hit], 3] = 0.0  # erased ink disappears from the cameras' view
        if self._complete_t is None and self.erased_fraction() >= c.full_fraction:
            self._complete_t = t
            logger.info("wipe: %.0f %% of the line erased at t = %.2f s", 100 * self.erased_fraction(), t - self._t0)

    def erased_fraction(self) -> float:
        return float(self._erased.mean())

    @property
    def erased(self) -> npt.NDArray[np.bool_]:
        return self._erased.copy()

    def max_contact_gap(self) -> float:
        """The longest time without board contact between the first contact and the line's completion (s),
        including a gap still open now on an incomplete line; 0 before the first contact."""
        gap = self._contact.max_gap_s
        if self._complete_t is None:
            gap = max(gap, self._contact.open_gap(self._now))
        return gap

    def contact_lost(self) -> bool:
        """Board contact was lost during the task: never made, or a gap longer than `contact_loss_s`."""
        return self._contact.first is None or self.max_contact_gap() > self.config.contact_loss_s

    def success(self) -> str:
        """The paper's precedence: a lost contact is a failure even when the line ends erased; then full when
        the complete line is erased; otherwise partial (contact kept, ink left)."""
        if self.contact_lost():
            return "failure"
        return "full" if self.erased_fraction() >= self.config.full_fraction else "partial"

    def metrics(self) -> dict[str, Any]:
        return {
            "task": self.name,
            "seed": self.seed,
            "success": self.success(),
            "score": round(self.erased_fraction(), 4),
            "erased_fraction": round(self.erased_fraction(), 4),
            "wiped_points_fraction": round(float(self._covered.mean()), 4),
            "contact_lost": self.contact_lost(),
            "segments": int(self._erased.size),
            "erased_segments": int(self._erased.sum()),
            "line_length_m": round(self.length, 4),
            "completed_s": None if self._complete_t is None else round(self._complete_t - self._t0, 3),
            "max_contact_gap_s": round(self.max_contact_gap(), 3),
            **self._contact.as_dict(self._t0),
        }

    def done(self) -> bool:
        if self._erased.all():
            return True
        return self._complete_t is not None and self._contact.open_gap(self._now) >= self.config.release_s

    def plan(self) -> WipePlan:
        """The expert's privileged knowledge of this layout."""
        scene = self._bound()
        home = _home_tcp(scene)
        a, b = self.line_ends(scene.config.table_height)
        c = self.config
        return WipePlan(line_start=a, line_end=b, rotation=task_rotation(home, b - a),
                        contact_z=self.board_top(scene.config.table_height) + c.eraser_height,
                        width_m=max(2 * c.eraser_half[1] - c.grip_squeeze_m, 0.0), press_m=c.press_m,
                        overshoot_m=c.eraser_half[1] + 0.01)

    def expert(self) -> ScriptedExpert:
        return wipe_expert(self.plan())


# ------------------------------------------------------------------------------------------------------ push
@dataclass(frozen=True)
class PushConfig:
    """The block, the goal's randomization, the paddle and the scoring rules (m, s, N, rad, kg)."""

    duration_s: float = 20.0
    block_half: float = 0.025  # a 5 cm cube
    block_mass: float = 0.15
    block_friction: float = 0.5
    block_start: tuple[float, float] = (0.48, -0.10)  # nominal xy; pushed sideways, across the robot (+y)
    goal: tuple[float, float] = (0.50, 0.10)
    start_jitter: float = 0.02  # ± uniform on x and y
    goal_jitter: float = 0.03
    yaw_jitter: float = math.radians(15.0)
    goal_radius_m: float = 0.025  # full success: the block's centre ends this close to the goal's
    partial_fraction: float = 0.5  # partial: the block ends at most this fraction of its initial distance away
    paddle_half: tuple[float, float, float] = (0.04, 0.006, 0.03)  # across the push, along it, height
    paddle_depth: float = 0.065  # TCP → the paddle's lower edge; clears the block's top with the fingertips
    push_clearance: float = 0.008  # the paddle's lower edge above the table while pushing
    contact_force_n: float = 0.2
    force_filter_s: float = 0.02
    tipped_rad: float = math.radians(30.0)  # the block's up axis further than this from vertical = tipped over
    settle_speed: float = 0.01  # m/s: done when the block rests in the goal ...
    release_s: float = 0.3  # ... and the paddle has left it this long
    check_every: int = 10
    grip_squeeze_m: float = 0.004  # the expert closes the fingers this far below the paddle's thickness

    def __post_init__(self) -> None:
        for name in ("duration_s", "block_half", "block_mass", "goal_radius_m", "paddle_depth", "contact_force_n",
                     "settle_speed", "release_s", "tipped_rad", "force_filter_s"):
            if not getattr(self, name) > 0:
                raise DeployError(f"PushConfig.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("block_friction", "start_jitter", "goal_jitter", "yaw_jitter", "push_clearance"):
            if not getattr(self, name) >= 0:
                raise DeployError(f"PushConfig.{name}: expected >= 0, got {getattr(self, name)}")
        if not 0 < self.partial_fraction < 1 or self.check_every < 1:
            raise DeployError(f"PushConfig: expected 0 < partial_fraction < 1 and check_every >= 1, got "
                              f"{self.partial_fraction} and {self.check_every}")
        if not 2 * self.paddle_half[2] < self.paddle_depth:
            raise DeployError("PushConfig: the paddle must hang below the TCP (paddle_depth > its height)")


class PushTask(Task):
    """Push a block into a goal disc with a paddle held in the gripper."""

    name = "push"

    BLOCK = "push_block"
    GOAL = "push_goal"
    PADDLE = "push_paddle"

    def __init__(self, seed: int, config: PushConfig | None = None) -> None:
        super().__init__(seed)
        self.config = PushConfig() if config is None else config
        c = self.config
        self.duration_s = c.duration_s
        rng = np.random.default_rng(self.seed)
        self.block_xy = np.array(c.block_start) + rng.uniform(-c.start_jitter, c.start_jitter, 2)
        self.goal_xy = np.array(c.goal) + rng.uniform(-c.goal_jitter, c.goal_jitter, 2)
        self.block_yaw = float(rng.uniform(-c.yaw_jitter, c.yaw_jitter))
        self._buf = np.zeros(6)
        self._reset_score(0.0)

    def fixtures(self) -> list[Fixture]:
        return [self._add_block, self._add_paddle]

    def _add_block(self, spec: mujoco.MjSpec, handles: SceneHandles) -> None:
        del spec
        c = self.config
        z0 = handles.table_top_z
        handles.world.add_geom(name=self.GOAL, type=_GEOM.mjGEOM_CYLINDER,
                               size=[c.goal_radius_m + c.block_half, 2e-4, 0], pos=[*self.goal_xy, z0 + 1e-4],
                               rgba=[0.2, 0.7, 0.3, 0.6], contype=0, conaffinity=0, mass=0.0, density=0.0)
        body = handles.world.add_body(name=self.BLOCK, pos=[*self.block_xy, z0 + c.block_half + 1e-4],
                                      quat=_quat(_yaw(self.block_yaw)))
        body.add_freejoint(name=self.BLOCK)
        h = c.block_half
        body.add_geom(name=self.BLOCK, type=_GEOM.mjGEOM_BOX, size=[h, h, h], rgba=[0.8, 0.3, 0.15, 1.0],
                      mass=c.block_mass, friction=[c.block_friction, 0.005, 0.0001], priority=1,
                      solimp=[*SLIDING_SOLIMP])

    def _add_paddle(self, spec: mujoco.MjSpec, handles: SceneHandles) -> None:
        del spec
        c = self.config
        hx, hy, hz = c.paddle_half
        # In the TCP's frame: the paddle's faces look along y (the fingers close on its thickness).
        handles.tool_mount.add_geom(name=self.PADDLE, type=_GEOM.mjGEOM_BOX, size=[hx, hy, hz],
                                    pos=[0, 0, c.paddle_depth - hz], rgba=[0.25, 0.45, 0.75, 1.0], mass=0.04,
                                    friction=[0.6, 0.005, 0.0001])

    def bind(self, scene: Scene) -> None:
        self._scene = scene
        self._block_geom = _geom_id(scene, self.BLOCK)
        self._paddle = _geom_mask(scene, [_geom_id(scene, self.PADDLE)])
        joint = int(mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_JOINT, self.BLOCK))
        if joint < 0:
            raise DeployError(f"task push: the scene has no joint {self.BLOCK!r}: built with this task's fixtures()?")
        self._qadr = int(scene.model.jnt_qposadr[joint])
        self._vadr = int(scene.model.jnt_dofadr[joint])
        self._reset_score(scene.time)
        self._update_block(scene)
        self._d0 = self._dist

    def _reset_score(self, t0: float) -> None:
        self._t0 = t0
        self._now = t0
        self._tick = 0
        self._contact = _ContactLog(self.config.force_filter_s)
        self._pos = np.array([*self.block_xy, self.config.block_half])
        self._dist = float(np.linalg.norm(self.goal_xy - self.block_xy))
        self._d0 = self._dist
        self._speed = 0.0
        self._tilt = 0.0
        self._max_tilt = 0.0  # over the episode: a block that tipped and fell back is still a failure
        self._min_z = float(self._pos[2])
        self._min_dist = self._dist

    def _update_block(self, scene: Scene) -> None:
        q = scene.data.qpos[self._qadr: self._qadr + 7]
        self._pos = q[:3].copy()
        self._dist = float(np.linalg.norm(q[:2] - self.goal_xy))
        self._min_dist = min(self._min_dist, self._dist)
        w, x, y, _ = (float(v) for v in q[3:7])
        up_z = 1.0 - 2.0 * (x * x + y * y)  # the block's z axis, z component
        self._tilt = math.acos(max(-1.0, min(1.0, up_z)))
        self._max_tilt = max(self._max_tilt, self._tilt)
        self._min_z = min(self._min_z, float(self._pos[2]))
        self._speed = float(np.linalg.norm(scene.data.qvel[self._vadr: self._vadr + 3]))
        del w

    def on_step(self, scene: Scene) -> None:
        self._tick += 1
        if self._tick % self.config.check_every:
            return
        self._now = scene.time
        force = _pair_force(scene, self._paddle, self._block_geom, self._buf)
        self._contact.update(self._now, force, self.config.contact_force_n,
                             self.config.check_every * float(scene.model.opt.timestep), count_gaps=True)
        self._update_block(scene)

    def tipped(self) -> bool:
        """The block tipped over (> `tipped_rad`) or fell off the table at any time during the episode."""
        c = self.config
        return self._max_tilt > c.tipped_rad or self._min_z < self._table_z() - c.block_half

    def success(self) -> str:
        """Failure first (tipped over or off the table at any time, whatever the end state), then full (the
        centre ends in the goal), partial (at least `partial_fraction` of the way), else failure. Losing the
        paddle's contact is not a failure here: re-approaching a block is a legitimate push."""
        c = self.config
        if self.tipped():
            return "failure"
        if self._dist <= c.goal_radius_m:
            return "full"
        return "partial" if self._dist <= c.partial_fraction * self._d0 else "failure"

    def _table_z(self) -> float:
        return 0.0 if self._scene is None else self._scene.config.table_height

    def metrics(self) -> dict[str, Any]:
        score = 1.0 if self.success() == "full" else max(0.0, 1.0 - self._dist / max(self._d0, 1e-9))
        return {
            "task": self.name,
            "seed": self.seed,
            "success": self.success(),
            "score": round(score, 4),
            "distance_m": round(self._dist, 4),
            "initial_distance_m": round(self._d0, 4),
            "min_distance_m": round(self._min_dist, 4),
            "tilt_rad": round(self._tilt, 4),
            "max_tilt_rad": round(self._max_tilt, 4),
            "tipped": self.tipped(),
            **self._contact.as_dict(self._t0),
        }

    def done(self) -> bool:
        c = self.config
        return (self._dist <= c.goal_radius_m and self._speed < c.settle_speed and self._contact.first is not None
                and self._contact.open_gap(self._now) >= c.release_s)

    def plan(self) -> PushPlan:
        """The expert's privileged knowledge of this layout."""
        scene = self._bound()
        c = self.config
        home = _home_tcp(scene)
        rot = task_rotation(home, np.append(self.goal_xy - self.block_xy, 0.0))
        return PushPlan(block_xy=self.block_xy.copy(), goal_xy=self.goal_xy.copy(),
                        contact_offset_m=c.block_half + c.paddle_half[1], rotation=rot,
                        push_z=scene.config.table_height + c.push_clearance + c.paddle_depth,
                        width_m=max(2 * c.paddle_half[1] - c.grip_squeeze_m, 0.0))

    def block_position(self) -> FloatArray:
        """The block's centre now (read by the closed-loop expert from its own thread: a copy)."""
        scene = self._bound()
        return np.array(scene.data.qpos[self._qadr: self._qadr + 2], dtype=np.float64)

    def expert(self) -> ScriptedExpert | PushExpert:
        return push_expert(self.plan(), self.block_position)


TASKS: dict[str, type[Task]] = {WipeTask.name: WipeTask, PushTask.name: PushTask}


def make_task(name: str, seed: int = 0) -> Task:
    """The task called `name` with its layout drawn from `seed`; DeployError lists the known names."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise DeployError(f"unknown task {name!r}: expected one of {', '.join(sorted(TASKS))}") from None
    return cls(seed)
