"""The MuJoCo twin's scene: every scene (bare and with each task's fixtures) compiles and steps without MuJoCo
warnings; the end effector's geometry, gripper and contact read-outs behave physically."""

from __future__ import annotations

import importlib
import importlib.util
import math
from collections.abc import Sequence

import mujoco
import numpy as np
import pytest

from polyumi.host.errors import SimError
from polyumi.host.sim.assets import fr3_assets, fr3_xml
from polyumi.host.sim.scene import (
    HOME_Q,
    MAX_WIDTH,
    SLIDING_SOLIMP,
    TORQUE_LIMITS,
    Fixture,
    Scene,
    SceneConfig,
    SceneHandles,
    build_scene,
    warning_names,
)


def _task_names() -> list[str]:
    if importlib.util.find_spec("polyumi.host.sim.tasks") is None:
        return []
    tasks = importlib.import_module("polyumi.host.sim.tasks")
    return sorted(tasks.TASKS)


def _task_fixtures(name: str) -> Sequence[Fixture]:
    tasks = importlib.import_module("polyumi.host.sim.tasks")
    fixtures: Sequence[Fixture] = tasks.make_task(name, 0).fixtures()
    return fixtures


def hold_steps(scene: Scene, steps: int) -> None:
    """Step while cancelling gravity and Coriolis on the arm (no controller: these tests check the scene)."""
    m, d = scene.model, scene.data
    for _ in range(steps):
        mujoco.mj_step1(m, d)
        d.qfrc_applied[scene.arm_dof_adr] = d.qfrc_bias[scene.arm_dof_adr]
        mujoco.mj_step2(m, d)


@pytest.mark.parametrize("task", ["bare", *_task_names()])
def test_every_scene_compiles_and_steps_without_warnings(task: str) -> None:
    scene = build_scene(fixtures=() if task == "bare" else _task_fixtures(task))
    scene.reset()
    hold_steps(scene, 300)
    assert warning_names(scene.data) == []
    assert np.isfinite(scene.data.qpos).all()
    assert np.allclose(scene.data.qpos[scene.arm_qpos_adr], HOME_Q, atol=0.05), "the held arm drifted"


def test_assets_found_offline() -> None:
    assert fr3_xml().is_file()
    assert (fr3_assets() / "meshes" / "link7_coll.stl").is_file()


def test_home_pose_points_down_above_the_table(scene: Scene) -> None:
    scene.reset()
    pose = scene.tcp_pose()
    assert pose[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999  # approach axis straight down
    assert pose[:3, 0] @ np.array([1.0, 0.0, 0.0]) > 0.999  # x forward (the wrist camera sits behind)
    assert 0.40 < pose[2, 3] - scene.config.table_height < 0.50
    assert 0.25 < pose[0, 3] < 0.40 and abs(pose[1, 3]) < 1e-6
    assert scene.data.ncon == 0, "the robot touches itself or the table at home"
    assert scene.finger_width() == pytest.approx(MAX_WIDTH)


def test_ids_limits_and_actuators(scene: Scene) -> None:
    m = scene.model
    assert m.opt.timestep == pytest.approx(0.001)
    for array in (scene.arm_qpos_adr, scene.arm_dof_adr, scene.arm_actuator_ids, scene.joint_lower,
                  scene.joint_upper, scene.torque_limits):
        assert array.shape == (7,)
    np.testing.assert_allclose(scene.torque_limits, TORQUE_LIMITS)
    assert all(m.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE for a in scene.arm_actuator_ids)  # motors
    assert m.nu == 8
    assert np.all(scene.joint_lower < np.asarray(HOME_Q)) and np.all(np.asarray(HOME_Q) < scene.joint_upper)
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(b)) for b in scene.ee_body_ids}
    assert {"polyumi_ee", "polyumi_finger_tactile", "polyumi_finger_plain", "polyumi_tool_mount"} <= names
    assert scene.tactile_pad_geom_id in scene.ee_geom_ids
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand") == -1, "the Panda hand is still there"
    assert m.cam_bodyid[scene.tactile_camera_id] in scene.ee_body_ids
    assert m.cam_bodyid[scene.wrist_camera_id] in scene.ee_body_ids
    assert m.body_gravcomp.sum() == 0, "the controller compensates gravity, not the scene"


def test_wrist_camera_sees_the_fingertips(scene: Scene) -> None:
    scene.reset()
    d, cam = scene.data, scene.wrist_camera_id
    look = -d.cam_xmat[cam].reshape(3, 3)[:, 2]
    to_tcp = scene.tcp_pose()[:3, 3] - d.cam_xpos[cam]
    angle = math.degrees(math.acos(look @ to_tcp / np.linalg.norm(to_tcp)))
    assert angle < scene.model.cam_fovy[cam] / 2, "the TCP is outside the wrist camera's field of view"
    assert to_tcp @ look > 0.05  # in front of the lens


def test_gripper_follows_its_command(scene: Scene) -> None:
    scene.reset()
    scene.data.ctrl[scene.gripper_actuator_id] = 0.03
    hold_steps(scene, 300)
    assert scene.finger_width() == pytest.approx(0.03, abs=1e-3)
    q = scene.data.qpos[scene.finger_qpos_adr]
    assert q[0] == pytest.approx(q[1], abs=1e-4), "the equality keeps the fingers symmetric"
    scene.data.ctrl[scene.gripper_actuator_id] = 0.0
    hold_steps(scene, 300)
    assert scene.finger_width() < 1e-3, "closing on nothing: the fingers do not collide with each other"
    assert scene.ee_contacts() == []


def _floating_block(spec: mujoco.MjSpec, handles: SceneHandles) -> None:
    block = handles.world.add_body(name="block", pos=[0.307, 0.0, 0.465], gravcomp=1.0)
    block.add_freejoint()
    block.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.02], mass=0.2)


def _step_below_fingertips(spec: mujoco.MjSpec, handles: SceneHandles) -> None:
    handles.world.add_geom(name="step", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.05],
                           pos=[0.307, 0.0, 0.45 - 0.005 - 0.05])


def test_grasp_contacts_are_on_the_pad_and_cancel() -> None:
    scene = build_scene(fixtures=[_floating_block])
    scene.data.ctrl[scene.gripper_actuator_id] = 0.0
    hold_steps(scene, 300)
    contacts = scene.ee_contacts()
    assert {c.ee_geom for c in contacts} >= {scene.tactile_pad_geom_id}
    pad_force = sum(c.normal_force for c in contacts if c.ee_geom == scene.tactile_pad_geom_id)
    assert pad_force == pytest.approx(40.0, rel=0.1)  # the finger servo's force limit
    assert 0.035 < scene.finger_width() < 0.04  # the 4 cm block, pads slightly compressed
    np.testing.assert_allclose(scene.contact_wrench()[:3], 0.0, atol=0.5)  # an internal force: no net wrench
    inward = -scene.tcp_pose()[:3, 1]  # the tactile finger sits on +y: the block pushes it outward (+y)
    for c in contacts:
        if c.ee_geom == scene.tactile_pad_geom_id:
            assert c.normal @ inward < -0.99
            assert c.slip_speed < 1e-3


def test_pressing_down_gives_an_upward_wrench_and_sliding_gives_slip() -> None:
    scene = build_scene(fixtures=[_step_below_fingertips])
    m, d = scene.model, scene.data
    ee = int(scene.ee_body_ids[0])
    d.xfrc_applied[ee, 2] = -20.0  # push the end effector down onto the step
    hold_steps(scene, 300)
    wrench = scene.contact_wrench()
    assert wrench[2] == pytest.approx(20.0, rel=0.15)
    assert np.linalg.norm(wrench[:2]) < 3.0
    assert all(c.slip_speed < 0.01 for c in scene.ee_contacts())
    d.xfrc_applied[ee, 0] = 30.0  # beyond friction (mu = 1): the fingertips slide forward
    hold_steps(scene, 30)
    contacts = scene.ee_contacts()
    assert contacts and max(c.slip_speed for c in contacts) > 0.01
    assert m.nv == 9


def _sliding_normal_force(solimp: Sequence[float]) -> np.ndarray:
    """Per-step normal force (N) on a 1 kg slab (translation only) pressed onto a board with 5 N and driven
    across it at 0.1 m/s (μ 0.6): the eraser's situation without the arm."""
    spec = mujoco.MjSpec()
    spec.option.timestep = 0.001
    kw = {"friction": [0.6, 0.005, 0.0001], "solimp": [*solimp]}
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[1, 1, 0.006], pos=[0, 0, 0.006], **kw)
    slab = spec.worldbody.add_body(pos=[0, 0, 0.03])
    for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1]):
        slab.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
    slab.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.012, 0.004], pos=[0, 0, 0.004], mass=1.0, **kw)
    m = spec.compile()
    d = mujoco.MjData(m)
    wrench, forces = np.zeros(6), []
    for i in range(2000):
        mujoco.mj_step1(m, d)
        d.qfrc_applied[:] = [0.0, 300.0 * ((0.1 if i > 800 else 0.0) - d.qvel[1]), -5.0]
        mujoco.mj_step2(m, d)
        if i > 1200:
            total = 0.0
            for k in range(d.ncon):
                mujoco.mj_contactForce(m, d, k, wrench)
                total += wrench[0]
            forces.append(total)
    return np.array(forces)


def test_sliding_solimp_keeps_a_sliding_contact_closed() -> None:
    """MuJoCo's default solimp lets a pressed, sliding contact hop (docs/sim.md, "Contact model")."""
    chatter = _sliding_normal_force((0.9, 0.95, 0.001, 0.5, 2.0))
    steady = _sliding_normal_force(SLIDING_SOLIMP)
    assert (chatter < 1e-3).mean() > 0.05, "the default no longer chatters: revisit SLIDING_SOLIMP"
    assert (steady < 1e-3).mean() == 0.0
    assert steady.mean() == pytest.approx(14.8, rel=0.02) and steady.std() < 0.05 * steady.mean()


def held_tool(spec: mujoco.MjSpec, handles: SceneHandles) -> None:
    """A 2.4 cm thick handle on the tool mount, and a step 3 mm below its bottom."""
    handles.tool_mount.add_geom(name="handle", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.012, 0.03],
                                pos=[0, 0, 0.005], mass=0.05)
    handles.world.add_geom(name="step", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.05],
                           pos=[0.307, 0.0, 0.460 - 0.035 - 0.003 - 0.05])


def test_a_held_tool_is_gripped_and_passes_its_load_to_the_pad() -> None:
    scene = build_scene(fixtures=[held_tool])
    d = scene.data
    assert list(scene.tool_geom_ids) == [mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, "handle")]
    d.ctrl[scene.gripper_actuator_id] = 0.024 - 0.005  # squeeze: 5 mm × 1500 N/m = 7.5 N
    hold_steps(scene, 300)
    assert 0.023 < scene.finger_width() < 0.0245, "the fingers stop at the handle"
    grip = scene.tactile_contacts()
    assert grip.ee_geom.size and np.all(grip.ee_geom == scene.tactile_pad_geom_id)
    assert grip.normal_force.sum() == pytest.approx(7.5, rel=0.1)
    assert grip.tangential_force.sum() < 0.1
    assert scene.ee_contacts() == [] and np.allclose(scene.contact_wrench(), 0.0), "the grip is internal"

    d.xfrc_applied[int(scene.ee_body_ids[0]), 2] = -30.0  # press the tool onto the step
    hold_steps(scene, 300)
    press = scene.contact_wrench()[2]
    assert 20.0 < press < 35.0
    grip = scene.tactile_contacts()
    assert grip.tangential_force.sum() == pytest.approx(0.5 * press, rel=0.15)  # its share, as shear
    assert grip.normal_force.sum() == pytest.approx(7.5, rel=0.15)


def test_config_validation_and_warning_check() -> None:
    with pytest.raises(ValueError, match="timestep"):
        SceneConfig(timestep=0.1)
    with pytest.raises(ValueError, match="wrist_size"):
        SceneConfig(wrist_size=(320, 0))
    with pytest.raises(ValueError, match="home_q"):
        SceneConfig(home_q=(0.0,) * 6)

    def massless(spec: mujoco.MjSpec, handles: SceneHandles) -> None:  # a free body with zero inertia
        body = handles.world.add_body(name="ghost", pos=[0.5, 0.0, 0.2], mass=1e-12)
        body.add_freejoint()

    with pytest.raises(SimError, match="does not compile"):
        build_scene(fixtures=[massless])

    def unstable(spec: mujoco.MjSpec, handles: SceneHandles) -> None:  # diverges on the first step
        ball = handles.world.add_body(name="ball", pos=[0.5, 0.0, 0.3])
        ball.add_freejoint()
        ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.02, 0, 0], mass=0.1)
        spec.option.gravity = [0, 0, -1e30]

    printed: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(printed.append)  # not MuJoCo's default: it appends to ./MUJOCO_LOG.TXT
    try:
        with pytest.raises(SimError, match="mjWARN_BADQACC"):
            build_scene(fixtures=[unstable])
    finally:
        mujoco.set_mju_user_warning(previous)
    assert any("unstable" in text for text in printed)
    with pytest.raises(SimError, match="joint limits"):
        build_scene(SceneConfig(home_q=(0.0,) * 7))  # joint 4 must stay below -0.15 rad


def test_table_below_the_base() -> None:
    scene = build_scene(SceneConfig(table_height=-0.2))
    assert scene.model.geom_pos[scene.table_geom_id][2] + scene.model.geom_size[scene.table_geom_id][2] == (
        pytest.approx(-0.2))
    assert scene.data.ncon == 0
