"""The simulated tasks and their scripted experts: layouts, scoring as in the paper, experts through the real loop."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="the simulation needs mujoco: pip install 'polyumi[deploy]'")

from polyumi.host.deploy.types import Policy, StopReason, Trajectory
from polyumi.host.errors import DeployError
from polyumi.host.sim.experts import ScriptedExpert
from polyumi.host.sim.scene import build_scene
from polyumi.host.sim.tasks import TASKS, PushTask, WipeTask, make_task
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, RawObservation

if TYPE_CHECKING:
    from polyumi.host.deploy.loop import EpisodeResult
    from polyumi.host.sim.robot import SimArm
    from polyumi.host.sim.scene import Scene


def _episode(task: WipeTask | PushTask, scene: Scene) -> tuple[EpisodeResult, SimArm]:
    """One rollout of the task's scripted expert through the deployment loop: sensors, in-process source,
    executor (ensembling), safety filter and the 1 kHz impedance controller, as `polyumi deploy` runs it."""
    from polyumi.host.deploy.client import InProcessSource
    from polyumi.host.deploy.executor import ChunkExecutor, ExecutorConfig
    from polyumi.host.deploy.loop import DeployConfig, run_episode
    from polyumi.host.deploy.safety import SafetyConfig
    from polyumi.host.sim.audio import ContactAudio
    from polyumi.host.sim.robot import SimArm
    from polyumi.host.sim.sensors import SimSensors

    audio = ContactAudio(scene, seed=0)
    arm = SimArm(scene, on_step=[audio.on_step, task.on_step])
    source = InProcessSource(task.expert())
    try:
        with SimSensors(scene, audio) as sensors:
            result = run_episode(arm, arm.gripper, sensors, source, ChunkExecutor(ExecutorConfig()), SafetyConfig(),
                                 task=task, start_pose=task.start_pose(scene), config=DeployConfig(blocking=True))
    finally:
        source.close()
    return result, arm


@pytest.fixture(scope="module")
def wipe_run() -> Iterator[tuple[WipeTask, Scene, EpisodeResult]]:
    task = make_task("wipe", seed=3)
    assert isinstance(task, WipeTask)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    result, arm = _episode(task, scene)
    yield task, scene, result
    arm.close()


def test_registry_and_unknown_names() -> None:
    assert set(TASKS) == {"wipe", "push"}
    assert isinstance(make_task("push", 1), PushTask)
    with pytest.raises(DeployError, match=r"unknown task 'erase'.*push, wipe"):
        make_task("erase", 0)


def test_layouts_are_drawn_from_the_seed() -> None:
    a, b, c = WipeTask(5), WipeTask(5), WipeTask(6)
    assert np.allclose(np.stack(a.line_ends(0.0)), np.stack(b.line_ends(0.0)))
    assert not np.allclose(np.stack(a.line_ends(0.0)), np.stack(c.line_ends(0.0)))
    for seed in range(20):
        w = WipeTask(seed)
        start, end = w.line_ends(0.0)
        assert 0.23 <= float(np.linalg.norm(end - start)) <= 0.27  # the paper's ≈ 25 cm, slightly randomized
        assert abs(math.degrees(w.angle) - 90.0) <= 10.0 + 1e-9
        assert np.all(np.abs(w.ink_centers(0.0)[:, :2] - np.array(w.config.board_center)) < 0.2)
        p = PushTask(seed)
        assert 0.12 < float(np.linalg.norm(p.goal_xy - p.block_xy)) < 0.3
    assert not np.allclose(PushTask(1).goal_xy, PushTask(2).goal_xy)


def test_wipe_scene_compiles_and_scores_contact_loss_and_partial() -> None:
    """Scoring as in the paper, driven directly on SimArm: no contact → failure; pressed and wiped half-way
    → partial (contact kept, ink left); lifted for longer than contact_loss_s before the end → failure; and
    still failure after coming back down and erasing the complete line (a lost contact takes precedence)."""
    from polyumi.host.sim.robot import SimArm

    task = WipeTask(0)
    scene = build_scene(fixtures=task.fixtures())  # build_scene raises on any MuJoCo warning
    task.bind(scene)
    arm = SimArm(scene, on_step=[task.on_step])
    try:
        arm.wait_until(0.2)
        m = task.metrics()
        assert (m["success"], m["score"], m["first_contact_s"]) == ("failure", 0.0, None)
        assert not task.done()
        plan = task.plan()
        a, b = plan.line_start.copy(), plan.line_end.copy()
        start = arm.state().tcp_pose
        pose = np.array(start)
        pose[:3, :3] = plan.rotation

        def at(p: np.ndarray, dz: float) -> np.ndarray:
            out = pose.copy()
            out[:3, 3] = [p[0], p[1], plan.contact_z + dz]
            return out

        half = a + 0.5 * (b - a)
        t = arm.now()
        arm.set_trajectory(Trajectory(times=t + np.array([0.0, 2.0, 2.8, 3.3, 5.3]),
                                      poses=np.stack([start, at(a, 0.04), at(a, 0.0), at(a, -0.006),
                                                      at(half, -0.006)])))
        arm.wait_until(t + 5.6)
        m = task.metrics()
        assert m["success"] == "partial" and m["contact_lost"] is False, m
        assert 0.35 <= m["erased_fraction"] <= 0.65, m
        assert m["max_contact_gap_s"] <= task.config.contact_loss_s
        erased = task.erased
        alpha = scene.model.geom_rgba[task._ink_ids, 3]
        assert np.all(alpha[erased] == 0.0) and np.all(alpha[~erased] == 1.0)  # the cameras see what is left
        t = arm.now()
        arm.set_trajectory(Trajectory(times=t + np.array([0.0, 0.5]), poses=np.stack([at(half, -0.006),
                                                                                       at(half, 0.03)])))
        arm.wait_until(t + 0.5 + task.config.contact_loss_s + 0.3)
        m = task.metrics()
        assert m["success"] == "failure" and m["max_contact_gap_s"] > task.config.contact_loss_s, m
        assert m["contact_lost"] is True
        # Back down at the half-way point and wipe past the line's end: the line ends erased, yet it failed.
        past = b + (plan.overshoot_m / float(np.linalg.norm(b - a))) * (b - a)
        t = arm.now()
        arm.set_trajectory(Trajectory(times=t + np.array([0.0, 0.8, 1.3, 3.6, 4.0]),
                                      poses=np.stack([at(half, 0.03), at(half, 0.0), at(half, -0.006),
                                                      at(past, -0.006), at(past, 0.03)])))
        arm.wait_until(t + 4.3)
        m = task.metrics()
        assert m["erased_fraction"] == 1.0 and m["completed_s"] is not None, m
        assert m["success"] == "failure" and m["contact_lost"] is True, m
        assert m["max_contact_gap_s"] > task.config.contact_loss_s
        json.dumps(m)
    finally:
        arm.close()


def test_expert_is_a_policy_and_holds_before_moving() -> None:
    task = WipeTask(2)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    expert = task.expert()
    assert isinstance(expert, Policy) and isinstance(expert, ScriptedExpert)
    pose = task.start_pose(scene)
    img = np.zeros((4, 4, 3), np.uint8)
    obs = RawObservation(wrist=[img, img], tactile=[img, img], audio=np.zeros(8000, np.float32), poses=[pose, pose],
                         widths=[0.09, 0.09], start_pose=pose)
    chunk = expert.predict(obs)
    assert chunk.shape == (ACTION_HORIZON, ACTION_DIM) and chunk.dtype == np.float32
    # The lead-in hold: a late first chunk whose first actions are skipped does not start with a jump.
    assert np.abs(chunk[:3, :3]).max() < 1e-9
    assert float(np.linalg.norm(chunk[-1, :3])) > 0.05  # ... then it moves toward the line
    expert.reset()
    assert expert.plan is None and expert.calls == 0


def test_wipe_expert_erases_the_line_through_the_loop(wipe_run: tuple[WipeTask, Scene, EpisodeResult]) -> None:
    task, scene, result = wipe_run
    m: dict[str, Any] = result.metrics
    assert result.stop_reason is StopReason.DONE, result.detail
    assert m["erased_fraction"] >= 0.95, m
    assert m["success"] == "full" and m["score"] >= 0.95
    assert m["erased_fraction"] >= task.config.full_fraction  # "complete": every segment, ends and edges
    assert m["contact_lost"] is False and m["max_contact_gap_s"] <= task.config.contact_loss_s  # kept along it
    assert 3.0 < m["mean_normal_force_n"] < 25.0, m  # pressed, below the safety limit
    assert result.duration_s < task.duration_s  # ended by done(), not by the clock
    assert np.all(scene.model.geom_rgba[task._ink_ids[task.erased], 3] == 0.0)
    assert json.loads(json.dumps(m)) == m


def test_wipe_hook_is_cheap(wipe_run: tuple[WipeTask, Scene, EpisodeResult]) -> None:
    """on_step runs inside the 1 kHz controller loop: decimated, its mean cost stays far below a tick."""
    task, scene, _ = wipe_run
    n = 400
    batches = []
    for _ in range(5):  # the best batch: a loaded machine only adds time
        t0 = time.perf_counter()
        for _ in range(n):
            task.on_step(scene)
        batches.append((time.perf_counter() - t0) / n)
    per_call = min(batches)
    assert per_call < 100e-6, f"{per_call * 1e6:.1f} µs per call"


def test_push_expert_puts_the_block_on_the_goal_through_the_loop() -> None:
    task = make_task("push", seed=2)
    assert isinstance(task, PushTask)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    result, arm = _episode(task, scene)
    try:
        m = result.metrics
        assert result.stop_reason is StopReason.DONE, result.detail
        assert m["success"] == "full" and m["score"] == 1.0, m
        assert m["distance_m"] <= task.config.goal_radius_m
        assert m["tilt_rad"] < 0.1 and m["first_contact_s"] is not None
        assert result.duration_s < task.duration_s
    finally:
        arm.close()


def test_push_scores_a_tipped_block_as_failure_even_if_it_ends_on_the_goal() -> None:
    """The push task's precedence, with a synthetic block history: on the goal → full; tipped over once, then
    set back upright on the goal → failure (a failure event during the task overrides the end state)."""
    import mujoco

    task = PushTask(4)
    scene = build_scene(fixtures=task.fixtures())
    task.bind(scene)
    q = scene.data.qpos[task._qadr: task._qadr + 7]
    h = task.config.block_half

    def hold(xy: np.ndarray, quat: list[float]) -> None:
        q[:] = [xy[0], xy[1], h, *quat]
        mujoco.mj_forward(scene.model, scene.data)
        for _ in range(task.config.check_every):
            task.on_step(scene)

    assert task.success() == "failure"  # untouched: still at its initial distance
    hold(task.goal_xy, [1.0, 0.0, 0.0, 0.0])
    assert task.success() == "full" and task.metrics()["tipped"] is False
    tip = math.radians(60.0)
    hold(task.goal_xy, [math.cos(tip / 2), math.sin(tip / 2), 0.0, 0.0])
    hold(task.goal_xy, [1.0, 0.0, 0.0, 0.0])
    m = task.metrics()
    assert m["success"] == "failure" and m["tipped"] is True and m["distance_m"] < 1e-6, m
    assert m["tilt_rad"] < 1e-6 < m["max_tilt_rad"]
