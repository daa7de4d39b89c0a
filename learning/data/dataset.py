"""The training Dataset over an episode store, its cached normalizer, the episode split and the DataLoader.

A sample is the observation at a time t on the 10 Hz grid of one episode plus the demonstrated action chunk
after t, built by ``polyumi.learning.data.features`` (the same code deployment uses). docs/dataset.md has the
details: sampling grid, the never-a-future-frame rule, padding, normalization cache and augmentation.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from polyumi.learning.data import audio as audio_features
from polyumi.learning.data.audio import AUDIO_WINDOW_S, log_mel
from polyumi.learning.data.augment import AugmentConfig, augment_audio, augment_images
from polyumi.learning.data.features import (
    ACTION_DIM,
    ACTION_ROT6D_DIMS,
    FEATURES_VERSION,
    MODALITIES,
    STATE_DIM,
    STATE_ROT6D_DIMS,
    RawObservation,
    action_chunk,
    model_inputs,
    resize_image,
    sample_at,
    state_vector,
)
from polyumi.learning.data.normalize import MIN_RANGE, MIN_STD, NORMALIZER_VERSION, Normalizer
from polyumi.learning.errors import ConfigError, DatasetError
from polyumi.learning.geometry import interpolate_poses
from polyumi.learning.store.reader import Episode, EpisodeStore

logger = logging.getLogger(__name__)

#: At most this many audio windows (evenly spread over all samples) go into the audio mean/std.
AUDIO_STATS_WINDOWS = 2048
#: The zarr group (in the store's hierarchy) whose sub-groups ``<key>`` hold cached normalizers as attrs.
STATS_GROUP = "stats"
#: Batches each DataLoader worker prepares ahead (x workers x batch bytes sit in shared memory).
PREFETCH_FACTOR = 2


@dataclass
class DatasetConfig:
    """How samples are made (C composes it into TrainConfig.data).

    ``modalities`` lists the inputs to load; the others are zero-filled with the same shapes (saves IO and
    compute for policies that ignore them, e.g. DP without touch or the tactile/audio classifier).
    """

    image_size: int = 224
    history: int = 2
    rate_hz: float = 10.0
    action_horizon: int = 16
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    modalities: tuple[str, ...] = MODALITIES

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig(**self.augment)
        if not isinstance(self.augment, AugmentConfig):
            raise ConfigError(f"data.augment: expected AugmentConfig or a dict, got {type(self.augment).__name__}")
        for name in ("image_size", "history", "action_horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"data.{name}: expected a positive integer, got {v!r}")
        if self.image_size < 16:
            raise ConfigError(f"data.image_size: expected >= 16 pixels, got {self.image_size}")
        if isinstance(self.rate_hz, bool) or not isinstance(self.rate_hz, (int, float)) or not 0 < self.rate_hz <= 1000:
            raise ConfigError(f"data.rate_hz: expected a rate in (0, 1000] Hz, got {self.rate_hz!r}")
        self.rate_hz = float(self.rate_hz)
        mods: Any = self.modalities
        if isinstance(mods, str):
            raise ConfigError(f"data.modalities: expected a list of names, got the string {mods!r}")
        self.modalities = tuple(mods)
        bad = [m for m in self.modalities if m not in MODALITIES]
        if bad or not self.modalities or len(set(self.modalities)) != len(self.modalities):
            raise ConfigError(
                f"data.modalities: expected distinct names from {list(MODALITIES)}, got {list(self.modalities)}"
            )


def policy_inputs(obs: RawObservation, config: DatasetConfig, normalizer: Normalizer) -> dict[str, np.ndarray]:
    """Raw observation → the model's inputs exactly as training saw them (no batch dim): wrist/tactile
    (H, 3, S, S) uint8, audio (3, 128, 48) and state (H, 16) float32 normalized; unused modalities zero-filled.

    EpisodeDataset.__getitem__ (without augmentation) and load_policy both call this, so there is no skew. Keep the
    images uint8 up to the model (it divides by 255 on its device).
    """
    x = model_inputs(obs, config.image_size, config.modalities)
    for key in ("audio", "state"):
        if key in config.modalities:
            x[key] = normalizer.normalize(key, x[key]).astype(np.float32)
    out: dict[str, np.ndarray] = {}
    for k, v in x.items():
        out[k] = np.ascontiguousarray(v, dtype=np.uint8 if k in ("wrist", "tactile") else np.float32)
    return out


def sample_times(ep: Episode, rate_hz: float) -> npt.NDArray[np.float64]:
    """The episode's sample grid: from the first time every camera has a frame, every 1/rate, to the last pose."""
    t0 = max(float(ep.wrist.t[0]), float(ep.tactile.t[0]), 0.0)
    t1 = float(ep.pose_t[-1])
    if t1 < t0:
        return np.zeros(0, dtype=np.float64)
    n = math.floor((t1 - t0) * rate_hz + 1e-9) + 1
    return t0 + np.arange(n, dtype=np.float64) / rate_hz


class EpisodeDataset(Dataset[dict[str, torch.Tensor]]):
    """Samples every 1/rate_hz of every (chosen) episode; items are dicts of tensors (see docs/dataset.md).

    ``__init__`` opens every episode once and keeps its small arrays (timestamps, poses, widths: a few hundred KB
    per minute of episode) in memory; the Dataset pickles with them, and without zarr handles, to DataLoader
    workers (under fork they are shared copy-on-write). Each worker opens only the big frame/audio arrays, once
    per episode, on first use, and keeps the handles: a sample costs its data reads and nothing else.
    """

    def __init__(
        self,
        store: Path | str,
        config: DatasetConfig,
        *,
        episodes: Sequence[str] | None = None,
        normalizer: Normalizer | None = None,
        train: bool = False,
    ) -> None:
        if not isinstance(config, DatasetConfig):
            raise ConfigError(f"dataset config: expected DatasetConfig, got {type(config).__name__}")
        self.store_path = Path(store)
        self.config = config
        self.train = bool(train)
        st = EpisodeStore(self.store_path)
        all_ids = st.ids()
        if episodes is None:
            self.episode_ids = all_ids
        else:
            known = set(all_ids)
            missing = [e for e in episodes if e not in known]
            if missing:
                raise DatasetError(f"{self.store_path}: episodes not in the store (or incomplete): {missing[:5]}")
            self.episode_ids = list(episodes)
        if not self.episode_ids:
            raise DatasetError(f"{self.store_path}: no complete episodes to sample from")
        self._episodes: list[Episode] = [st.episode(eid) for eid in self.episode_ids]
        ep_index: list[npt.NDArray[np.int32]] = []
        ep_times: list[npt.NDArray[np.float64]] = []
        for k, ep in enumerate(self._episodes):
            times = sample_times(ep, config.rate_hz)
            if times.size == 0:
                logger.warning("%s: episode %s is too short to give a sample; skipped", self.store_path, ep.id)
            ep_index.append(np.full(times.size, k, dtype=np.int32))
            ep_times.append(times)
        self._ep = np.concatenate(ep_index)
        self._t = np.concatenate(ep_times)
        if self._t.size == 0:
            raise DatasetError(f"{self.store_path}: the episodes give no samples at {config.rate_hz} Hz")
        self.normalizer = (
            normalizer
            if normalizer is not None
            else _compute_normalizer(st, config, self.episode_ids, {ep.id: ep for ep in self._episodes})
        )

    def __len__(self) -> int:
        return int(self._t.size)

    def sample_index(self) -> list[tuple[str, float]]:
        """(episode id, time) of every sample, in item order."""
        return [(self.episode_ids[int(k)], float(t)) for k, t in zip(self._ep, self._t, strict=True)]

    def raw(self, i: int) -> tuple[RawObservation, npt.NDArray[np.float32]]:
        """Sample i before normalization and augmentation: the raw observation and the (K, 10) action chunk."""
        ep = self._episodes[int(self._ep[i])]
        cfg = self.config
        return sample_at(ep, float(self._t[i]), cfg.history, cfg.rate_hz, cfg.action_horizon, cfg.modalities)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample index {i} out of range [0, {n})")
        i %= n
        cfg = self.config
        obs, action = self.raw(i)
        aug = cfg.augment if (self.train and cfg.augment.enabled) else None
        if aug is not None:
            # One draw from torch's per-worker generator (seeded by the DataLoader) makes the sample's RNG:
            # the same loader seed gives the same augmentations, and every epoch draws new ones.
            rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
            for name in ("wrist", "tactile"):
                if name in cfg.modalities:
                    frames = np.stack([resize_image(f, cfg.image_size) for f in getattr(obs, name)])
                    setattr(obs, name, list(augment_images(frames, aug, rng)))  # float inside, uint8 out
            if "audio" in cfg.modalities:
                obs.audio = augment_audio(np.asarray(obs.audio, dtype=np.float32), aug, rng)
        out = {k: torch.from_numpy(v) for k, v in policy_inputs(obs, cfg, self.normalizer).items()}
        out["action"] = torch.from_numpy(self.normalizer.normalize("action", action).astype(np.float32))
        out["episode"] = torch.tensor(int(self._ep[i]), dtype=torch.int64)
        out["t"] = torch.tensor(float(self._t[i]), dtype=torch.float32)
        return out


def _cache_key(store: EpisodeStore, config: DatasetConfig, episodes: Sequence[str]) -> str:
    """Changes when the episode set (ids, and each write's uid), the sampling config, or any feature or
    normalizer definition changes (FEATURES_VERSION plus the constants themselves)."""
    a = audio_features
    desc = {
        "features_version": FEATURES_VERSION,
        "normalizer_version": NORMALIZER_VERSION,
        "episodes": sorted((e, str(store.episode_attrs(e).get("uid", ""))) for e in episodes),
        "rate_hz": config.rate_hz,
        "history": config.history,
        "action_horizon": config.action_horizon,
        "audio": [a.AUDIO_RATE, a.AUDIO_WINDOW_S, a.AUDIO_SAMPLES, a.N_MELS, a.WIN_LENGTH, a.HOP_LENGTH, a.N_FFT,
                  a.N_FRAMES, a.F_MIN, a.F_MAX, a.LOG_FLOOR, a.DELTA_N, a.USED_SAMPLES],
        "dims": [STATE_DIM, ACTION_DIM, list(STATE_ROT6D_DIMS), list(ACTION_ROT6D_DIMS), MIN_RANGE, MIN_STD],
        "audio_windows": AUDIO_STATS_WINDOWS,
    }
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]


def _episode_state_action(
    ep: Episode, config: DatasetConfig
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float64]]:
    """States (n*H, 16) at every history time of every sample (the first n at the sample times themselves),
    action chunks (n*K, 10) at every sample time, and the sample times (n,): the batched feature functions."""
    times = sample_times(ep, config.rate_hz)
    if times.size == 0:
        return np.zeros((0, STATE_DIM), np.float32), np.zeros((0, ACTION_DIM), np.float32), times
    state_t = (times[None, :] - np.arange(config.history)[:, None] / config.rate_hz).reshape(-1)
    k = config.action_horizon
    fut_t = (times[:, None] + (np.arange(k) + 1.0)[None, :] / config.rate_hz).reshape(-1)
    all_t = np.concatenate([state_t, fut_t])
    poses = interpolate_poses(ep.pose_t, ep.pose, all_t)
    widths = np.interp(all_t, ep.gripper_t, ep.gripper_width.astype(np.float64))
    m = state_t.size
    states = state_vector(poses[:m], widths[:m], ep.pose[0])
    cur, w = poses[: times.size], widths[: times.size]
    fut = poses[m:].reshape(times.size, k, 4, 4)
    fw = widths[m:].reshape(times.size, k)
    actions = action_chunk(fut, fw, cur, w).reshape(-1, ACTION_DIM)
    return states, actions, times


def compute_normalizer(
    store: Path | str, config: DatasetConfig, episodes: Sequence[str] | None = None
) -> Normalizer:
    """Statistics over the given (training) episodes, computed once and cached in the store as the attrs of the
    zarr group ``stats/<key>`` (part of the hierarchy, so zarr's own listing stays clean).

    State/action min/max use every sample (rot6d dims fixed at [-1, 1]: identity); the audio mean/std uses at
    most AUDIO_STATS_WINDOWS windows spread evenly over the samples. A read-only store is fine: the statistics
    are then recomputed each time (warned).
    """
    st = EpisodeStore(store)
    ids = st.ids() if episodes is None else list(episodes)
    return _compute_normalizer(st, config, ids, {})


def _compute_normalizer(
    st: EpisodeStore, config: DatasetConfig, ids: Sequence[str], opened: Mapping[str, Episode]
) -> Normalizer:
    if not ids:
        raise DatasetError(f"{st.path}: no episodes to compute normalization statistics from")
    key = _cache_key(st, config, ids)
    cached = _read_cached(st.path, key)
    if cached is not None:
        return cached
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    audio_refs: list[tuple[str, float]] = []
    eps: dict[str, Episode] = {}
    for eid in ids:
        eps[eid] = opened[eid] if eid in opened else st.episode(eid)
        s, a, times = _episode_state_action(eps[eid], config)
        states.append(s)
        actions.append(a)
        audio_refs.extend((eid, float(t)) for t in times)
    if not audio_refs:
        raise DatasetError(f"{st.path}: the episodes give no samples at {config.rate_hz} Hz")
    pick = np.unique(np.linspace(0, len(audio_refs) - 1, min(AUDIO_STATS_WINDOWS, len(audio_refs))).round().astype(int))
    mels = []
    for j in pick:
        eid, t = audio_refs[int(j)]
        mels.append(log_mel(eps[eid].audio.window(t, AUDIO_WINDOW_S)))
    norm = Normalizer.fit(
        {"state": np.concatenate(states), "action": np.concatenate(actions)},
        {"audio": np.stack(mels)},
        fixed={"state": STATE_ROT6D_DIMS, "action": ACTION_ROT6D_DIMS},
    )
    _write_cached(st.path, key, norm)
    return norm


def _read_cached(path: Path, key: str) -> Normalizer | None:
    if not (path / STATS_GROUP / key / "zarr.json").exists():
        return None
    try:
        import zarr

        group = zarr.open_group(str(path / STATS_GROUP / key), mode="r", zarr_format=3)
        norm = Normalizer.from_dict(dict(group.attrs))
    except Exception as exc:  # a damaged or older cache entry is recomputed, never trusted
        logger.warning("ignoring unreadable normalizer cache %s/%s/%s: %s", path, STATS_GROUP, key, exc)
        return None
    logger.debug("normalizer from cache %s/%s/%s", path, STATS_GROUP, key)
    return norm


def _write_cached(path: Path, key: str, norm: Normalizer) -> None:
    """Create ``stats/<key>`` with the statistics as attrs: one atomic zarr.json write (zarr's LocalStore writes a
    temporary file and moves it); the same key always holds the same statistics, so a concurrent writer's copy
    is as good as ours."""
    try:
        import zarr

        root = zarr.open_group(str(path), mode="r+", zarr_format=3)
        stats = root.require_group(STATS_GROUP)
        if key not in stats:
            stats.create_group(key, attributes=norm.to_dict())
    except Exception as exc:
        if (path / STATS_GROUP / key / "zarr.json").exists():
            return  # another process wrote it first
        logger.warning("could not cache normalizer statistics in %s (recomputed next time): %s", path, exc)


def split_episodes(
    store: EpisodeStore, val_fraction: float, seed: int, by: str = "scene"
) -> tuple[list[str], list[str]]:
    """(train ids, val ids). ``by="scene"``: whole scenes go to one side (episodes without a scene count as their
    own scene), so validation measures generalisation to unseen scenes; ``by="episode"``: per episode.

    Groups are shuffled with ``seed`` and interleaved across labels (when episodes carry labels) before the
    validation share is taken from the front, so every class tends to appear in validation. val_fraction 0 gives
    no validation set; otherwise at least one group goes to validation and at least one stays in training.
    """
    if by not in ("scene", "episode"):
        raise ConfigError(f"split by: expected 'scene' or 'episode', got {by!r}")
    if not 0.0 <= val_fraction < 1.0:
        raise ConfigError(f"val_fraction: expected a fraction in [0, 1), got {val_fraction}")
    ids = store.ids()
    if val_fraction == 0.0 or len(ids) < 2:
        return ids, []
    groups: dict[str, list[str]] = {}
    labels: dict[str, str] = {}
    for eid in ids:
        attrs = store.episode_attrs(eid)
        scene = attrs.get("scene") if by == "scene" else None
        g = f"scene:{scene}" if scene is not None else f"episode:{eid}"
        groups.setdefault(g, []).append(eid)
        labels.setdefault(g, str(attrs.get("label")))
    if len(groups) < 2:
        raise DatasetError(f"{store.path}: cannot split one scene into train and validation (use by='episode')")
    rng = random.Random(seed)
    names = sorted(groups)
    rng.shuffle(names)
    by_label: dict[str, list[str]] = {}
    for g in names:
        by_label.setdefault(labels[g], []).append(g)
    order: list[str] = []
    queues = [by_label[k] for k in sorted(by_label)]
    while any(queues):
        for q in queues:
            if q:
                order.append(q.pop(0))
    target = val_fraction * len(ids)
    val: list[str] = []
    for g in order[:-1]:
        if len(val) >= target:
            break
        val.extend(groups[g])
    val_set = set(val)
    return [e for e in ids if e not in val_set], sorted(val_set)


def _worker_init(worker_id: int) -> None:
    """Seed numpy and random from the worker's torch seed, and keep each worker on one thread."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)  # libraries that use numpy's global RNG get a per-worker seed too
    random.seed(seed)
    torch.set_num_threads(1)  # inside the worker process only: two workers must not fight over the cores


def make_loader(
    dataset: Dataset[dict[str, torch.Tensor]],
    batch_size: int,
    *,
    shuffle: bool,
    num_workers: int = 2,
    seed: int = 0,
    sampler: Sampler[int] | None = None,
    drop_last: bool = False,
) -> DataLoader[dict[str, torch.Tensor]]:
    """A DataLoader that keeps ``num_workers`` cores decoding (persistent workers, PREFETCH_FACTOR = 2 batches
    ahead each), pins memory when CUDA is present, and is reproducible: the same seed gives the same order and
    augmentations. Images travel as uint8 (a 224² batch of 64 is ~39 MB), so /dev/shm and pinning stay small.
    """
    if batch_size < 1:
        raise ConfigError(f"batch_size: expected a positive integer, got {batch_size}")
    if num_workers < 0:
        raise ConfigError(f"num_workers: expected >= 0, got {num_workers}")
    if sampler is not None and shuffle:
        raise ConfigError("make_loader: pass shuffle=False with a sampler (the sampler decides the order)")
    gen = torch.Generator()
    gen.manual_seed(int(seed))
    extra: dict[str, Any] = {}
    if num_workers > 0:
        extra = {"persistent_workers": True, "prefetch_factor": PREFETCH_FACTOR, "worker_init_fn": _worker_init}
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle if sampler is None else False,
        sampler=sampler,
        num_workers=num_workers,
        pin_memory=torch.cuda.is_available(),
        drop_last=drop_last,
        generator=gen,
        **extra,
    )

