"""Synthetic stores: each kind is valid and plausible, and a cue store leaks its class through ONE modality only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from polyumi.learning.data import DatasetConfig, EpisodeDataset
from polyumi.learning.data.audio import log_mel
from polyumi.learning.data.features import action_target
from polyumi.learning.errors import ConfigError
from polyumi.learning.store import EpisodeStore
from polyumi.learning.synth import (
    CUE_MIN_SHIFT_M,
    CUE_TONES_HZ,
    OBJECT_CLASSES,
    _cue_episode,
    _objects_episode,
    cue_samples,
    synth_store,
)

HW = (48, 48)


@pytest.mark.parametrize("kind", ["wipe", "audio-cue", "tactile-cue", "objects"])
def test_every_kind_writes_a_valid_store(tmp_path: Path, kind: str) -> None:
    path = synth_store(tmp_path / kind, kind=kind, episodes=1, seconds=4.0, image_hw=(96, 96))
    st = EpisodeStore(path)
    assert len(st) == 1 and st.verify() == []
    ep = st.episode(0)
    assert ep.wrist.shape[1:] == (96, 96, 3) and ep.tactile.shape[1:] == (96, 96, 3)
    assert ep.duration_s == pytest.approx(4.0, abs=0.05)
    assert ep.meta.provenance["synth"]["kind"] == kind
    ds = EpisodeDataset(path, DatasetConfig(image_size=64))
    assert len(ds) >= 35  # ~10 Hz over ~3.9 s


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="synth kind: expected one of"):
        synth_store(tmp_path / "x", kind="nope")
    with pytest.raises(ConfigError, match="synth classes"):
        synth_store(tmp_path / "x", kind="objects", classes=9)


def test_deterministic_in_the_seed(tmp_path: Path) -> None:
    a = EpisodeStore(synth_store(tmp_path / "a", kind="audio-cue", episodes=1, seconds=2.0, image_hw=HW, seed=5))
    b = EpisodeStore(synth_store(tmp_path / "b", kind="audio-cue", episodes=1, seconds=2.0, image_hw=HW, seed=5))
    c = EpisodeStore(synth_store(tmp_path / "c", kind="audio-cue", episodes=1, seconds=2.0, image_hw=HW, seed=6))
    np.testing.assert_array_equal(a.episode(0).wrist[:], b.episode(0).wrist[:])
    np.testing.assert_array_equal(a.episode(0).audio.samples(), b.episode(0).audio.samples())
    assert not np.array_equal(a.episode(0).audio.samples(), c.episode(0).audio.samples())


@pytest.mark.parametrize("kind", ["audio-cue", "tactile-cue"])
def test_cue_class_reaches_only_its_modality(kind: str) -> None:
    """The same random draws with the class flipped: every stream but the cue is bit-identical in the still
    phase (images, timestamps, poses, widths); the cue differs."""
    eps = [_cue_episode(np.random.default_rng([3, 1]), kind, 4.0, HW, 0, force_class=c) for c in (0, 1)]
    e0, e1 = eps
    move_start = e0.meta.provenance["synth"]["move_start_s"]
    for name in ("wrist", "tactile", "pose", "gripper"):
        np.testing.assert_array_equal(getattr(e0, name).t, getattr(e1, name).t)
    np.testing.assert_array_equal(e0.gripper.width, e1.gripper.width)
    still = e0.pose.t <= move_start
    np.testing.assert_array_equal(e0.pose.matrix[still], e1.pose.matrix[still])
    assert not np.array_equal(e0.pose.matrix[~still], e1.pose.matrix[~still])  # then they move apart
    still_w = e0.wrist.t <= move_start
    np.testing.assert_array_equal(e0.wrist.frames[still_w], e1.wrist.frames[still_w])
    if kind == "audio-cue":
        np.testing.assert_array_equal(e0.tactile.frames, e1.tactile.frames)
        assert not np.array_equal(e0.audio.pcm, e1.audio.pcm)
        # unmistakable: the loudest mel band sits at each class's tone, far apart
        peaks = [int(np.argmax(log_mel(e.audio.pcm[8000:16000])[0].mean(axis=1))) for e in eps]
        assert peaks[1] - peaks[0] > 40, peaks
    else:
        np.testing.assert_array_equal(e0.audio.pcm, e1.audio.pcm)
        assert not np.array_equal(e0.tactile.frames, e1.tactile.frames)
        # unmistakable: a bright blob on the left for class 0, on the right for class 1
        for c, e in enumerate(eps):
            f = e.tactile.frames[0].astype(float).mean(axis=2)
            left, right = f[:, : HW[1] // 2].mean(), f[:, HW[1] // 2 :].mean()
            assert (right - left if c == 1 else left - right) > 20.0


def test_cue_samples_are_still_phase_times_with_a_clear_direction(tmp_path: Path) -> None:
    path = synth_store(tmp_path / "cue", kind="audio-cue", episodes=4, seconds=3.0, image_hw=(32, 32), seed=1)
    samples = cue_samples(path)
    st = EpisodeStore(path)
    labels = [st.episode_attrs(e)["label"] for e in st.ids()]
    assert sorted(labels) == ["0", "0", "1", "1"]  # balanced: each pair of episodes holds both classes
    per_episode: dict[str, int] = {}
    for eid, t, c in samples:
        ep = st.episode(eid)
        assert ep.meta.label == str(c)
        assert t <= ep.meta.provenance["synth"]["move_start_s"]
        chunk = action_target(ep, t)
        y = chunk[-1, 1]
        assert abs(y) >= CUE_MIN_SHIFT_M and np.sign(y) == (1 if c == 1 else -1)
        np.testing.assert_allclose(chunk[:, [0, 2]], 0.0, atol=1e-9)  # motion along the EE's y only
        per_episode[eid] = per_episode.get(eid, 0) + 1
    assert len(per_episode) == 4 and min(per_episode.values()) >= 7  # ~9 decision times per 3 s episode
    # on the Dataset's grid, so C can look them up in sample_index()
    index = set(EpisodeDataset(path, DatasetConfig(image_size=32)).sample_index())
    assert all((eid, t) in index for eid, t, _ in samples)
    # the tone frequencies are the documented ones
    assert CUE_TONES_HZ[1] / CUE_TONES_HZ[0] >= 4


def test_wipe_is_a_plausible_demonstration(tmp_path: Path) -> None:
    ep = EpisodeStore(synth_store(tmp_path / "w", kind="wipe", episodes=1, seconds=4.0, image_hw=(64, 64))).episode(0)
    travel = ep.pose[:, :3, 3] - ep.pose[0, :3, 3]
    assert 0.22 <= float(np.abs(travel[-1, :2]).max()) <= 0.28  # ~25 cm along the board
    lowest = float(travel[:, 2].min())
    assert lowest < -0.1  # approaches and presses (down in the workspace)
    assert float(travel[-1, 2]) > lowest + 0.1  # and lifts
    pcm = ep.audio.samples()
    rms = [float(np.sqrt(np.mean(pcm[a:b] ** 2))) for a, b in ((0, 8000), (24000, 40000))]
    assert rms[1] > 5 * rms[0]  # friction noise while wiping
    tac = ep.tactile[:].astype(float).mean(axis=(1, 2, 3))
    n = len(tac)
    assert tac[n // 2] > tac[0] + 3.0  # the contact blob while pressing
    wrist = ep.wrist[:].astype(float)
    assert np.abs(wrist[0] - wrist[len(wrist) // 2]).mean() > 3.0  # the view changes as the EE moves


def test_objects_label_only_in_touch_and_sound(tmp_path: Path) -> None:
    path = synth_store(
        tmp_path / "o", kind="objects", episodes=8, seconds=1.5, image_hw=(32, 32), classes=4, scenes_per_class=2
    )
    st = EpisodeStore(path)
    labels = {e: st.episode_attrs(e)["label"] for e in st.ids()}
    scenes = {e: st.episode_attrs(e)["scene"] for e in st.ids()}
    assert set(labels.values()) == set(OBJECT_CLASSES[:4])
    assert len(set(scenes.values())) == 2
    for s in set(scenes.values()):  # every scene holds every class
        assert {labels[e] for e in st.ids() if scenes[e] == s} == set(OBJECT_CLASSES[:4])
    # the same draws, another class: the wrist view is identical, touch and sound differ
    a, b = (_objects_episode(np.random.default_rng([9, 9]), 2.0, HW, c, 1, 0) for c in (1, 3))
    np.testing.assert_array_equal(a.wrist.frames, b.wrist.frames)
    np.testing.assert_array_equal(a.pose.matrix, b.pose.matrix)
    assert np.abs(a.tactile.frames.astype(int) - b.tactile.frames.astype(int)).max() > 30
    assert not np.array_equal(a.audio.pcm, b.audio.pcm)
    # the resonance is audible through the whole contact phase, not only at first contact
    contact, release = a.meta.provenance["synth"]["contact_s"], 0.75 * 2.0
    for t_end in (contact + 0.5, release):
        peaks = []
        for e in (a, b):
            i = int(t_end * 16000)
            peaks.append(int(np.argmax(log_mel(e.audio.pcm[i - 8000 : i])[0].mean(axis=1))))
        assert peaks[1] - peaks[0] > 20, (t_end, peaks)  # 760 Hz vs 2744 Hz
