"""The twin's sensors: camera renders, the tactile imprint, the contact-audio synthesizer and SimSensors."""

from __future__ import annotations

from collections.abc import Iterator
from types import SimpleNamespace
from typing import cast

import mujoco
import numpy as np
import pytest

from polyumi.host.deploy.types import SensorFrame, Sensors
from polyumi.host.errors import SimError
from polyumi.host.sim.audio import AudioParams, ContactAudio
from polyumi.host.sim.render import CameraRenderer, TactileRenderer, _convex_hull, _hull_profile
from polyumi.host.sim.scene import ContactArrays, Scene, SceneHandles, build_scene
from polyumi.host.sim.sensors import SimSensors

from .test_scene import held_tool


def _floating_block(spec: mujoco.MjSpec, handles: SceneHandles) -> None:
    """A 4 cm block between the open fingers that ignores gravity: closing the gripper grasps it."""
    block = handles.world.add_body(name="block", pos=[0.307, 0.0, 0.465], gravcomp=1.0)
    block.add_freejoint()
    block.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.02], mass=0.2, rgba=[0.2, 0.3, 0.8, 1])


def _step_below_fingertips(spec: mujoco.MjSpec, handles: SceneHandles) -> None:
    handles.world.add_geom(name="step", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.05, 0.05],
                           pos=[0.307, 0.0, 0.45 - 0.005 - 0.05])


def run(scene: Scene, steps: int, audio: ContactAudio | None = None, read_every: int = 0) -> np.ndarray:
    """Step with the arm held against gravity, feeding the audio; returns the audio read along the way."""
    m, d = scene.model, scene.data
    chunks = []
    for k in range(steps):
        mujoco.mj_step1(m, d)
        d.qfrc_applied[scene.arm_dof_adr] = d.qfrc_bias[scene.arm_dof_adr]
        mujoco.mj_step2(m, d)
        if audio is not None:
            audio.on_step(scene)
            if read_every and (k + 1) % read_every == 0:
                chunks.append(audio.read())
    if audio is not None:
        chunks.append(audio.read())
    return np.concatenate(chunks) if chunks else np.zeros(0, dtype=np.float32)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) if x.size else 0.0


@pytest.fixture(scope="module")
def grasp_scene() -> Scene:
    return build_scene(fixtures=[_floating_block])


@pytest.fixture(scope="module")
def tactile(grasp_scene: Scene) -> Iterator[TactileRenderer]:
    with TactileRenderer(grasp_scene, *grasp_scene.config.tactile_size) as renderer:
        yield renderer


def test_wrist_render_is_an_rgb_image_and_repeatable(scene: Scene) -> None:
    scene.reset()
    with CameraRenderer(scene, scene.wrist_camera_id, 320, 240) as camera:
        first = camera.render()
        assert first.shape == (240, 320, 3) and first.dtype == np.uint8
        assert first.std() > 10, "the wrist view is blank"
        np.testing.assert_array_equal(camera.render(), first)
    with pytest.raises(SimError, match="closed"):
        camera.render()
    with pytest.raises(SimError, match="camera id"):
        CameraRenderer(scene, 99, 320, 240)


def test_tactile_view_shows_the_grasp_and_deepens_with_force(grasp_scene: Scene, tactile: TactileRenderer) -> None:
    scene = grasp_scene
    scene.reset()
    assert tactile.imprint() is None
    untouched = tactile.render()
    assert untouched.shape == (162, 288, 3)
    np.testing.assert_array_equal(untouched, tactile.render())

    limit = scene.model.actuator_forcerange[scene.gripper_actuator_id].copy()
    depths = []
    try:
        for force in (3.0, 40.0):
            scene.reset()
            scene.model.actuator_forcerange[scene.gripper_actuator_id] = [-force, force]
            scene.data.ctrl[scene.gripper_actuator_id] = 0.0
            run(scene, 250)
            dent = tactile.imprint()
            assert dent is not None
            depths.append(float(dent.max()))
        touched = tactile.render()
    finally:
        scene.model.actuator_forcerange[scene.gripper_actuator_id] = limit
    assert depths[1] > depths[0] + 0.3, f"a 40 N grasp should press deeper than 3 N: {depths}"
    changed = np.abs(touched.astype(int) - untouched.astype(int)).max(axis=2) > 30
    assert changed.mean() > 0.2, "the grasp is not visible in the tactile image"


def test_tactile_markers_move_with_the_held_tools_shear() -> None:
    scene = build_scene(fixtures=[held_tool])
    with TactileRenderer(scene, 288, 162) as renderer:
        np.testing.assert_array_equal(renderer.markers(), renderer.marker_rest)
        scene.data.ctrl[scene.gripper_actuator_id] = 0.019
        run(scene, 300)
        gripped = renderer.markers() - renderer.marker_rest
        gripped_image = renderer.render()
        assert np.abs(gripped).max() < 0.5, "a still grip has no shear"
        scene.data.xfrc_applied[int(scene.ee_body_ids[0]), 2] = -30.0
        run(scene, 300)
        moved = renderer.markers() - renderer.marker_rest
        pressed_image = renderer.render()
    # The board pushes the tool toward the palm, i.e. toward the image's left (image x = toward the fingertip).
    assert moved[:, 0].min() < -3.0 and np.abs(moved[:, 1]).max() < 1.0
    assert np.abs(pressed_image.astype(int) - gripped_image.astype(int)).max() > 40


def test_hull_profile_fills_the_patch_and_fades_outside() -> None:
    py, px = np.mgrid[0:40, 0:60].astype(np.float32) + 0.5
    square = np.array([[10, 10], [30, 10], [30, 30], [10, 30], [20, 20]], dtype=float)
    assert len(_convex_hull(square)) == 4
    profile = _hull_profile(px, py, square, sigma=3.0)
    assert profile[20, 20] == 1.0 and profile[12, 28] == 1.0
    assert 0.0 < profile[20, 33] < 1.0 and profile[20, 55] < 1e-6
    point = _hull_profile(px, py, np.array([[5.0, 5.0]]), sigma=2.0)
    assert point.max() > 0.9 and point[30, 50] < 1e-6


def test_audio_is_quiet_without_contact_and_sized_per_step(scene: Scene) -> None:
    scene.reset()
    audio = ContactAudio(scene, seed=1)
    samples = run(scene, 200, audio)
    assert samples.dtype == np.float32 and samples.shape == (200 * 16,)
    assert rms(samples) < 1e-3 and np.abs(samples).max() < 5e-3
    silent = ContactAudio(scene, seed=1, params=AudioParams(noise_floor=0.0))
    run(scene, 10, silent)
    assert rms(run(scene, 50, silent)) == 0.0


def test_audio_knocks_at_contact_onset_then_settles(grasp_scene: Scene) -> None:
    scene = grasp_scene
    scene.reset()
    audio = ContactAudio(scene, seed=2)
    run(scene, 20, audio)
    scene.data.ctrl[scene.gripper_actuator_id] = 0.0
    onset = run(scene, 120, audio)  # the fingers close onto the block in ~60 ms
    held = run(scene, 300, audio)[-1600:]  # a static grasp: no slip, no sound
    assert np.abs(onset).max() > 0.03
    assert rms(held) < 1e-3


def test_audio_rubs_while_sliding_under_load() -> None:
    scene = build_scene(fixtures=[_step_below_fingertips])
    ee = int(scene.ee_body_ids[0])
    audio = ContactAudio(scene, seed=3)
    scene.data.xfrc_applied[ee, 2] = -20.0
    run(scene, 400, audio)
    resting = run(scene, 100, audio)
    scene.data.xfrc_applied[ee, 0] = 30.0
    sliding = run(scene, 60, audio)
    assert rms(resting) < 2e-3
    assert rms(sliding) > 10 * rms(resting) and rms(sliding) > 0.01
    spectrum = np.abs(np.fft.rfft(sliding)) ** 2
    freqs = np.fft.rfftfreq(sliding.size, 1 / 16000)
    in_band = spectrum[(freqs > 300) & (freqs < 3000)].sum()
    assert in_band / spectrum.sum() > 0.8, "friction noise should sit in the rubbing band"


class _ChatteringContact:
    """A stand-in scene whose one EE contact slides at 0.07 m/s while its normal force alternates 0 ↔ 2·10 N
    every 2 steps (250 Hz): what MuJoCo's sliding chatter looked like (docs/sim.md)."""

    def __init__(self) -> None:
        self.model = SimpleNamespace(opt=SimpleNamespace(timestep=0.001))
        self.step = 0

    def ee_contact_arrays(self) -> ContactArrays:
        self.step += 1
        force = 20.0 if self.step % 4 < 2 else 0.0
        z3 = np.zeros((1, 3))
        return ContactArrays(np.zeros(1, dtype=int), np.zeros(1, dtype=int), z3, z3, np.array([force]),
                             np.array([0.35 * force]), np.array([0.07]), z3)


def test_audio_friction_envelope_smooths_solver_chatter() -> None:
    def line_depth(smoothing: float) -> float:
        fake = _ChatteringContact()
        scene = cast(Scene, fake)
        audio = ContactAudio(scene, seed=6, params=AudioParams(noise_floor=0.0, impact_gain=0.0,
                                                               friction_smoothing_s=smoothing))
        for _ in range(2000):
            audio.on_step(scene)
        power = np.square(audio.read()[3200:], dtype=np.float64)  # the rub envelope², times band noise²
        spectrum = np.abs(np.fft.rfft(power))
        freqs = np.fft.rfftfreq(power.size, 1 / 16000)
        return float(spectrum[np.argmin(np.abs(freqs - 250.0))] / spectrum[0])

    assert line_depth(0.0) > 0.3, "without smoothing the chatter modulates the rubbing noise (the test's premise)"
    assert line_depth(AudioParams().friction_smoothing_s) < 0.08, "a 250 Hz buzz in the friction noise"


def test_audio_stream_does_not_depend_on_how_it_is_read() -> None:
    streams = []
    for read_every in (0, 7):
        scene = build_scene(fixtures=[_floating_block])
        audio = ContactAudio(scene, seed=4)
        scene.data.ctrl[scene.gripper_actuator_id] = 0.0
        streams.append(run(scene, 150, audio, read_every=read_every))
    assert streams[0].shape == streams[1].shape == (150 * 16,)
    np.testing.assert_allclose(streams[0], streams[1], atol=1e-6)


def test_audio_ring_drops_the_oldest_when_not_read(scene: Scene) -> None:
    scene.reset()
    audio = ContactAudio(scene, seed=5, params=AudioParams(buffer_s=0.1))
    run(scene, 300)
    for _ in range(300):
        audio.on_step(scene)
    assert audio.pending_samples == 1600
    assert audio.read().shape == (1600,)
    assert audio.dropped_steps == 200
    assert audio.read().shape == (0,)
    with pytest.raises(ValueError, match="buffer_s"):
        AudioParams(buffer_s=0.0)


def test_sim_sensors_reads_a_frame(grasp_scene: Scene) -> None:
    scene = grasp_scene
    scene.reset()
    audio = ContactAudio(scene, seed=6)
    with SimSensors(scene, audio) as sensors:
        assert isinstance(sensors, Sensors)
        run(scene, 100, audio=None)
        for _ in range(100):
            audio.on_step(scene)
        frame = sensors.read()
        assert isinstance(frame, SensorFrame)
        assert frame.t == pytest.approx(0.1)
        assert frame.wrist.shape == (240, 320, 3) and frame.tactile.shape == (162, 288, 3)
        assert frame.audio.shape == (1600,) and frame.audio.dtype == np.float32
        assert sensors.read().audio.shape == (0,)
