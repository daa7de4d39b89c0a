"""Features, the Dataset, normalization and its cache, augmentation, splits and the 2-worker loader."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from polyumi.learning.data import (
    AugmentConfig,
    DatasetConfig,
    EpisodeDataset,
    Normalizer,
    compute_normalizer,
    make_loader,
    model_inputs,
    observation_at,
    policy_inputs,
    split_episodes,
)
from polyumi.learning.data import dataset as dataset_mod
from polyumi.learning.data.features import (
    ACTION_DIM,
    ACTION_HORIZON,
    ACTION_ROT6D_DIMS,
    STATE_DIM,
    STATE_ROT6D_DIMS,
    action_chunk,
    action_target,
    action_times,
    chunk_to_targets,
    resize_image,
    sample_at,
    state_vector,
)
from polyumi.learning.errors import ConfigError, DatasetError
from polyumi.learning.geometry import (
    axis_angle_matrix,
    interpolate_poses,
    make_pose,
    matrix_from_quat,
    rot6d_from_matrix,
)
from polyumi.learning.store import (
    AudioStream,
    EpisodeData,
    EpisodeMeta,
    EpisodeStore,
    EpisodeStoreWriter,
    GripperStream,
    ImageStream,
    PoseStream,
)
from polyumi.learning.synth import synth_store

S = 32  # stored image size = model image size: resize is the identity, so pixel values survive exactly


def _indexed_episode(
    seed: int, seconds: float = 2.0, scene: str | None = None, label: str | None = None
) -> EpisodeData:
    """Frames whose every pixel is their frame index, at irregular times that differ between the cameras."""
    rng = np.random.default_rng(seed)
    n_w, n_t = int(seconds * 27), int(seconds * 19)
    t_w = 0.013 + np.cumsum(rng.uniform(0.02, 0.055, n_w))
    t_t = 0.041 + np.cumsum(rng.uniform(0.03, 0.075, n_t))
    t_w, t_t = t_w[t_w < seconds], t_t[t_t < seconds]
    wrist = np.broadcast_to(np.arange(t_w.size, dtype=np.uint8)[:, None, None, None], (t_w.size, S, S, 3)).copy()
    tactile = np.broadcast_to(np.arange(t_t.size, dtype=np.uint8)[:, None, None, None], (t_t.size, S, S, 3)).copy()
    t_p = np.linspace(0.0, seconds, 61)
    rot = axis_angle_matrix(np.tile([0.2, 0.3, 0.9], (61, 1)), np.linspace(0.0, 0.6, 61))
    pos = np.stack([np.linspace(0, 0.2, 61), np.sin(t_p), 0.1 * t_p], axis=1) + rng.normal(0, 0.01, 3)
    audio = (np.arange(int(seconds * 16000)) % 30000).astype(np.int16)  # sample i has value i: windows are checkable
    return EpisodeData(
        wrist=ImageStream(wrist, t_w),
        tactile=ImageStream(tactile, t_t),
        audio=AudioStream(audio, t0=0.002),
        pose=PoseStream(t_p, make_pose(rot, pos)),
        gripper=GripperStream(np.linspace(0.0, seconds, 21), np.linspace(0.08, 0.03, 21)),
        meta=EpisodeMeta(task="indexed", scene=scene, label=label),
    )


@pytest.fixture
def indexed_store(tmp_path: Path) -> Path:
    with EpisodeStoreWriter(tmp_path / "idx") as w:
        for i in range(3):
            w.add(_indexed_episode(i, scene=f"s{i % 2}"))
    return tmp_path / "idx"


CFG = DatasetConfig(image_size=S)


def test_item_shapes_and_dtypes(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    x = ds[0]
    assert set(x) == {"wrist", "tactile", "audio", "state", "action", "episode", "t"}
    assert x["wrist"].shape == (2, 3, S, S) and x["tactile"].shape == (2, 3, S, S)
    assert x["audio"].shape == (3, 128, 48)
    assert x["state"].shape == (2, STATE_DIM) and x["action"].shape == (ACTION_HORIZON, ACTION_DIM)
    for k in ("audio", "state", "action", "t"):
        assert x[k].dtype == torch.float32, k
    assert x["wrist"].dtype == x["tactile"].dtype == torch.uint8  # the model divides by 255 on its device
    assert x["episode"].dtype == torch.int64
    # 10 Hz grid from the first time both cameras have a frame, to the last pose
    times = [t for _, t in ds.sample_index()]
    ep0 = [t for e, t in ds.sample_index() if e == ds.episode_ids[0]]
    np.testing.assert_allclose(np.diff(ep0), 0.1)
    e = EpisodeStore(indexed_store).episode(ds.episode_ids[0])
    assert ep0[0] == pytest.approx(max(e.wrist.t[0], e.tactile.t[0]))
    assert ep0[-1] <= e.pose_t[-1] < ep0[-1] + 0.1
    assert len(ds) == len(times)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_images_are_never_from_the_future_and_audio_ends_at_t(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    store = EpisodeStore(indexed_store)
    checked = 0
    for i, (eid, t) in enumerate(ds.sample_index()):
        x = ds[i]
        ep = store.episode(eid)
        for name, stream in (("wrist", ep.wrist), ("tactile", ep.tactile)):
            got = x[name][:, 0, 0, 0].numpy().astype(int)  # the frame index of each history step (uint8 pixels)
            for k, tk in enumerate((t - 0.1, t)):
                assert stream.t[got[k]] <= t + 1e-12, "a frame from after the observation time"
                latest = int(np.searchsorted(stream.t, tk, side="right")) - 1
                assert got[k] == max(latest, 0), (name, t, k)  # the latest one at or before tk (or the first)
            checked += 1
        obs = observation_at(ep, t)
        last = int(np.floor((t - 0.002) * 16000 + 1e-9))
        assert round(float(obs.audio[-1]) * 32768) == last % 30000  # the window's last sample is the one at t
        assert obs.audio.shape == (8000,)
    assert checked > 50


def test_state_and_action_follow_the_documented_frames(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    ep = EpisodeStore(indexed_store).episode(ds.episode_ids[1])
    i = next(j for j, (e, _) in enumerate(ds.sample_index()) if e == ds.episode_ids[1]) + 5
    t = ds.sample_index()[i][1]
    x = ds[i]
    state = ds.normalizer.unnormalize("state", x["state"].numpy())
    action = ds.normalizer.unnormalize("action", x["action"].numpy())
    cur = interpolate_poses(ep.pose_t, ep.pose, [t])[0]
    w = float(np.interp(t, ep.gripper_t, ep.gripper_width))
    expected_state = state_vector(cur, w, ep.pose[0])
    np.testing.assert_allclose(state[1], expected_state, atol=1e-5)
    np.testing.assert_allclose(expected_state[:3], cur[:3, 3], atol=1e-6)
    np.testing.assert_allclose(expected_state[3:9], rot6d_from_matrix(cur[:3, :3]), atol=1e-6)
    np.testing.assert_allclose(expected_state[10:], rot6d_from_matrix(ep.pose[0, :3, :3].T @ cur[:3, :3]), atol=1e-6)
    fut_t = action_times(t)
    np.testing.assert_allclose(fut_t, t + np.arange(1, 17) / 10.0)  # action j is the pose at t + (j+1)/10
    fut = interpolate_poses(ep.pose_t, ep.pose, fut_t)
    targets, widths = chunk_to_targets(action, cur, w)
    np.testing.assert_allclose(targets, fut, atol=1e-4)
    np.testing.assert_allclose(widths, np.interp(fut_t, ep.gripper_t, ep.gripper_width), atol=1e-5)
    # translation is expressed in the CURRENT end-effector frame
    np.testing.assert_allclose(action[0, :3], cur[:3, :3].T @ (fut[0, :3, 3] - cur[:3, 3]), atol=1e-5)
    # past the end, the last pose repeats
    last = len(ds) - 1
    a_end = action_target(EpisodeStore(indexed_store).episode(ds.episode_ids[-1]), ds.sample_index()[last][1])
    np.testing.assert_allclose(a_end[-1], a_end[-2], atol=1e-6)


@settings(max_examples=100, deadline=None, derandomize=True, database=None)
@given(st.integers(0, 2**32 - 1))
def test_chunk_to_targets_inverts_action_chunk(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pose = make_pose(matrix_from_quat(rng.standard_normal(4)), rng.normal(0, 1, 3))
    fut = make_pose(matrix_from_quat(rng.standard_normal((16, 4))), rng.normal(0, 1, (16, 3)))
    w, fw = float(rng.uniform(0, 0.1)), rng.uniform(0, 0.1, 16)
    chunk = action_chunk(fut, fw, pose, w)
    assert chunk.shape == (16, 10) and chunk.dtype == np.float32
    targets, widths = chunk_to_targets(chunk, pose, w)
    np.testing.assert_allclose(targets, fut, atol=5e-5)  # float32 chunk
    np.testing.assert_allclose(widths, fw, atol=1e-6)
    # the same relative motion from another start pose gives the same chunk (workspace-frame independence)
    g = make_pose(matrix_from_quat(rng.standard_normal(4)), rng.normal(0, 1, 3))
    np.testing.assert_allclose(action_chunk(g[None] @ fut, fw, g @ pose, w), chunk, atol=5e-5)


def test_normalizer_round_trip_json_and_degenerate_dims() -> None:
    rng = np.random.default_rng(0)
    state = rng.normal(0, 2, (100, 16))
    state[:, 5] = 0.25  # constant dimension
    audio = rng.normal(-40, 7, (20, 3, 128, 48))
    norm = Normalizer.fit({"state": state, "action": rng.normal(0, 1, (300, 10))}, {"audio": audio})
    y = norm.normalize("state", state)
    assert y.min() >= -1 - 1e-9 and y.max() <= 1 + 1e-9
    np.testing.assert_allclose(y[:, 5], 0.0)
    np.testing.assert_allclose(y.min(axis=0)[np.arange(16) != 5], -1.0)
    np.testing.assert_allclose(norm.unnormalize("state", y), state, atol=1e-9)
    a = norm.normalize("audio", audio)
    np.testing.assert_allclose(a.mean(axis=(0, 2, 3)), 0.0, atol=1e-9)
    np.testing.assert_allclose(a.std(axis=(0, 2, 3)), 1.0, atol=1e-9)
    np.testing.assert_allclose(norm.unnormalize("audio", a), audio, atol=1e-9)
    tt = torch.tensor(state[:4], dtype=torch.float32)
    out = norm.normalize("state", tt)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), y[:4], atol=1e-5)
    np.testing.assert_allclose(norm.unnormalize("state", out).numpy(), state[:4], atol=1e-5)
    again = Normalizer.from_dict(json.loads(json.dumps(norm.to_dict())))
    np.testing.assert_array_equal(again.normalize("state", state), y)
    with pytest.raises(DatasetError, match="expected version 1"):
        Normalizer.from_dict({"version": 9})
    with pytest.raises(DatasetError, match="no statistics for 'image'"):
        norm.normalize("image", state)
    with pytest.raises(DatasetError, match="expected last dimension 16"):
        norm.normalize("state", state[:, :3])


def test_normalizer_is_cached_and_keyed(indexed_store: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    n1 = compute_normalizer(indexed_store, CFG)

    def cached() -> list[str]:
        stats: Any = zarr.open_group(str(indexed_store), mode="r")["stats"]
        return sorted(stats.group_keys())

    assert len(cached()) == 1
    calls = []
    original = Normalizer.fit

    def counting(*args: object, **kwargs: object) -> Normalizer:
        calls.append(1)
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Normalizer, "fit", staticmethod(counting))
    n2 = compute_normalizer(indexed_store, CFG)
    assert calls == [] and n2.to_dict() == n1.to_dict()  # from the cache
    ds = EpisodeDataset(indexed_store, CFG)
    assert calls == [] and ds.normalizer.to_dict() == n1.to_dict()
    ids = EpisodeStore(indexed_store).ids()
    compute_normalizer(indexed_store, CFG, ids[:2])  # other episodes: another key
    compute_normalizer(indexed_store, DatasetConfig(image_size=S, rate_hz=5.0))  # other config: another key
    assert len(calls) == 2 and len(cached()) == 3
    compute_normalizer(indexed_store, DatasetConfig(image_size=64))  # image size does not change the statistics
    assert len(calls) == 2
    # the same ids rewritten (a new store) do not reuse stale statistics
    with EpisodeStoreWriter(tmp_path / "other") as w:
        for i in range(3):
            w.add(_indexed_episode(i))
    assert dataset_mod._cache_key(EpisodeStore(tmp_path / "other"), CFG, ids) != dataset_mod._cache_key(
        EpisodeStore(indexed_store), CFG, ids
    )
    # the vectorised statistics agree with the per-sample features
    st_, ac_, times = dataset_mod._episode_state_action(EpisodeStore(indexed_store).episode(ids[0]), CFG)
    ep = EpisodeStore(indexed_store).episode(ids[0])
    for j in (0, 7, len(times) - 1):
        cur = interpolate_poses(ep.pose_t, ep.pose, [times[j]])[0]
        w_ = float(np.interp(times[j], ep.gripper_t, ep.gripper_width))
        np.testing.assert_allclose(st_[j], state_vector(cur, w_, ep.pose[0]), atol=1e-6)
        np.testing.assert_allclose(ac_[j * 16 : (j + 1) * 16], action_target(ep, times[j]), atol=1e-6)


def test_dataset_normalized_ranges(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    items = [ds[i] for i in range(0, len(ds), 2)]
    acts = torch.stack([x["action"] for x in items])
    states = torch.stack([x["state"] for x in items])
    assert float(acts.abs().max()) <= 1.0 + 1e-5 and float(states.abs().max()) <= 1.0 + 1e-5
    assert float(acts.abs().max()) > 0.9  # spans the range


def test_augmentation_only_in_train_mode(indexed_store: Path) -> None:
    aug = DatasetConfig(image_size=S, augment=AugmentConfig(enabled=True, color_jitter=0.3, crop_scale=0.8))
    norm = compute_normalizer(indexed_store, CFG)
    plain = EpisodeDataset(indexed_store, CFG, normalizer=norm)[7]
    evaluated = EpisodeDataset(indexed_store, aug, normalizer=norm, train=False)[7]
    off = EpisodeDataset(indexed_store, CFG, normalizer=norm, train=True)[7]
    for k in plain:
        assert torch.equal(plain[k], evaluated[k]), k
        assert torch.equal(plain[k], off[k]), k
    torch.manual_seed(0)
    trained = EpisodeDataset(indexed_store, aug, normalizer=norm, train=True)[7]
    assert not torch.equal(trained["audio"], plain["audio"])
    for k in ("state", "action", "t", "episode"):
        assert torch.equal(trained[k], plain[k]), k
    # images: indexed frames are flat, so check on a textured store
    synth = synth_store(indexed_store.parent / "wipe", kind="wipe", episodes=1, seconds=1.5, image_hw=(S, S))
    n2 = compute_normalizer(synth, CFG)
    a = EpisodeDataset(synth, CFG, normalizer=n2)[3]
    torch.manual_seed(1)
    b = EpisodeDataset(synth, aug, normalizer=n2, train=True)[3]
    assert not torch.equal(a["wrist"], b["wrist"]) and not torch.equal(a["tactile"], b["tactile"])
    assert b["wrist"].shape == a["wrist"].shape and b["wrist"].dtype == torch.uint8  # re-quantized after jitter
    # deterministic given torch's seed (the DataLoader seeds each worker)
    torch.manual_seed(1)
    c = EpisodeDataset(synth, aug, normalizer=n2, train=True)[3]
    assert all(torch.equal(b[k], c[k]) for k in b)


def test_policy_inputs_match_the_dataset(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    obs, _ = ds.raw(4)
    x = policy_inputs(obs, CFG, ds.normalizer)
    item = ds[4]
    for k in ("wrist", "tactile", "audio", "state"):
        np.testing.assert_array_equal(x[k], item[k].numpy())
    raw = model_inputs(obs, S)
    assert raw["state"].shape == (2, 16) and not np.array_equal(raw["state"], x["state"])


def test_modalities_subset_zero_fills(indexed_store: Path) -> None:
    cfg = DatasetConfig(image_size=S, modalities=("wrist", "state"))
    x = EpisodeDataset(indexed_store, cfg)[5]
    assert x["tactile"].shape == (2, 3, S, S) and float(x["tactile"].abs().sum()) == 0.0
    assert x["audio"].shape == (3, 128, 48) and float(x["audio"].abs().sum()) == 0.0
    assert float(x["wrist"].abs().sum()) > 0


def test_two_worker_loader_is_reproducible(indexed_store: Path) -> None:
    aug = DatasetConfig(image_size=S, augment=AugmentConfig(enabled=True))
    ds = EpisodeDataset(indexed_store, aug, train=True)
    pickle.loads(pickle.dumps(ds))  # workers get a pickled copy; zarr handles are reopened there
    ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._episodes[0].wrist._frames._handle is None and len(clone) == len(ds)  # no handle in the pickle

    def batches(seed: int) -> list[dict[str, torch.Tensor]]:
        loader = make_loader(ds, 8, shuffle=True, num_workers=2, seed=seed)
        assert loader.num_workers == 2 and loader.persistent_workers and loader.prefetch_factor == 2
        return [b for _, b in zip(range(4), loader, strict=False)]

    a, b, c = batches(3), batches(3), batches(4)
    for x, y in zip(a, b, strict=True):
        for k in x:
            assert torch.equal(x[k], y[k]), k
    assert not all(torch.equal(x["t"], y["t"]) for x, y in zip(a, c, strict=True))
    assert a[0]["wrist"].shape == (8, 2, 3, S, S)
    single = make_loader(ds, 4, shuffle=False, num_workers=0)
    assert single.num_workers == 0 and not single.persistent_workers
    with pytest.raises(ConfigError, match="shuffle=False with a sampler"):
        make_loader(ds, 4, shuffle=True, sampler=torch.utils.data.SequentialSampler(range(len(ds))))


def test_split_episodes(tmp_path: Path) -> None:
    with EpisodeStoreWriter(tmp_path / "s") as w:
        for i in range(10):
            w.add(_indexed_episode(i, seconds=1.0, scene=f"scene{i % 4}", label=str(i % 2)))
    store = EpisodeStore(tmp_path / "s")
    train, val = split_episodes(store, 0.3, seed=0)
    assert set(train) | set(val) == set(store.ids()) and not set(train) & set(val)
    scenes = {e: store.episode_attrs(e)["scene"] for e in store.ids()}
    assert not {scenes[e] for e in train} & {scenes[e] for e in val}  # no scene on both sides
    assert len(val) >= 2
    assert split_episodes(store, 0.3, seed=0) == (train, val)  # deterministic
    assert split_episodes(store, 0.0, seed=0) == (store.ids(), [])
    tr, va = split_episodes(store, 0.9, seed=1)
    assert tr and va  # at least one scene stays in training
    tr, va = split_episodes(store, 0.2, seed=0, by="episode")
    assert len(va) == 2 and len(tr) == 8
    with pytest.raises(ConfigError, match="val_fraction"):
        split_episodes(store, 1.0, seed=0)
    with pytest.raises(ConfigError, match="split by"):
        split_episodes(store, 0.2, seed=0, by="label")


def test_config_validation_and_errors(indexed_store: Path) -> None:
    with pytest.raises(ConfigError, match=r"data.modalities: expected distinct names .* got \['wrist', 'smell'\]"):
        DatasetConfig(modalities=("wrist", "smell"))
    with pytest.raises(ConfigError, match=r"data\.history: expected a positive integer, got 0"):
        DatasetConfig(history=0)
    with pytest.raises(ConfigError, match=r"data\.rate_hz"):
        DatasetConfig(rate_hz=-1.0)
    with pytest.raises(ConfigError, match=r"augment\.crop_scale"):
        AugmentConfig(crop_scale=0.1)
    assert DatasetConfig(augment={"enabled": True}).augment.enabled  # type: ignore[arg-type]
    with pytest.raises(DatasetError, match="episodes not in the store"):
        EpisodeDataset(indexed_store, CFG, episodes=["nope"])


def test_resize_contract() -> None:
    rng = np.random.default_rng(0)
    wide = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    out = resize_image(wide, 45)
    assert out.shape == (45, 45, 3) and out.dtype == np.uint8
    centre = wide[:, 35:125]  # the centred 90×90 square, then area-averaged 2×2
    np.testing.assert_allclose(out.astype(float), centre.reshape(45, 2, 45, 2, 3).mean(axis=(1, 3)), atol=0.51)
    tall = rng.integers(0, 256, (50, 20, 3), dtype=np.uint8)
    np.testing.assert_array_equal(resize_image(tall, 20), tall[15:35])
    assert resize_image(rng.integers(0, 256, (10, 10, 3), dtype=np.uint8), 40).shape == (40, 40, 3)
    with pytest.raises(DatasetError, match="expected \\(H, W, 3\\) uint8 RGB"):
        resize_image(wide.astype(np.float32), 10)


def test_samples_read_only_the_big_arrays(indexed_store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The small arrays are read once in __init__; per worker, each frame/audio array is opened once, then kept."""
    ds = EpisodeDataset(indexed_store, CFG)
    expected = [ds[i] for i in (0, 25, 50)]
    clone = pickle.loads(pickle.dumps(ds))  # what a worker gets

    def no_store(*args: object, **kwargs: object) -> None:
        raise AssertionError("a sample reopened the store or an episode")

    monkeypatch.setattr(EpisodeStore, "__init__", no_store)
    monkeypatch.setattr(EpisodeStore, "episode", no_store)
    opened: list[str] = []
    original = zarr.open_array

    def counting(path: str, **kwargs: object) -> object:
        opened.append(path)
        return original(path, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(zarr, "open_array", counting)
    for i in (0, 25, 50):
        for k, v in clone[i].items():
            assert torch.equal(v, expected[[0, 25, 50].index(i)][k]), k
    for i in range(len(clone)):
        clone[i]
    assert len(opened) == len(set(opened)) == 3 * 3  # wrist, tactile, audio of each of the 3 episodes, once


def test_sample_at_equals_observation_at_and_action_target(indexed_store: Path) -> None:
    ep = EpisodeStore(indexed_store).episode(1)
    for t in (0.3, 0.73, 1.96):
        obs, action = sample_at(ep, t)
        ref = observation_at(ep, t)
        np.testing.assert_array_equal(action, action_target(ep, t))
        for a, b in zip([*obs.wrist, *obs.tactile, *obs.poses], [*ref.wrist, *ref.tactile, *ref.poses], strict=True):
            np.testing.assert_array_equal(a, b)
        assert obs.widths == ref.widths
        np.testing.assert_array_equal(obs.audio, ref.audio)


def test_rot6d_dims_are_not_range_normalized(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    norm = ds.normalizer
    lo, hi = (np.asarray(v) for v in norm.minmax["state"])
    np.testing.assert_array_equal(lo[list(STATE_ROT6D_DIMS)], -1.0)
    np.testing.assert_array_equal(hi[list(STATE_ROT6D_DIMS)], 1.0)
    alo, ahi = (np.asarray(v) for v in norm.minmax["action"])
    np.testing.assert_array_equal(alo[list(ACTION_ROT6D_DIMS)], -1.0)
    np.testing.assert_array_equal(ahi[list(ACTION_ROT6D_DIMS)], 1.0)
    obs, action = ds.raw(9)
    raw_state = model_inputs(obs, S)["state"]
    x = ds[9]
    rot_s, rot_a = list(STATE_ROT6D_DIMS), list(ACTION_ROT6D_DIMS)
    np.testing.assert_allclose(x["state"].numpy()[:, rot_s], raw_state[:, rot_s], atol=1e-6)  # identity
    np.testing.assert_allclose(x["action"].numpy()[:, rot_a], action[:, rot_a], atol=1e-6)
    # positions and widths keep min/max -> [-1, 1]
    pos = [0, 1, 2, 9]
    states = np.stack([ds[i]["state"].numpy() for i in range(len(ds))])
    assert states[..., pos].min() >= -1 - 1e-5 and states[..., pos].max() <= 1 + 1e-5
    np.testing.assert_allclose(states[..., 0].max(), 1.0, atol=1e-5)  # the range is spanned
    with pytest.raises(DatasetError, match="fixed dims of 'state' expected in"):
        Normalizer.fit({"state": np.zeros((3, 4))}, {}, fixed={"state": [5]})


def test_stats_cache_keeps_the_zarr_hierarchy_clean_and_keys_the_features(
    indexed_store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    compute_normalizer(indexed_store, CFG)
    root = zarr.open_group(str(indexed_store), mode="r")
    names = [k for k, _ in root.members(max_depth=None)]  # pytest turns any ZarrUserWarning into an error
    assert "stats" in names and sum(n.startswith("stats/") for n in names) == 1
    root.tree()
    key = dataset_mod._cache_key(EpisodeStore(indexed_store), CFG, EpisodeStore(indexed_store).ids())
    entry = indexed_store / "stats" / key / "zarr.json"
    assert entry.is_file() and entry.stat().st_mode & 0o044 == 0o044  # readable by the group and others
    store = EpisodeStore(indexed_store)
    ids = store.ids()
    keys = {dataset_mod._cache_key(store, CFG, ids)}
    from polyumi.learning.data import audio as audio_mod
    from polyumi.learning.data import features as features_mod

    for mod, name, value in ((audio_mod, "LOG_FLOOR", 1e-8), (audio_mod, "F_MAX", 7000.0), (audio_mod, "DELTA_N", 3),
                             (features_mod, "FEATURES_VERSION", 99)):
        with monkeypatch.context() as m:
            m.setattr(mod, name, value)
            if name == "FEATURES_VERSION":
                m.setattr(dataset_mod, name, value)
            keys.add(dataset_mod._cache_key(store, CFG, ids))
    assert len(keys) == 5  # every feature constant changes the key
    # a damaged cache entry is recomputed, not trusted
    entry.write_text("{broken")
    assert compute_normalizer(indexed_store, CFG).to_dict() == EpisodeDataset(indexed_store, CFG).normalizer.to_dict()


def test_policy_inputs_keep_images_uint8(indexed_store: Path) -> None:
    ds = EpisodeDataset(indexed_store, CFG)
    obs, _ = ds.raw(3)
    x = policy_inputs(obs, CFG, ds.normalizer)
    assert x["wrist"].dtype == x["tactile"].dtype == np.uint8 and x["wrist"].shape == (2, 3, S, S)
    assert x["audio"].dtype == x["state"].dtype == np.float32
    raw = model_inputs(obs, S, modalities=("state",))
    assert raw["wrist"].dtype == np.uint8 and not raw["wrist"].any()  # zero-filled, same dtype
    batch = next(iter(make_loader(ds, 4, shuffle=False, num_workers=0)))
    assert batch["wrist"].dtype == torch.uint8 and batch["wrist"].shape == (4, 2, 3, S, S)


def test_frames_stored_at_the_training_size_are_not_resampled(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cv2

    big = _indexed_episode(0)
    frames = np.random.default_rng(0).integers(0, 256, (big.wrist.frames.shape[0], 48, 64, 3), dtype=np.uint8)
    ep = EpisodeData(**{**{k: getattr(big, k) for k in ("tactile", "audio", "pose", "gripper", "meta")},
                        "wrist": ImageStream(frames, big.wrist.t)})
    with EpisodeStoreWriter(tmp_path / "s", image_size=S) as w:
        w.add(ep)
    ds = EpisodeDataset(tmp_path / "s", CFG)

    def no_resample(*args: object, **kwargs: object) -> None:
        raise AssertionError("the Dataset resampled a frame stored at the training size")

    monkeypatch.setattr(cv2, "resize", no_resample)
    x = ds[10]
    obs, _ = ds.raw(10)
    np.testing.assert_array_equal(x["wrist"].numpy(), np.stack([f.transpose(2, 0, 1) for f in obs.wrist]))
    idx = EpisodeStore(tmp_path / "s").episode(0).wrist.index_at([ds.sample_index()[10][1]])[0]
    monkeypatch.undo()
    np.testing.assert_array_equal(x["wrist"].numpy()[1], resize_image(frames[idx], S).transpose(2, 0, 1))
