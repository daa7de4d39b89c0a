"""Object-property classification (the paper's tactile shape and object-in-box experiments) on an episode store.

Per selected modality a CNN encoder from ``polyumi.learning.models.encoders`` (ResNet-18 for the wrist and tactile
images, AudioCNN for the log-mel window), global average pooled and layer-normalized, concatenated, then an MLP
head predicting ``meta.label``. Inputs are built with the ONE feature contract of ``polyumi.learning.data.features``
(``resize_image``, ``log_mel``), so a classifier sees exactly what a policy would.

Splits are by scene (``meta.scene``): no scene appears in two splits; test (and validation) scenes are drawn per
class, so every class is held out alike. Each seed re-initializes the model and the shuffling on the SAME split;
the checkpoint with the best validation accuracy is the one tested (the final epoch when there is no validation
split). The test split is never used for selection. docs/classification.md has the details and the paper mapping.

Usage (Python):
    from polyumi.learning.classify import ClassifierConfig, train_classifier
    report = train_classifier(ClassifierConfig(dataset="data/objects", out="runs/cls", modalities=("tactile",)))
    print(report.accuracy_mean, report.accuracy_std)
"""

from __future__ import annotations

import io
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from polyumi.learning.data.augment import AugmentConfig, augment_images
from polyumi.learning.data.features import AUDIO_WINDOW_S, N_FRAMES, N_MELS, log_mel, resize_image
from polyumi.learning.data.normalize import Normalizer
from polyumi.learning.errors import ConfigError, DatasetError, LearningError, StoreError
from polyumi.learning.models.encoders import AudioCNN, ResNet18
from polyumi.learning.store.reader import Episode, EpisodeStore
from polyumi.learning.train.checkpoint import atomic_write_bytes, atomic_write_text
from polyumi.learning.train.schedule import make_scheduler

logger = logging.getLogger(__name__)

MODALITIES: tuple[str, ...] = ("tactile", "audio", "wrist")
IMAGE_MODALITIES: tuple[str, ...] = ("tactile", "wrist")
UNITS: tuple[str, ...] = ("frame", "episode")
DEFAULT_TEST_FRACTION = 0.25  # 27 scenes -> 7 test scenes, the paper's tactile shape split
DEFAULT_VAL_FRACTION = 0.2  # of the scenes left after the test split
PHASES: tuple[str, ...] = ("grasp", "all")
GRASP_MIN_RANGE_M = 0.005  # a gripper whose width varies less than this is taken as holding throughout
AUDIO_GAIN_DB = 6.0  # augmentation: a random gain is a constant shift of the log-mel channel (deltas unchanged)
WARMUP_FRACTION = 0.05  # of all optimizer steps: linear warm-up, then cosine decay to 0


@dataclass(frozen=True)
class Preset:
    """The size-dependent settings a preset fills in (each may be overridden in ClassifierConfig)."""

    epochs: int
    image_size: int
    width: int
    hidden: int
    samples_per_episode: int
    batch_size: int
    lr: float


PRESETS: dict[str, Preset] = {
    # The paper: 120 epochs, 224x224 images, ~20 samples per scene.
    "full": Preset(epochs=120, image_size=224, width=64, hidden=256, samples_per_episode=20, batch_size=32, lr=1e-3),
    # CPU seconds: tests and trying things out.
    "tiny": Preset(epochs=16, image_size=32, width=16, hidden=32, samples_per_episode=6, batch_size=16, lr=3e-3),
}


def _err(key: str, expected: str, got: Any) -> ConfigError:
    return ConfigError(f"{key}: expected {expected}, got {got!r}")


@dataclass
class ClassifierConfig:
    """What `polyumi train-classifier` trains; validated on construction, preset fields filled in.

    modalities: any of tactile, audio, wrist (each gets its own encoder; features are concatenated).
    unit: "frame" predicts from one sample (a tactile image / wrist image / 0.5 s audio window at one time);
        "episode" averages the logits of an episode's samples into one prediction per episode.
    phase: "grasp" samples while the gripper is closed (see sample_times); "all" over the whole episode.
    test_scenes / test_fraction: scenes per class held out for testing (at most one of them; default 0.25).
    val_scenes / val_fraction: scenes per class, from those left, for checkpoint selection (default 0.2; 0 = none,
        then the final epoch is tested).
    split_seed: fixes the split; seeds: one training run per seed on that split.
    epochs, image_size, width (encoder stem channels, a multiple of 8), hidden (MLP), samples_per_episode,
        batch_size, lr (AdamW, cosine decay after a 5 % warm-up): None = the preset's value.
    """

    dataset: Path | str
    out: Path | str | None = None
    modalities: tuple[str, ...] = MODALITIES
    unit: str = "frame"
    phase: str = "grasp"
    seeds: tuple[int, ...] = (0, 1, 2)
    preset: str = "full"
    epochs: int | None = None
    image_size: int | None = None
    width: int | None = None
    hidden: int | None = None
    samples_per_episode: int | None = None
    batch_size: int | None = None
    test_scenes: int | None = None
    test_fraction: float | None = None
    val_scenes: int | None = None
    val_fraction: float | None = None
    split_seed: int = 0
    lr: float | None = None
    weight_decay: float = 1e-4
    dropout: float = 0.2
    augment: bool = False
    device: str = "auto"
    save_checkpoints: bool = True

    def __post_init__(self) -> None:
        self.dataset = Path(self.dataset)
        if self.out is not None:
            self.out = Path(self.out)
        mods: Any = self.modalities
        if isinstance(mods, str):  # "tactile,audio" as on the command line
            mods = [m.strip() for m in mods.split(",") if m.strip()]
        self.modalities = tuple(mods)
        if not self.modalities:
            raise _err("modalities", f"one or more of {', '.join(MODALITIES)}", "")
        for m in self.modalities:
            if m not in MODALITIES:
                raise ConfigError(
                    f"modalities: expected a subset of {', '.join(MODALITIES)}, got unknown modality {m!r}"
                )
        if len(set(self.modalities)) != len(self.modalities):
            raise _err("modalities", "each modality once", ",".join(self.modalities))
        if self.unit not in UNITS:
            raise _err("unit", " or ".join(UNITS), self.unit)
        if self.phase not in PHASES:
            raise _err("phase", " or ".join(PHASES), self.phase)
        self.seeds = tuple(self.seeds)
        if not self.seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in self.seeds):
            raise _err("seeds", "one or more integers", self.seeds)
        if len(set(self.seeds)) != len(self.seeds):
            raise _err("seeds", "distinct integers", self.seeds)
        if self.preset not in PRESETS:
            raise _err("preset", " or ".join(PRESETS), self.preset)
        base = PRESETS[self.preset]
        for f in fields(Preset):
            if getattr(self, f.name) is None:
                setattr(self, f.name, getattr(base, f.name))
            v = getattr(self, f.name)
            if f.name == "lr":
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                    raise _err("lr", "a positive learning rate", v)
            elif not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise _err(f.name, "a positive integer", v)
        if self.image_size is not None and self.image_size < 32:
            raise _err("image_size", "at least 32 (the image encoder has stride 32)", self.image_size)
        if self.width is not None and self.width % 8:
            raise _err("width", "a positive multiple of 8", self.width)
        for name in ("split_seed", "test_scenes", "val_scenes"):
            v = getattr(self, name)
            if isinstance(v, bool) or (v is not None and not isinstance(v, int)):
                raise _err(name, "an integer", v)
        for name in ("test_fraction", "val_fraction", "weight_decay", "dropout"):
            v = getattr(self, name)
            if isinstance(v, bool) or (v is not None and not isinstance(v, (int, float))):
                raise _err(name, "a number", v)
        for name in ("augment", "save_checkpoints"):
            if not isinstance(getattr(self, name), bool):
                raise _err(name, "true or false", getattr(self, name))
        if not isinstance(self.device, str):
            raise _err("device", "auto, cpu, cuda or cuda:N", self.device)
        if self.test_scenes is not None and self.test_fraction is not None:
            raise ConfigError(f"test_scenes / test_fraction: expected at most one, got both "
                              f"({self.test_scenes} and {self.test_fraction})")
        if self.test_scenes is not None and self.test_scenes < 1:
            raise _err("test_scenes", "a positive integer (scenes per class)", self.test_scenes)
        if self.test_fraction is not None and not 0.0 < float(self.test_fraction) < 1.0:
            raise _err("test_fraction", "a fraction in (0, 1)", self.test_fraction)
        if self.val_scenes is not None and self.val_fraction is not None:
            raise ConfigError(f"val_scenes / val_fraction: expected at most one, got both "
                              f"({self.val_scenes} and {self.val_fraction})")
        if self.val_scenes is not None and self.val_scenes < 0:
            raise _err("val_scenes", "a non-negative integer (scenes per class)", self.val_scenes)
        if self.val_fraction is not None and not 0.0 <= float(self.val_fraction) < 1.0:
            raise _err("val_fraction", "a fraction in [0, 1)", self.val_fraction)
        if not math.isfinite(self.weight_decay) or self.weight_decay < 0:
            raise _err("weight_decay", "a non-negative number", self.weight_decay)
        if not 0.0 <= self.dropout < 1.0:
            raise _err("dropout", "a probability in [0, 1)", self.dropout)
        if not (self.device in {"auto", "cpu"} or self.device.startswith("cuda")):
            raise _err("device", "auto, cpu, cuda or cuda:N", self.device)

    @property
    def hyper(self) -> Preset:
        """The resolved size settings (typed; the preset's values where not overridden)."""
        return Preset(epochs=int(self.epochs or 0), image_size=int(self.image_size or 0), width=int(self.width or 0),
                      hidden=int(self.hidden or 0), samples_per_episode=int(self.samples_per_episode or 0),
                      batch_size=int(self.batch_size or 0), lr=float(self.lr or 0.0))

    def to_dict(self) -> dict[str, Any]:
        """The resolved config, JSON-ready (saved as DIR/config.json)."""
        d = asdict(self)
        d["dataset"] = str(self.dataset)
        d["out"] = None if self.out is None else str(self.out)
        d["modalities"] = list(self.modalities)
        d["seeds"] = list(self.seeds)
        return d


# ---------------------------------------------------------------------------------------------------------------
# Scene-level split


@dataclass
class SceneSplit:
    """Episode ids per split, and the scenes of each class in each split (no scene is in two splits)."""

    train: list[str]
    val: list[str]
    test: list[str]
    scenes: dict[str, dict[str, list[str]]]  # split -> class -> scenes

    def to_dict(self) -> dict[str, Any]:
        return {"episodes": {"train": self.train, "val": self.val, "test": self.test}, "scenes": self.scenes}


def _round_half_up(x: float) -> int:
    return math.floor(x + 0.5)


def split_scenes(
    episodes: Sequence[tuple[str, str, str]],
    *,
    test_scenes: int | None = None,
    test_fraction: float | None = None,
    val_scenes: int | None = None,
    val_fraction: float | None = None,
    seed: int = 0,
) -> SceneSplit:
    """Split (episode id, label, scene) triples by scene, stratified per class: a scene goes WHOLE to one split.

    Per class c with n_c scenes (scenes holding at least one episode of c) the targets are ``test_scenes`` (or
    ``max(1, round(test_fraction * n_c))``, default fraction 0.25) test scenes and, of the rest, ``val_scenes``
    (or ``round(val_fraction * rest)``, default 0.2) validation scenes; at least one training scene must remain,
    else DatasetError. Scenes are visited in a seeded shuffle and a scene joins the test (then validation) split
    while one of its classes is short of its target. With one class per scene (the paper's 27 scenes per class)
    this draws exactly the targets per class; with scenes that hold every class (one background, all objects)
    it draws whole scenes, so no background is seen in training and testing.
    """
    scene_classes: dict[str, set[str]] = {}
    scene_episodes: dict[str, list[str]] = {}
    for eid, label, scene in episodes:
        scene_classes.setdefault(scene, set()).add(label)
        scene_episodes.setdefault(scene, []).append(eid)
    classes = sorted({label for _, label, _ in episodes})
    n_scenes = {c: sum(c in cs for cs in scene_classes.values()) for c in classes}
    tf = DEFAULT_TEST_FRACTION if test_scenes is None and test_fraction is None else test_fraction
    vf = DEFAULT_VAL_FRACTION if val_scenes is None and val_fraction is None else val_fraction
    n_test = {c: test_scenes if test_scenes is not None else max(1, _round_half_up(float(tf or 0.0) * n))
              for c, n in n_scenes.items()}
    n_val = {c: val_scenes if val_scenes is not None else _round_half_up(float(vf or 0.0) * max(n - n_test[c], 0))
             for c, n in n_scenes.items()}

    def too_few(c: str, have: int) -> DatasetError:
        return DatasetError(
            f"class {c!r} has {n_scenes[c]} scene(s): the split needs {n_test[c]} test + {n_val[c]} validation + "
            f"at least 1 training scene (it got {have}); record more scenes of it or lower "
            f"--test-scenes/--test-fraction (or --val-scenes/--val-fraction)"
        )

    for c in classes:
        if n_scenes[c] - n_test[c] - n_val[c] < 1:
            raise too_few(c, max(0, n_scenes[c] - n_test[c] - n_val[c]))
    names = sorted(scene_classes)
    order = [names[i] for i in np.random.default_rng(seed).permutation(len(names))]
    assigned: dict[str, str] = {}
    for split_name, target in (("test", n_test), ("val", n_val)):
        have = dict.fromkeys(classes, 0)
        for scene in order:
            if scene in assigned:
                continue
            if any(have[c] < target[c] for c in scene_classes[scene]):
                assigned[scene] = split_name
                for c in scene_classes[scene]:
                    have[c] += 1
    parts: dict[str, dict[str, list[str]]] = {"train": {}, "val": {}, "test": {}}
    for name, part in parts.items():
        for c in classes:
            part[c] = sorted(s for s in names if assigned.get(s, "train") == name and c in scene_classes[s])
    for c in classes:
        if not parts["train"][c]:
            raise too_few(c, 0)
    ids = {name: sorted(e for s in names if assigned.get(s, "train") == name for e in scene_episodes[s])
           for name in parts}
    return SceneSplit(train=ids["train"], val=ids["val"], test=ids["test"], scenes=parts)


# ---------------------------------------------------------------------------------------------------------------
# Samples


def grasp_interval(ep: Episode, lo: float, hi: float) -> tuple[float, float] | None:
    """The longest span within [lo, hi] where the gripper is closed (width below the midpoint of its range).

    None when the width hardly changes (under GRASP_MIN_RANGE_M: held throughout, as when shaking a box, or
    never closed) or the gripper is never closed inside [lo, hi].
    """
    t, w = ep.gripper_t, ep.gripper_width.astype(np.float64)
    keep = (t >= lo) & (t <= hi)
    if w.size == 0 or float(w.max() - w.min()) < GRASP_MIN_RANGE_M or not keep.any():
        return None
    closed = (w <= 0.5 * (float(w.max()) + float(w.min()))) & keep
    best: tuple[float, float] | None = None
    i, n = 0, int(closed.size)
    while i < n:
        if not closed[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and closed[j + 1]:
            j += 1
        if best is None or t[j] - t[i] > best[1] - best[0]:
            best = (float(t[i]), float(t[j]))
        i = j + 1
    return best


def sample_times(ep: Episode, k: int, phase: str = "grasp") -> npt.NDArray[np.float64]:
    """k evenly spaced times (bin centres) over the episode's sampling span.

    The span starts when every stream has data (the wrist and tactile frames and a full 0.5 s audio window,
    whatever modalities are selected, so every modality configuration sees the same times: a fair ablation) and
    ends with the episode. With ``phase="grasp"`` it is narrowed to the longest closed-gripper span inside it (an
    object's shape and sound only reach the sensors while it is held; see grasp_interval); when there is none the
    whole span is used. Episodes shorter than the audio window use the span after the first frames (the audio
    window is then zero-padded, as in the policy's features). An empty span (its end at or before its start: an
    episode that ends with its first frame, or a grasp seen at a single gripper sample) gives ONE time, its start,
    never a repeated or decreasing sequence. ``k`` < 1 is a ConfigError.
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise _err("samples_per_episode", "a positive integer", k)
    first_img = max(float(ep.wrist.t[0]), float(ep.tactile.t[0]))
    end = float(ep.duration_s)
    lo = max(first_img, float(ep.audio.time_of(0)) + AUDIO_WINDOW_S)
    if lo >= end:
        lo = min(first_img, end)
    if phase == "grasp":
        span = grasp_interval(ep, lo, end)
        if span is not None:
            lo, end = span
    if end <= lo:
        logger.debug("episode %s: empty sampling span [%.3f, %.3f] s: one sample at %.3f s", ep.id, lo, end, lo)
        return np.array([lo], dtype=np.float64)
    return lo + (np.arange(k, dtype=np.float64) + 0.5) / k * (end - lo)


@dataclass
class SampleSet:
    """The cached inputs of one split: images uint8 (N, 3, S, S), audio unnormalized log-mel (N, 3, 128, 48)."""

    inputs: dict[str, torch.Tensor]
    labels: torch.Tensor  # int64 (N,)
    episode: torch.Tensor  # int64 (N,): index into episode_ids
    episode_ids: list[str]
    times: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.labels.shape[0])


def _episode_inputs(ep: Episode, times: npt.NDArray[np.float64], modalities: Sequence[str],
                    image_size: int) -> dict[str, npt.NDArray[Any]]:
    out: dict[str, npt.NDArray[Any]] = {}
    for m in modalities:
        if m in IMAGE_MODALITIES:
            stream = ep.wrist if m == "wrist" else ep.tactile
            idx = np.maximum(stream.index_at(times), 0)  # the latest frame at or before each time
            frames = stream.get(idx)
            out[m] = np.stack([resize_image(f, image_size) for f in frames]).transpose(0, 3, 1, 2)
        else:
            out[m] = np.stack([log_mel(ep.audio.window(float(t), AUDIO_WINDOW_S)) for t in times])
    return out


def build_samples(store: EpisodeStore, ids: Sequence[str], labels: dict[str, int], modalities: Sequence[str],
                  image_size: int, samples_per_episode: int, phase: str = "grasp",
                  progress: Callable[[int], None] | None = None) -> SampleSet:
    """Read and featurize ``samples_per_episode`` samples per episode into memory (done once for all seeds)."""
    chunks: dict[str, list[npt.NDArray[Any]]] = {m: [] for m in modalities}
    ys: list[int] = []
    eps: list[int] = []
    ts: list[npt.NDArray[np.float64]] = []
    for i, eid in enumerate(ids):
        try:
            ep = store.episode(eid)
            times = sample_times(ep, samples_per_episode, phase)
            data = _episode_inputs(ep, times, modalities, image_size)
        except LearningError:
            raise
        except Exception as exc:  # zarr / cv2 errors reading one episode
            raise StoreError(f"episode {eid!r}: cannot read its samples: {type(exc).__name__}: {exc}") from exc
        for m in modalities:
            chunks[m].append(data[m])
        ys += [labels[eid]] * len(times)
        eps += [i] * len(times)
        ts.append(times)
        if progress is not None:
            progress(1)
    inputs: dict[str, torch.Tensor] = {}
    for m in modalities:
        if m in IMAGE_MODALITIES:
            empty: npt.NDArray[Any] = np.zeros((0, 3, image_size, image_size), np.uint8)
        else:
            empty = np.zeros((0, 3, N_MELS, N_FRAMES), np.float32)
        inputs[m] = torch.from_numpy(np.ascontiguousarray(np.concatenate(chunks[m]) if chunks[m] else empty))
    return SampleSet(inputs=inputs, labels=torch.tensor(ys, dtype=torch.int64),
                     episode=torch.tensor(eps, dtype=torch.int64), episode_ids=list(ids),
                     times=np.concatenate(ts) if ts else np.zeros(0))


def fit_audio_normalizer(audio: torch.Tensor) -> Normalizer:
    """Per-channel mean/std of the TRAINING split's log-mels (N, 3, 128, 48), in the policies' Normalizer (key
    "audio"; its std floor, MIN_STD, guards a silent channel): the audio encoder expects normalized input."""
    return Normalizer.fit({}, {"audio": audio.numpy()})


# ---------------------------------------------------------------------------------------------------------------
# Model


class ObjectClassifier(nn.Module):
    """Per-modality CNN encoders -> global average pool -> LayerNorm -> concatenate -> MLP -> class logits.

    The per-modality LayerNorm puts the encoders' pooled features on one scale before they are concatenated.
    Inputs: images float (B, 3, S, S) in [0, 1]; audio normalized log-mel (B, 3, 128, 48).
    """

    def __init__(self, modalities: Sequence[str], n_classes: int, *, width: int = 64, hidden: int = 256,
                 dropout: float = 0.2) -> None:
        super().__init__()
        self.modalities = tuple(modalities)
        self.encoders = nn.ModuleDict()
        self.norms = nn.ModuleDict()
        dim = 0
        for m in self.modalities:
            enc: ResNet18 | AudioCNN = AudioCNN(3, width) if m == "audio" else ResNet18(3, width)
            self.encoders[m] = enc
            self.norms[m] = nn.LayerNorm(enc.out_channels)
            dim += enc.out_channels
        self.feature_dim = dim
        self.head = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, n_classes))

    def features(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The concatenated pooled features (B, feature_dim)."""
        feats = [self.norms[m](self.encoders[m](inputs[m]).mean(dim=(-2, -1))) for m in self.modalities]
        return torch.cat(feats, dim=-1)

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.head(self.features(inputs))  # type: ignore[no-any-return]


# ---------------------------------------------------------------------------------------------------------------
# Training


@dataclass(frozen=True)
class ClassifierProgress:
    """A progress event: ``stage`` "read" (episodes featurized) or "train" (epochs of ``seed``)."""

    stage: str
    done: int
    total: int
    seed: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class SeedResult:
    """One seed's run: the test accuracy of its selected checkpoint and how it was selected."""

    seed: int
    test_accuracy: float
    val_accuracy: float | None  # of the selected checkpoint; None without a validation split
    best_epoch: int  # 1-based epoch of the selected checkpoint
    confusion: list[list[int]]  # [true][predicted] counts on the test split
    seconds: float
    history: list[dict[str, float]]
    checkpoint: str | None = None


@dataclass
class ClassifierReport:
    """Everything train_classifier measured; ``summary()`` is the JSON line the command prints last."""

    classes: list[str]
    modalities: list[str]
    unit: str
    selection: str
    seeds: list[SeedResult]
    accuracy_mean: float
    accuracy_std: float  # sample standard deviation over seeds (0 for one seed)
    confusion: list[list[int]]  # summed over seeds, as the paper aggregates its confusion matrices
    split: dict[str, Any]
    n_test: int  # predictions per seed (frames or episodes, by unit)
    chance: float  # 1 / number of classes
    seconds: float
    device: str
    out: str | None = None

    @property
    def accuracies(self) -> list[float]:
        return [s.test_accuracy for s in self.seeds]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> dict[str, Any]:
        """The figures, compact (the command's last stdout line)."""
        return {
            "accuracy_mean": round(self.accuracy_mean, 6),
            "accuracy_std": round(self.accuracy_std, 6),
            "accuracies": [round(a, 6) for a in self.accuracies],
            "val_accuracies": [None if s.val_accuracy is None else round(s.val_accuracy, 6) for s in self.seeds],
            "best_epochs": [s.best_epoch for s in self.seeds],
            "seeds": [s.seed for s in self.seeds],
            "classes": self.classes,
            "modalities": self.modalities,
            "unit": self.unit,
            "n_test": self.n_test,
            "chance": round(self.chance, 6),
            "selection": self.selection,
            "seconds": round(self.seconds, 3),
            "out": self.out,
        }


def resolve_device(name: str) -> torch.device:
    """"auto" -> CUDA when present, else CPU; "cuda" without one -> ConfigError."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device: expected a present device, got {name!r} (torch sees no CUDA device)")
    return dev


def _batch(samples: SampleSet, idx: torch.Tensor, normalizer: Normalizer, device: torch.device,
           rng: np.random.Generator | None, augment: AugmentConfig | None) -> dict[str, torch.Tensor]:
    """Model inputs of samples `idx` on `device`: images stay uint8 (the encoders convert them on the device),
    audio is (augmented and) normalized."""
    out: dict[str, torch.Tensor] = {}
    for m, x in samples.inputs.items():
        b = x[idx]
        if m in IMAGE_MODALITIES:
            if augment is not None and rng is not None:
                hwc = b.permute(0, 2, 3, 1).numpy()
                aug = np.stack([augment_images(f[None], augment, rng)[0] for f in hwc])
                b = torch.from_numpy(np.ascontiguousarray(aug.transpose(0, 3, 1, 2)))
            out[m] = b.to(device, non_blocking=True)
        else:
            b = b.to(device, non_blocking=True)
            if augment is not None and rng is not None:
                gain = torch.from_numpy(rng.uniform(-AUDIO_GAIN_DB, AUDIO_GAIN_DB, size=b.shape[0]).astype(np.float32))
                b = b.clone()
                b[:, 0] += gain.to(device).view(-1, 1, 1)
            out[m] = normalizer.normalize("audio", b)
    return out


def predict_logits(model: nn.Module, samples: SampleSet, normalizer: Normalizer, device: torch.device,
                   batch_size: int) -> torch.Tensor:
    """Logits (N, C) float32 on the CPU, in sample order (eval mode, no gradients)."""
    model.eval()
    out: list[torch.Tensor] = []
    with torch.no_grad():
        for i in range(0, len(samples), batch_size):
            idx = torch.arange(i, min(i + batch_size, len(samples)))
            out.append(model(_batch(samples, idx, normalizer, device, None, None)).float().cpu())
    return torch.cat(out) if out else torch.zeros(0, 0)


def unit_predictions(logits: torch.Tensor, samples: SampleSet, unit: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(true, predicted) per frame, or per episode from the mean of its samples' logits."""
    if unit == "frame":
        return samples.labels, logits.argmax(dim=1)
    ep = samples.episode
    n_ep = len(samples.episode_ids)
    sums = torch.zeros(n_ep, logits.shape[1]).index_add_(0, ep, logits)
    counts = torch.zeros(n_ep).index_add_(0, ep, torch.ones(len(ep)))
    present = counts > 0
    mean = sums[present] / counts[present, None]
    truth = torch.zeros(n_ep, dtype=torch.int64).index_copy_(0, ep, samples.labels)[present]
    return truth, mean.argmax(dim=1)


def _confusion(truth: torch.Tensor, pred: torch.Tensor, n: int) -> list[list[int]]:
    m = torch.zeros(n * n, dtype=torch.int64).index_add_(0, truth * n + pred, torch.ones_like(truth))
    return [[int(v) for v in row] for row in m.view(n, n)]


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """No weight decay on norms and biases (1-D parameters)."""
    decay = [p for p in model.parameters() if p.ndim > 1]
    rest = [p for p in model.parameters() if p.ndim <= 1]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def train_seed(seed: int, config: ClassifierConfig, n_classes: int, train: SampleSet, val: SampleSet | None,
               test: SampleSet, normalizer: Normalizer, device: torch.device,
               progress: Callable[[ClassifierProgress], None] | None = None
               ) -> tuple[SeedResult, dict[str, torch.Tensor]]:
    """Train one seed; returns its result and the selected state dict (CPU tensors).

    The torch RNG is forked, so the caller's global random state is untouched; the model init, dropout and the
    shuffling all follow ``seed``.
    """
    h = config.hyper
    start = time.monotonic()
    cuda = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        model = ObjectClassifier(config.modalities, n_classes, width=h.width, hidden=h.hidden,
                                 dropout=config.dropout).to(device)
        gen = torch.Generator().manual_seed(seed)
        rng = np.random.default_rng(seed)
        augment = AugmentConfig(enabled=True) if config.augment else None
        opt = torch.optim.AdamW(_param_groups(model, config.weight_decay), lr=h.lr)
        steps_per_epoch = max(1, math.ceil(len(train) / h.batch_size))
        total = h.epochs * steps_per_epoch
        sched = make_scheduler(opt, warmup_steps=max(1, round(WARMUP_FRACTION * total)), total_steps=total)
        loss_fn = nn.CrossEntropyLoss()
        history: list[dict[str, float]] = []
        best: tuple[float, float] | None = None
        best_state: dict[str, torch.Tensor] = {}
        best_epoch = h.epochs
        best_val: float | None = None
        for epoch in range(1, h.epochs + 1):
            model.train()
            total_loss, correct = 0.0, 0
            perm = torch.randperm(len(train), generator=gen)
            for i in range(0, len(train), h.batch_size):
                idx = perm[i : i + h.batch_size]
                inputs = _batch(train, idx, normalizer, device, rng, augment)
                y = train.labels[idx].to(device)
                with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
                    logits = model(inputs)
                loss = loss_fn(logits.float(), y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
                sched.step()
                total_loss += float(loss.detach()) * len(idx)
                correct += int((logits.argmax(dim=1) == y).sum())
            row = {"epoch": float(epoch), "train_loss": total_loss / max(1, len(train)),
                   "train_accuracy": correct / max(1, len(train))}
            if val is not None:
                vlogits = predict_logits(model, val, normalizer, device, 2 * h.batch_size)
                vt, vp = unit_predictions(vlogits, val, config.unit)
                vacc = float((vt == vp).float().mean())
                vloss = float(loss_fn(vlogits, val.labels))
                row.update({"val_accuracy": vacc, "val_loss": vloss})
                if best is None or (vacc, -vloss) > best:
                    best = (vacc, -vloss)
                    best_epoch, best_val = epoch, vacc
                    best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            history.append(row)
            logger.debug("seed %d epoch %d: %s", seed, epoch, row)
            if progress is not None:
                progress(ClassifierProgress("train", epoch, h.epochs, seed, row))
        if val is None:
            best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(best_state)
        tlogits = predict_logits(model, test, normalizer, device, 2 * h.batch_size)
    truth, pred = unit_predictions(tlogits, test, config.unit)
    acc = float((truth == pred).float().mean()) if len(truth) else 0.0
    result = SeedResult(seed=seed, test_accuracy=acc, val_accuracy=best_val, best_epoch=best_epoch,
                        confusion=_confusion(truth, pred, n_classes), seconds=time.monotonic() - start,
                        history=history)
    return result, best_state


def _labelled_episodes(store: EpisodeStore) -> tuple[list[tuple[str, str, str]], int]:
    """(id, label, scene) of every labelled episode; episodes without a scene are their own scene."""
    out: list[tuple[str, str, str]] = []
    no_scene = 0
    for eid in store.ids():
        attrs = store.episode_attrs(eid)
        label, scene = attrs.get("label"), attrs.get("scene")
        if label is None or label == "":
            continue
        if scene is None or scene == "":
            no_scene += 1
            scene = f"episode:{eid}"
        out.append((eid, str(label), str(scene)))
    unlabelled = len(store) - len(out)
    if not out:
        raise DatasetError(f"{store.path}: none of its {len(store)} episode(s) has a label (meta.label); "
                           "classification needs labelled episodes")
    if unlabelled:
        logger.warning("%s: skipping %d episode(s) without a label", store.path, unlabelled)
    if no_scene:
        logger.warning("%s: %d labelled episode(s) have no scene (meta.scene): each is split as its own scene",
                       store.path, no_scene)
    return out, unlabelled


def train_classifier(config: ClassifierConfig,
                     progress: Callable[[ClassifierProgress], None] | None = None) -> ClassifierReport:
    """Split the store by scene, featurize once, train one classifier per seed, test each, and write the outputs.

    With ``config.out`` set, writes DIR/config.json (resolved), report.json, confusion.json, confusion.png and
    (``save_checkpoints``) checkpoints/seed_<s>.pt. Raises ConfigError, DatasetError or StoreError.
    """
    start = time.monotonic()
    device = resolve_device(config.device)
    h = config.hyper
    store = EpisodeStore(config.dataset)
    episodes, _ = _labelled_episodes(store)
    classes = sorted({label for _, label, _ in episodes})
    if len(classes) < 2:
        raise DatasetError(f"{store.path}: classification needs at least 2 classes, got {classes}")
    split = split_scenes(episodes, test_scenes=config.test_scenes, test_fraction=config.test_fraction,
                         val_scenes=config.val_scenes, val_fraction=config.val_fraction, seed=config.split_seed)
    cls_index = {c: i for i, c in enumerate(classes)}
    labels = {eid: cls_index[label] for eid, label, _ in episodes}
    logger.info("classifier on %s: %d classes, %d/%d/%d train/val/test episodes, modalities %s, unit %s, device %s",
                store.path, len(classes), len(split.train), len(split.val), len(split.test),
                ",".join(config.modalities), config.unit, device)
    n_read = len(split.train) + len(split.val) + len(split.test)
    done = [0]

    def read_progress(k: int) -> None:
        done[0] += k
        if progress is not None:
            progress(ClassifierProgress("read", done[0], n_read))

    def build(ids: list[str]) -> SampleSet:
        return build_samples(store, ids, labels, config.modalities, h.image_size, h.samples_per_episode,
                             config.phase, read_progress)

    train, val, test = build(split.train), build(split.val) if split.val else None, build(split.test)
    normalizer = fit_audio_normalizer(train.inputs["audio"]) if "audio" in config.modalities else Normalizer()
    selection = "best validation accuracy" if val is not None else "final epoch (no validation split)"
    out = Path(config.out) if config.out is not None else None
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out / "config.json", json.dumps(config.to_dict(), indent=2) + "\n")
        except OSError as exc:
            raise LearningError(f"{out}: cannot write the classifier's outputs: {exc}") from exc
    results: list[SeedResult] = []
    for seed in config.seeds:
        result, state = train_seed(seed, config, len(classes), train, val, test, normalizer, device, progress)
        if out is not None and config.save_checkpoints:
            ckpt = out / "checkpoints" / f"seed_{seed}.pt"
            _save_checkpoint(ckpt, state, config, classes, normalizer, result)
            result.checkpoint = str(ckpt)
        logger.info("seed %d: test accuracy %.4f (selected epoch %d, validation %s) in %.1f s", seed,
                    result.test_accuracy, result.best_epoch,
                    "-" if result.val_accuracy is None else f"{result.val_accuracy:.4f}", result.seconds)
        results.append(result)
    accs = np.array([r.test_accuracy for r in results], dtype=np.float64)
    n = len(classes)
    total = np.sum([np.array(r.confusion, dtype=np.int64) for r in results], axis=0)
    split_info = split.to_dict()
    split_info["samples"] = {"train": len(train), "val": 0 if val is None else len(val), "test": len(test)}
    report = ClassifierReport(
        classes=classes,
        modalities=list(config.modalities),
        unit=config.unit,
        selection=selection,
        seeds=results,
        accuracy_mean=float(accs.mean()),
        accuracy_std=float(accs.std(ddof=1)) if len(accs) > 1 else 0.0,
        confusion=[[int(v) for v in row] for row in total.reshape(n, n)],
        split=split_info,
        n_test=len(test) if config.unit == "frame" else len(split.test),
        chance=1.0 / n,
        seconds=time.monotonic() - start,
        device=str(device),
        out=None if out is None else str(out),
    )
    if out is not None:
        write_outputs(report, out)
    return report


def _save_checkpoint(path: Path, state: dict[str, torch.Tensor], config: ClassifierConfig, classes: list[str],
                     normalizer: Normalizer, result: SeedResult) -> None:
    """Written atomically (temporary file, fsync, rename); plain tensors and values, so weights_only loading reads
    it. "normalizer" is the audio Normalizer's to_dict() (empty without audio)."""
    buf = io.BytesIO()
    torch.save({"model": state, "config": config.to_dict(), "classes": classes, "normalizer": normalizer.to_dict(),
                "seed": result.seed, "epoch": result.best_epoch, "val_accuracy": result.val_accuracy}, buf)
    try:
        atomic_write_bytes(path, buf.getvalue())
    except OSError as exc:
        raise LearningError(f"{path}: cannot write the checkpoint: {exc}") from exc


def write_outputs(report: ClassifierReport, out: Path) -> None:
    """DIR/report.json, confusion.json and confusion.png (the matrix summed over seeds, with class names); each
    written atomically, so a reader never sees half a file."""
    from polyumi.learning.classify_render import confusion_png

    counts = np.array(report.confusion, dtype=np.int64)
    rows = counts.sum(axis=1, keepdims=True)
    normalized = np.divide(counts, np.maximum(rows, 1), dtype=np.float64)
    confusion = {
        "classes": report.classes,
        "rows": "true class",
        "columns": "predicted class",
        "unit": report.unit,
        "counts": report.confusion,
        "row_normalized": [[round(float(v), 6) for v in row] for row in normalized],
        "per_seed": {str(s.seed): s.confusion for s in report.seeds},
        "aggregated_over_seeds": [s.seed for s in report.seeds],
    }
    title = (f"{'+'.join(report.modalities)} / {report.unit}: acc {report.accuracy_mean:.3f} +- "
             f"{report.accuracy_std:.3f} ({len(report.seeds)} seeds)")
    try:
        atomic_write_text(out / "report.json", json.dumps(report.to_dict(), indent=2) + "\n")
        atomic_write_text(out / "confusion.json", json.dumps(confusion, indent=2) + "\n")
        atomic_write_bytes(out / "confusion.png", confusion_png(counts, report.classes, title))
    except OSError as exc:
        raise LearningError(f"{out}: cannot write the classifier's outputs: {exc}") from exc
