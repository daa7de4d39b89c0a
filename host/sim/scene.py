"""The MuJoCo twin of the deployment cell: an FR3 on a table carrying the PolyUMI end effector (docs/sim.md).

The FR3 comes from franky-sim's copy of MuJoCo Menagerie (`assets.fr3_xml`), edited through `mujoco.MjSpec`:
the Panda hand, its tendon, equality, actuators and keyframe are removed; the PolyUMI end effector is built from
primitive geoms on the flange (software EGL renders here, so no meshes on the part the cameras see most); the
position servos become seven torque motors with the FR3's torque limits, because the robot is torque-controlled
at 1 kHz (`polyumi.host.sim.robot.SimArm`). The scene applies NO gravity compensation itself: the controller adds
it, as the FR3's firmware does.

Frames (all in the robot's base frame = MuJoCo's world frame, metres): the FR3 base sits on the table top at
z = `SceneConfig.table_height` (0 by default), x points forward into the workspace. The end-effector frame is the
flange frame turned by -45° about its z (like the Panda hand): z along the fingers (approach), y the fingers'
motion direction (the tactile finger on +y), x forward (away from the wrist camera). The `tcp` site shares that
orientation and sits between the fingertips, `TCP_OFFSET` from the flange. At `HOME_Q` the TCP points straight
down about 0.45 m above the table, x along the base's x.

Geom groups: the robot's own cameras draw groups 0, 1 and `ARM_HULL_GROUP` (the arm's collision hulls), not
Menagerie's detailed visual meshes (group 2, ~100x the triangles; external views still show them) nor group 3
(hidden helper geoms).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import mujoco
import numpy as np

from polyumi.host.errors import SimError
from polyumi.host.sim.assets import fr3_assets, fr3_xml
from polyumi.learning.geometry import make_pose, quat_from_matrix

__all__ = [
    "ARM_HULL_GROUP",
    "ARM_JOINTS",
    "CAMERA_GEOM_GROUPS",
    "FINGER_JOINTS",
    "HOME_Q",
    "MAX_WIDTH",
    "SLIDING_SOLIMP",
    "TCP_OFFSET",
    "TORQUE_LIMITS",
    "ContactArrays",
    "ContactSample",
    "Fixture",
    "Scene",
    "SceneConfig",
    "SceneHandles",
    "build_scene",
    "route_mujoco_warnings",
    "warning_names",
]

logger = logging.getLogger(__name__)


def _log_mujoco_warning(text: str) -> None:
    logger.warning("MuJoCo: %s", text.strip())


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to logging instead of its default handler, which prints them and appends them to
    ./MUJOCO_LOG.TXT in the working directory. Installed once on import; a handler someone else installed is
    kept. (data.warning still counts them: build_scene and SimArm raise SimError on those.)"""
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_log_mujoco_warning)


route_mujoco_warnings()

ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # Nm, the FR3 datasheet
# The FR3 "ready" posture: TCP straight down, ~0.45 m above the table, the elbow up and away from the limits.
HOME_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
# Geom groups: 0 (default) everything else, 2 the arm's detailed visual meshes (external views), 3 hidden helper
# geoms, ARM_HULL_GROUP the arm's collision hulls, which the robot's cameras show instead of group 2.
ARM_HULL_GROUP = 5
CAMERA_GEOM_GROUPS = (0, 1, ARM_HULL_GROUP)
MAX_WIDTH = 0.09  # m, total finger opening (each finger slides 0 .. MAX_WIDTH / 2)
FINGER_JOINTS = ("polyumi_finger_tactile", "polyumi_finger_plain")
# solimp for surfaces a tool slides on under load (give it to BOTH geoms of the pair, or to the one with the
# higher priority; equal priorities average the two). MuJoCo's default dmin 0.9 makes the contact stiff from
# the first micrometre, and its convex friction model pushes a sliding contact apart (the damping term acts on
# mu * slip speed: ~mm of lift at 0.07 m/s, mu 0.35), so a pressed tool hops off and back every 3-6 ms (48 % of
# the 1 ms steps without force, std/mean 0.97 at a 13 N press). dmin 0 lets the impedance grow with the
# penetration like a compliant felt (0.26 mm at 16 N): steady contact, std/mean 0.02 (docs/sim.md).
SLIDING_SOLIMP = (0.0, 0.95, 0.001, 0.5, 2.0)

# End-effector geometry (m, in the end-effector frame described in the module docstring).
FLANGE_Z = 0.107  # link7 frame -> flange, as in Menagerie's Panda hand
PALM_BOTTOM = 0.05  # the fingers hang from here
FINGER_LENGTH = 0.09
TCP_OFFSET = PALM_BOTTOM + FINGER_LENGTH - 0.01  # flange -> TCP: 1 cm above the fingertips, mid-pad
PAD_HALF = (0.015, 0.0025, 0.025)  # tactile pad half sizes (x, y thickness, z along the finger)
PAD_CENTER_Z = PALM_BOTTOM + FINGER_LENGTH - PAD_HALF[2]
TACTILE_CAM_DEPTH = 0.025  # the tactile camera sits this far behind the pad's contact face
WRIST_CAM_POS = (-0.072, 0.0, 0.052)  # the GoPro's lens: behind (-x) and above the fingers
WRIST_CAM_TILT = math.radians(8.0)  # toward the fingers
WRIST_CAM_FOVY = 85.0  # degrees; the GoPro's wide lens (a pinhole here)

TOOL_LOAD_SHARE = 0.5  # of a held tool's contact force, felt by the tactile finger (the other finger: the rest)
GRIPPER_KP = 1500.0  # N/m on the width; with FORCE_RANGE a firm but bounded grasp
GRIPPER_FORCE = 40.0  # N, the finger servo's force limit

EE_ROOT = "polyumi_ee"
TOOL_MOUNT = "polyumi_tool_mount"
TACTILE_FINGER = "polyumi_finger_tactile"
PLAIN_FINGER = "polyumi_finger_plain"
TACTILE_PAD = "polyumi_tactile_pad"
PLAIN_PAD = "polyumi_finger_pad"
TCP_SITE = "tcp"
WRIST_CAM = "wrist_cam"
TACTILE_CAM = "tactile_cam"
TABLE_GEOM = "table"
GRIPPER_ACTUATOR = "polyumi_gripper"

_GEOM = mujoco.mjtGeom


@dataclass(frozen=True)
class SceneConfig:
    """What a scene is built with. Sizes are (width, height) in pixels."""

    timestep: float = 0.001  # s: the 1 kHz control rate of the FR3
    wrist_size: tuple[int, int] = (320, 240)
    tactile_size: tuple[int, int] = (288, 162)  # 16:9 like the tactile camera's 1152×648
    home_q: tuple[float, ...] = HOME_Q
    home_width: float = MAX_WIDTH  # the fingers open at reset
    table_height: float = 0.0  # z of the table top in the base frame; the FR3 base stands on it

    def __post_init__(self) -> None:
        if not 1e-4 <= self.timestep <= 0.005:
            raise ValueError(f"timestep must be in [1e-4, 5e-3] s for 1 kHz torque control, got {self.timestep}")
        for name, size in (("wrist_size", self.wrist_size), ("tactile_size", self.tactile_size)):
            if len(size) != 2 or not all(isinstance(v, int) and 16 <= v <= 4096 for v in size):
                raise ValueError(f"{name} must be (width, height) ints in [16, 4096], got {size}")
        if len(self.home_q) != 7 or not all(math.isfinite(v) for v in self.home_q):
            raise ValueError(f"home_q must be 7 finite joint angles (rad), got {self.home_q}")
        if not 0.0 <= self.home_width <= MAX_WIDTH:
            raise ValueError(f"home_width must be in [0, {MAX_WIDTH}] m, got {self.home_width}")
        if not -0.5 <= self.table_height <= 0.0:
            raise ValueError(f"table_height must be in [-0.5, 0] m (the base stands on or above it), "
                             f"got {self.table_height}")


@dataclass(frozen=True)
class SceneHandles:
    """The spec elements a fixture may build on, before the scene is compiled."""

    spec: mujoco.MjSpec
    world: mujoco.MjsBody  # add task objects here (a freejoint body for anything that moves)
    ee: mujoco.MjsBody  # the end effector's root body (on the flange)
    tool_mount: mujoco.MjsBody  # between the fingers at the TCP, same frame as the tcp site; tools go here
    table_top_z: float
    config: SceneConfig


# A task's contribution to the scene: adds bodies to the world and may put a tool on `tool_mount`. Geoms added
# directly to tool_mount belong to the end effector (ee_contacts, contact audio); the finger pads touch them (a
# tool between the fingers is gripped: close the gripper to its thickness) and feel their load (tactile_contacts).
Fixture = Callable[[mujoco.MjSpec, SceneHandles], None]


@dataclass(frozen=True)
class ContactSample:
    """One contact between an end-effector geom and anything else, in the base frame."""

    ee_geom: int
    other_geom: int
    position: np.ndarray  # (3,) m
    normal: np.ndarray  # (3,) unit: the direction the other body pushes the end effector
    normal_force: float  # N, >= 0
    tangential_force: float  # N, friction magnitude
    slip_speed: float  # m/s, tangential speed of the end effector relative to the other body at the contact
    force: np.ndarray  # (3,) N, the total contact force on the end effector


class ContactArrays(NamedTuple):
    """The fields of ContactSample stacked over contacts: (k,) or (k, 3) arrays."""

    ee_geom: np.ndarray
    other_geom: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    normal_force: np.ndarray
    tangential_force: np.ndarray
    slip_speed: np.ndarray
    force: np.ndarray


_NO_CONTACTS = ContactArrays(*(np.zeros((0, 3) if i in (2, 3, 7) else 0, dtype=int if i < 2 else float)
                               for i in range(8)))
for _array in _NO_CONTACTS:
    _array.flags.writeable = False


@dataclass
class Scene:
    """A compiled scene: model, data and the ids the robot, sensors and tasks need."""

    model: mujoco.MjModel
    data: mujoco.MjData
    config: SceneConfig
    arm_joint_ids: np.ndarray  # (7,)
    arm_qpos_adr: np.ndarray  # (7,)
    arm_dof_adr: np.ndarray  # (7,)
    arm_actuator_ids: np.ndarray  # (7,)
    gripper_actuator_id: int
    finger_qpos_adr: np.ndarray  # (2,) tactile, plain
    finger_dof_adr: np.ndarray  # (2,)
    tcp_site_id: int
    wrist_camera_id: int
    tactile_camera_id: int
    tactile_pad_geom_id: int
    table_geom_id: int
    ee_body_ids: np.ndarray  # every body of the end effector, the tool included
    ee_geom_ids: np.ndarray
    joint_lower: np.ndarray  # (7,) rad
    joint_upper: np.ndarray  # (7,)
    torque_limits: np.ndarray  # (7,) Nm
    tool_geom_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # geoms on tool_mount
    _is_ee_geom: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=bool))
    _is_tool_geom: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=bool))
    _contact_key: tuple[float, int, float, float] | None = field(repr=False, default=None)
    _contact_cache: ContactArrays | None = field(repr=False, default=None)

    def __post_init__(self) -> None:
        self._is_ee_geom = np.zeros(self.model.ngeom, dtype=bool)
        self._is_ee_geom[self.ee_geom_ids] = True
        self._is_tool_geom = np.zeros(self.model.ngeom, dtype=bool)
        self._is_tool_geom[self.tool_geom_ids] = True

    @property
    def time(self) -> float:
        """The simulation clock (s): the robot clock of the twin."""
        return float(self.data.time)

    def reset(self, q: np.ndarray | Sequence[float] | None = None, width: float | None = None) -> None:
        """Back to the model's initial state with the arm at `q` (HOME_Q) and the fingers at `width` (open)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._contact_key = None
        q_arr = np.asarray(self.config.home_q if q is None else q, dtype=float)
        if q_arr.shape != (7,):
            raise ValueError(f"q must have shape (7,), got {q_arr.shape}")
        w = self.config.home_width if width is None else float(np.clip(width, 0.0, MAX_WIDTH))
        d.qpos[self.arm_qpos_adr] = q_arr
        d.qpos[self.finger_qpos_adr] = w / 2
        d.ctrl[self.gripper_actuator_id] = w
        mujoco.mj_forward(m, d)

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) TCP pose in the base frame (current as of the last mj_forward / mj_step1)."""
        return make_pose(self.data.site_xmat[self.tcp_site_id].reshape(3, 3), self.data.site_xpos[self.tcp_site_id])

    def finger_width(self) -> float:
        """The opening between the finger pads (m)."""
        return float(self.data.qpos[self.finger_qpos_adr].sum())

    def ee_contacts(self) -> list[ContactSample]:
        """Active contacts of end-effector geoms (fingers, pad, palm, camera, tool) with anything else.

        Forces are those of the last constraint solve (after mj_step / mj_step2 / mj_forward); positions and
        velocities are the state they were solved at."""
        batch = self.ee_contact_arrays()
        ee, other, pos, normal, fn, ft, slip, force = batch
        return [ContactSample(ee_geom=int(ee[k]), other_geom=int(other[k]), position=pos[k], normal=normal[k],
                              normal_force=float(fn[k]), tangential_force=float(ft[k]), slip_speed=float(slip[k]),
                              force=force[k]) for k in range(len(ee))]

    def contact_wrench(self) -> np.ndarray:
        """(6,) [force N, torque Nm] the environment exerts on the end effector, at the TCP, base frame."""
        batch = self.ee_contact_arrays()
        if batch.ee_geom.size == 0:
            return np.zeros(6)
        pos, force = batch.position, batch.force
        arm = pos - self.data.site_xpos[self.tcp_site_id]
        return np.concatenate([force.sum(axis=0), _cross(arm, force).sum(axis=0)])

    def ee_contact_arrays(self) -> ContactArrays:
        """`ee_contacts` as arrays (one row per contact). Several 1 kHz hooks ask for it every step (audio, the
        task, the arm's state), so it is computed once per constraint solve: the cache key changes with the time,
        the contact count, the solver's forces and the contacts' distances."""
        d = self.data
        if d.ncon == 0:
            return _NO_CONTACTS
        key = (float(d.time), int(d.ncon), float(d.efc_force.sum()), float(d.contact.dist.sum()))
        if key != self._contact_key or self._contact_cache is None:
            self._contact_key, self._contact_cache = key, self._solve_contacts()
        return self._contact_cache

    def _solve_contacts(self) -> ContactArrays:
        d = self.data
        on_ee = self._is_ee_geom[d.contact.geom]
        # Contacts with the outside world only: the held tool against the pads is internal to the end effector.
        hits = np.flatnonzero((on_ee[:, 0] != on_ee[:, 1]) & (d.contact.efc_address >= 0))
        if hits.size == 0:
            return _NO_CONTACTS
        return _read_contacts(self.model, d, hits, on_ee[hits, 1])

    def tactile_contacts(self) -> ContactArrays:
        """Everything pressing on the tactile pad, as arrays (`ee_geom` is the pad): its contacts with the world,
        and its grip on a held tool. A tool on `tool_mount` is welded to the hand, so its load from the world
        would bypass the fingers; in the real gripper it passes through them: each grip contact gets its share
        (TOOL_LOAD_SHARE, the other finger carries the rest) of the tool's contact force added to the force of
        the grip itself. The tactile renderer shows both (pressure as the dent, shear as its shift)."""
        pad = self.tactile_pad_geom_id
        world = self.ee_contact_arrays()
        direct = world.ee_geom == pad
        d = self.data
        grip = _NO_CONTACTS
        if d.ncon:
            geoms = d.contact.geom
            is_pad = geoms == pad
            is_tool = self._is_tool_geom[geoms]
            rows = np.flatnonzero(((is_pad[:, 0] & is_tool[:, 1]) | (is_pad[:, 1] & is_tool[:, 0]))
                                  & (d.contact.efc_address >= 0))
            if rows.size:
                grip = _read_contacts(self.model, d, rows, is_pad[rows, 1])
        if grip.ee_geom.size:
            tool_load = world.force[self._is_tool_geom[world.ee_geom]].sum(axis=0) * TOOL_LOAD_SHARE
            force = grip.force + tool_load / grip.ee_geom.size
            pressure = np.einsum("ki,ki->k", force, grip.normal)
            shear = force - grip.normal * pressure[:, None]
            grip = grip._replace(force=force, normal_force=np.maximum(pressure, 0.0),
                                 tangential_force=np.sqrt(np.einsum("ki,ki->k", shear, shear)))
        if not direct.any():
            return grip
        on_pad = ContactArrays(*(field[direct] for field in world))
        return on_pad if not grip.ee_geom.size else ContactArrays(
            *(np.concatenate([a, b]) for a, b in zip(on_pad, grip, strict=True)))


def _read_contacts(model: mujoco.MjModel, data: mujoco.MjData, rows: np.ndarray,
                   subject_is_2: np.ndarray) -> ContactArrays:
    """ContactArrays for contact `rows` as felt by one side of each (geom2 where `subject_is_2`, else geom1)."""
    local = np.zeros((rows.size, 6))
    for row, i in enumerate(rows):
        mujoco.mj_contactForce(model, data, int(i), local[row])
    frames = data.contact.frame[rows].reshape(-1, 3, 3)  # rows: normal (geom1 -> geom2), tangent 1, tangent 2
    sign = np.where(subject_is_2, 1.0, -1.0)[:, None]
    force = sign * np.einsum("kji,kj->ki", frames, local[:, :3])  # the force on geom2, turned onto the subject
    pos = data.contact.pos[rows]
    pair = data.contact.geom[rows]
    bodies = model.geom_bodyid[pair]  # (k, 2)
    cvel = data.cvel[bodies]  # (k, 2, 6) [ω, v] at the subtree com of each body's root, world axes
    offset = pos[:, None, :] - data.subtree_com[model.body_rootid[bodies]]
    point_vel = cvel[..., 3:] + _cross(cvel[..., :3], offset)
    rel = sign * (point_vel[:, 1] - point_vel[:, 0])  # the subject relative to the other body
    normal = frames[:, 0]
    slip = rel - normal * np.einsum("ki,ki->k", normal, rel)[:, None]
    subject = np.where(subject_is_2, pair[:, 1], pair[:, 0])
    other = np.where(subject_is_2, pair[:, 0], pair[:, 1])
    return ContactArrays(subject, other, pos, sign * normal, np.maximum(local[:, 0], 0.0),
                         np.hypot(local[:, 1], local[:, 2]), np.sqrt(np.einsum("ki,ki->k", slip, slip)), force)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross over the last axis without its per-call overhead (this runs at 1 kHz)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _quat(rotation: np.ndarray) -> list[float]:
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9) or np.linalg.det(rotation) < 0:
        raise ValueError(f"not a rotation:\n{rotation}")
    return [float(v) for v in quat_from_matrix(rotation)]


def _load_fr3(spec_timestep: float) -> mujoco.MjSpec:
    try:
        spec = mujoco.MjSpec.from_file(str(fr3_xml()))
    except ValueError as exc:
        raise SimError(f"cannot parse the FR3 model {fr3_xml()}: {exc}") from exc
    spec.meshdir = str(fr3_assets() / "meshes")
    spec.option.timestep = spec_timestep
    hand = spec.body("hand")
    if hand is None or spec.body("fr3_link7") is None:
        raise SimError(f"{fr3_xml()} has no fr3_link7/hand bodies: not the Menagerie FR3 this scene expects")
    spec.delete(hand)
    for element in [*spec.actuators, *spec.tendons, *spec.equalities, *spec.keys]:
        spec.delete(element)
    for mesh in list(spec.meshes):
        if mesh.name.startswith(("hand", "finger")):
            spec.delete(mesh)
    # The robot's own cameras draw the arm by its collision hulls (2.3 k faces instead of the visual meshes'
    # 235 k: 4-5x faster frames on software GL); external views keep the detailed meshes (group 2).
    for geom in spec.geoms:
        if geom.classname.name == "collision":
            geom.group = ARM_HULL_GROUP
            geom.rgba = [0.93, 0.93, 0.93, 1.0]
    return spec


def _box(body: mujoco.MjsBody, name: str, half: Sequence[float], pos: Sequence[float], rgba: Sequence[float],
         mass: float, **extra: object) -> mujoco.MjsGeom:
    geom = body.add_geom(name=name, type=_GEOM.mjGEOM_BOX, size=[*half], pos=[*pos], rgba=[*rgba], mass=mass)
    for key, value in extra.items():
        setattr(geom, key, value)
    return geom


def _add_end_effector(spec: mujoco.MjSpec) -> tuple[mujoco.MjsBody, mujoco.MjsBody]:
    """The PolyUMI end effector on the flange; returns (root, tool_mount)."""
    dark, grey, white = (0.15, 0.15, 0.17, 1.0), (0.45, 0.45, 0.48, 1.0), (0.92, 0.92, 0.9, 1.0)
    ee = spec.body("fr3_link7").add_body(name=EE_ROOT, pos=[0, 0, FLANGE_Z], quat=[0.9238795, 0, 0, -0.3826834])
    ee.childclass = "main"  # not Menagerie's "fr3" class (its joints carry FR3 friction and armature)
    ee.add_geom(name="polyumi_adapter", type=_GEOM.mjGEOM_CYLINDER, size=[0.035, 0.01, 0], pos=[0, 0, 0.01],
                rgba=[*dark], mass=0.08)
    _box(ee, "polyumi_palm", (0.03, 0.06, 0.015), (0, 0, PALM_BOTTOM - 0.015), white, 0.3)
    # The GoPro on its bracket, lens down (along the fingers), behind the fingers.
    _box(ee, "polyumi_gopro_bracket", (0.02, 0.012, 0.008), (-0.045, 0, 0.03), grey, 0.03)
    cam_x, _, cam_z = WRIST_CAM_POS
    _box(ee, "polyumi_gopro", (0.025, 0.0355, 0.0165), (cam_x, 0, cam_z - 0.018), dark, 0.15)
    ee.add_geom(name="polyumi_gopro_lens", type=_GEOM.mjGEOM_CYLINDER, size=[0.011, 0.002, 0],
                pos=[cam_x, 0, cam_z - 0.0015], rgba=[0.05, 0.05, 0.06, 1], mass=0.005, contype=0, conaffinity=0)
    # MuJoCo cameras look along their -z with +y up: -z = the fingers' direction tilted toward them, up = -x (away
    # from the fingers), so the fingertips show at the bottom of the image as in the handheld recordings.
    c, s = math.cos(WRIST_CAM_TILT), math.sin(WRIST_CAM_TILT)
    look = np.array([s, 0.0, c])
    up = np.array([-c, 0.0, s])
    cam_rot = np.column_stack([np.cross(up, -look), up, -look])
    ee.add_camera(name=WRIST_CAM, pos=[*WRIST_CAM_POS], quat=_quat(cam_rot), fovy=WRIST_CAM_FOVY)

    # Fingers: slide joints along +y (tactile) and -y (plain); the joint value is the pad face's distance from
    # the centre line, so width = q_tactile + q_plain.
    joint_kw = {"type": mujoco.mjtJoint.mjJNT_SLIDE, "range": [0, MAX_WIDTH / 2], "limited": True,
                "damping": 2.0, "armature": 0.01, "frictionloss": 0.0}
    tactile = ee.add_body(name=TACTILE_FINGER, pos=[0, 0, PALM_BOTTOM])
    tactile.add_joint(name=FINGER_JOINTS[0], axis=[0, 1, 0], **joint_kw)
    pad_z = PAD_CENTER_Z - PALM_BOTTOM
    depth = TACTILE_CAM_DEPTH + 2 * PAD_HALF[1]
    _box(tactile, "polyumi_tactile_stem", (0.012, 0.004, 0.02), (0, depth - 0.004, 0.02), grey, 0.02)
    _box(tactile, "polyumi_tactile_back", (PAD_HALF[0] + 0.002, 0.0025, PAD_HALF[2] + 0.002),
         (0, depth + 0.0025, pad_z), grey, 0.03)
    for side in (-1, 1):  # side walls of the camera housing (they frame the tactile image)
        _box(tactile, f"polyumi_tactile_wall{'lr'[side > 0]}", (0.0015, depth / 2 - 0.0025, PAD_HALF[2]),
             (side * (PAD_HALF[0] + 0.0005), depth / 2 + 0.0025, pad_z), grey, 0.005, contype=0, conaffinity=0)
    _box(tactile, TACTILE_PAD, PAD_HALF, (0, PAD_HALF[1], pad_z), (0.85, 0.9, 0.95, 0.35), 0.01,
         friction=[1.2, 0.005, 0.0001], solref=[0.01, 1.0])
    # Looks along -y at the pad (image right = +z: toward the fingertip; up = +x); fovy frames the pad's width.
    tact_rot = np.column_stack([[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    fovy = math.degrees(2 * math.atan((PAD_HALF[0] + 0.001) / TACTILE_CAM_DEPTH))
    tactile.add_camera(name=TACTILE_CAM, pos=[0, depth, pad_z], quat=_quat(tact_rot.astype(float)), fovy=fovy)

    plain = ee.add_body(name=PLAIN_FINGER, pos=[0, 0, PALM_BOTTOM])
    plain.add_joint(name=FINGER_JOINTS[1], axis=[0, -1, 0], **joint_kw)
    _box(plain, "polyumi_finger", (0.012, 0.006, FINGER_LENGTH / 2), (0, -0.006, FINGER_LENGTH / 2), white, 0.05)
    _box(plain, PLAIN_PAD, (0.014, 0.002, PAD_HALF[2]), (0, -0.002, pad_z), (0.1, 0.1, 0.1, 1.0), 0.005,
         friction=[1.2, 0.005, 0.0001])

    tool_mount = ee.add_body(name=TOOL_MOUNT, pos=[0, 0, TCP_OFFSET])
    ee.add_site(name=TCP_SITE, pos=[0, 0, TCP_OFFSET], size=[0.004, 0, 0], rgba=[1, 0.2, 0.2, 0.6], group=4)
    spec.add_exclude(bodyname1=TACTILE_FINGER, bodyname2=PLAIN_FINGER)

    width = spec.add_tendon(name="polyumi_width")
    for joint in FINGER_JOINTS:
        width.wrap_joint(joint, 1.0)
    spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=FINGER_JOINTS[0], name2=FINGER_JOINTS[1],
                      data=[0, 1] + [0] * 10, solref=[0.005, 1.0], solimp=[0.95, 0.99, 0.001, 0.5, 2])
    grip = spec.add_actuator(name=GRIPPER_ACTUATOR, trntype=mujoco.mjtTrn.mjTRN_TENDON, target="polyumi_width")
    grip.set_to_position(kp=GRIPPER_KP, dampratio=1.0)
    grip.ctrllimited = True
    grip.ctrlrange = [0, MAX_WIDTH]
    grip.forcelimited = True
    grip.forcerange = [-GRIPPER_FORCE, GRIPPER_FORCE]
    return ee, tool_mount


def _grip_tool(spec: mujoco.MjSpec, tool_mount: mujoco.MjsBody) -> None:
    """Let the finger pads touch the tool's collidable geoms. MuJoCo filters contacts between a body and its
    parent's weld (the fingers and the tool mount both hang from the hand), so explicit pairs are needed; the
    tool stays welded, the grip forces are internal to the hand."""
    for index, geom in enumerate(tool_mount.geoms):
        if geom.contype == 0 and geom.conaffinity == 0:
            continue
        if not geom.name:
            geom.name = f"polyumi_tool_geom{index}"
        for pad in (TACTILE_PAD, PLAIN_PAD):
            pair = spec.add_pair(geomname1=pad, geomname2=geom.name)
            pair.condim = 3
            pair.friction = [1.2, 1.2, 0.005, 0.0001, 0.0001]
            pair.solref = [0.01, 1.0]


def _add_world(spec: mujoco.MjSpec, table_z: float) -> None:
    spec.add_texture(name="table_grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=64, height=64,
                     rgb1=[0.62, 0.52, 0.40], rgb2=[0.58, 0.48, 0.37])
    spec.add_material(name="table", textures=["", "table_grid"], texrepeat=[8, 8], reflectance=0.0)
    spec.worldbody.add_geom(name=TABLE_GEOM, type=_GEOM.mjGEOM_BOX, size=[0.55, 0.7, 0.025],
                            pos=[0.35, 0, table_z - 0.025], material="table")
    if table_z < 0:  # the pedestal the base stands on
        spec.worldbody.add_geom(name="pedestal", type=_GEOM.mjGEOM_BOX, size=[0.12, 0.12, -table_z / 2],
                                pos=[0, 0, table_z / 2], rgba=[0.3, 0.3, 0.32, 1])
    spec.worldbody.add_light(name="key", pos=[0.4, -0.3, 1.8], dir=[0, 0.15, -1], castshadow=False,
                             diffuse=[0.7, 0.7, 0.7])
    spec.visual.map.znear = 0.002  # × extent (~1.3 m): the tactile camera looks at its pad from 2.5 cm
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]


def _add_arm_motors(spec: mujoco.MjSpec) -> None:
    for joint, limit in zip(ARM_JOINTS, TORQUE_LIMITS, strict=True):
        motor = spec.add_actuator(name=f"{joint}_motor", trntype=mujoco.mjtTrn.mjTRN_JOINT, target=joint)
        motor.set_to_motor()
        motor.ctrllimited = True
        motor.ctrlrange = [-limit, limit]


def build_scene(config: SceneConfig | None = None, fixtures: Sequence[Fixture] = ()) -> Scene:
    """Build, compile and check the scene: the FR3 with the PolyUMI end effector on a table, plus `fixtures`.

    The check resets to HOME_Q and steps 10 times (holding the arm against gravity); any MuJoCo warning raises
    SimError naming it. The returned scene is reset to HOME_Q with the fingers open.
    """
    config = SceneConfig() if config is None else config
    spec = _load_fr3(config.timestep)
    _add_world(spec, config.table_height)
    ee, tool_mount = _add_end_effector(spec)
    _add_arm_motors(spec)
    width, height = (max(a, b) for a, b in zip(config.wrist_size, config.tactile_size, strict=True))
    spec.visual.global_.offwidth = max(640, width)
    spec.visual.global_.offheight = max(480, height)
    handles = SceneHandles(spec=spec, world=spec.worldbody, ee=ee, tool_mount=tool_mount,
                           table_top_z=config.table_height, config=config)
    for fixture in fixtures:
        fixture(spec, handles)
    _grip_tool(spec, tool_mount)
    try:
        model = spec.compile()
    except ValueError as exc:
        raise SimError(f"the scene does not compile: {exc}") from exc
    scene = _bind(model, config)
    home = np.asarray(config.home_q)
    if np.any(home < scene.joint_lower) or np.any(home > scene.joint_upper):
        raise SimError(f"home_q {config.home_q} is outside the FR3's joint limits "
                       f"[{scene.joint_lower.round(4).tolist()}, {scene.joint_upper.round(4).tolist()}]")
    _check_steps(scene)
    scene.reset()
    logger.debug("scene built: nq=%d nv=%d nu=%d nbody=%d ngeom=%d, %d fixtures", model.nq, model.nv, model.nu,
                 model.nbody, model.ngeom, len(fixtures))
    return scene


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    index = int(mujoco.mj_name2id(model, kind, name))
    if index < 0:
        raise SimError(f"the compiled scene has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return index


def _bind(model: mujoco.MjModel, config: SceneConfig) -> Scene:
    obj = mujoco.mjtObj
    arm_joints = np.array([_id(model, obj.mjOBJ_JOINT, j) for j in ARM_JOINTS])
    fingers = np.array([_id(model, obj.mjOBJ_JOINT, j) for j in FINGER_JOINTS])
    root = _id(model, obj.mjOBJ_BODY, EE_ROOT)
    ee_bodies = [b for b in range(model.nbody) if _descends(model, b, root)]
    ee_geoms = np.flatnonzero(np.isin(model.geom_bodyid, ee_bodies))
    tool_geoms = np.flatnonzero(model.geom_bodyid == _id(model, obj.mjOBJ_BODY, TOOL_MOUNT))
    actuators = np.array([_id(model, obj.mjOBJ_ACTUATOR, f"{j}_motor") for j in ARM_JOINTS])
    return Scene(
        model=model, data=mujoco.MjData(model), config=config,
        arm_joint_ids=arm_joints,
        arm_qpos_adr=model.jnt_qposadr[arm_joints].copy(),
        arm_dof_adr=model.jnt_dofadr[arm_joints].copy(),
        arm_actuator_ids=actuators,
        gripper_actuator_id=_id(model, obj.mjOBJ_ACTUATOR, GRIPPER_ACTUATOR),
        finger_qpos_adr=model.jnt_qposadr[fingers].copy(),
        finger_dof_adr=model.jnt_dofadr[fingers].copy(),
        tcp_site_id=_id(model, obj.mjOBJ_SITE, TCP_SITE),
        wrist_camera_id=_id(model, obj.mjOBJ_CAMERA, WRIST_CAM),
        tactile_camera_id=_id(model, obj.mjOBJ_CAMERA, TACTILE_CAM),
        tactile_pad_geom_id=_id(model, obj.mjOBJ_GEOM, TACTILE_PAD),
        table_geom_id=_id(model, obj.mjOBJ_GEOM, TABLE_GEOM),
        ee_body_ids=np.array(ee_bodies),
        ee_geom_ids=ee_geoms,
        tool_geom_ids=tool_geoms,
        joint_lower=model.jnt_range[arm_joints, 0].copy(),
        joint_upper=model.jnt_range[arm_joints, 1].copy(),
        torque_limits=model.actuator_ctrlrange[actuators, 1].copy(),
    )


def _descends(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


def warning_names(data: mujoco.MjData) -> list[str]:
    """The MuJoCo warnings raised so far, as 'mjWARN_X (n times: text)'."""
    out = []
    for kind in range(int(mujoco.mjtWarning.mjNWARNING)):
        count = int(data.warning[kind].number)
        if count:
            warning = mujoco.mjtWarning(kind)
            out.append(f"{warning.name} ({count}x, last info {int(data.warning[kind].lastinfo)})")
    return out


def _check_steps(scene: Scene, steps: int = 10) -> None:
    m, d = scene.model, scene.data
    scene.reset()
    for _ in range(steps):
        mujoco.mj_step1(m, d)
        d.qfrc_applied[scene.arm_dof_adr] = d.qfrc_bias[scene.arm_dof_adr]  # hold the arm up while checking
        mujoco.mj_step2(m, d)
    problems = warning_names(d)
    if problems:
        raise SimError("MuJoCo warned while stepping the new scene: " + "; ".join(problems))
    if not np.isfinite(d.qpos).all():
        raise SimError("the new scene diverged within 10 steps (non-finite qpos)")
