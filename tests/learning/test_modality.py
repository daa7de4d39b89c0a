"""Each modality's path carries information to the action (issue 8): VisTA (tiny) learns a cue that only the
audio (or only the tactile image) carries, and does not when that modality is masked.

Training and evaluation use different stores (seed 0 / seed 1): the evaluation episodes are new, so a model
cannot pass by remembering training episodes through some other stream; it has to read the cue. The score is
the balanced accuracy (mean over the two classes) of the sign of the predicted y displacement at the end of
the chunk, at the still-phase decision points of `synth.cue_samples` (chance: 0.5 whatever the class mix; its
points start once a whole 0.5 s audio window lies in the recording, so the cue is observable at every one).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from polyumi.learning.data.features import RawObservation, observation_at
from polyumi.learning.policy import load_policy
from polyumi.learning.store.reader import EpisodeStore
from polyumi.learning.synth import cue_samples

from .train_support import TINY, make_store

SECONDS = 3.0
TRAIN_EPISODES = 8
EVAL_EPISODES = 24
#: Tiny VisTA at 32 px (one token per frame), lr 2e-3, 400 steps of 16 (~45 s a run on one idle core; one thread
#: makes it deterministic). Measured on the 24 new episodes: audio-cue 0.97, tactile-cue 0.95 seeing (0.90 / 0.88
#: with seed=1; 250 steps fell to 0.71); 0.35-0.49 with the cue's modality masked (chance 0.5).
RECIPE = ("data.image_size=32", "data.batch_size=16", "data.cache=true", "data.val_fraction=0", "max_steps=400",
          "optim.lr_head=2e-3", "optim.lr_encoder=2e-3", "optim.warmup_steps=20", "ema_decay=0.95",
          "log_every=50", "checkpoint_every=400")


def decision_points(store: Path) -> tuple[list[RawObservation], np.ndarray]:
    """The raw observations at cue_samples' decision points and their classes."""
    episodes = EpisodeStore(store)
    points = cue_samples(store)
    classes = np.array([c for _, _, c in points])
    assert min(np.sum(classes == 0), np.sum(classes == 1)) >= 40, np.bincount(classes)  # both classes, enough
    return [observation_at(episodes.episode(eid), t) for eid, t, _ in points], classes


def balanced_accuracy(run: Path, observations: list[RawObservation], classes: np.ndarray) -> float:
    y_end = load_policy(run, device="cpu", seed=0).predict_batch(observations)[:, -1, 1]
    return float(np.mean([np.mean((y_end[classes == c] > 0) == (c == 1)) for c in (0, 1)]))


def train_both(train_store: Path, root: Path, modality: str) -> tuple[Path, Path]:
    """The seeing and the masked run of the recipe, side by side: `polyumi train` in two processes of one thread
    each (on a small CPU two single-threaded runs finish well before two two-threaded ones in turn)."""
    runs = {"seeing": [], "blind": [f'model.masked_modalities=["{modality}"]']}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = {}
    for name, extra in runs.items():
        sets = [arg for key in (*TINY, *RECIPE, *extra) for arg in ("--set", key)]
        cmd = [sys.executable, "-m", "polyumi", "train", "--policy", "vista", "--dataset", str(train_store),
               "--out", str(root / name), *sets]
        procs[name] = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{name}: {err[-2000:]}"
    return root / "seeing", root / "blind"


def stores(root: Path, kind: str) -> tuple[Path, Path]:
    train_store = make_store(root / "train.zarr", kind, episodes=TRAIN_EPISODES, seconds=SECONDS, seed=0)
    eval_store = make_store(root / "eval.zarr", kind, episodes=EVAL_EPISODES, seconds=SECONDS, seed=1)
    labels = [EpisodeStore(train_store).episode(e).meta.label for e in EpisodeStore(train_store).ids()]
    assert labels.count("0") >= 3 and labels.count("1") >= 3, labels  # the training set shows both classes
    return train_store, eval_store


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "modality"), [("audio-cue", "audio"), ("tactile-cue", "tactile")])
def test_vista_learns_the_cue_only_through_its_modality(tmp_path: Path, kind: str, modality: str) -> None:
    train_store, eval_store = stores(tmp_path, kind)
    points = decision_points(eval_store)
    seeing, blind = train_both(train_store, tmp_path, modality)
    accuracy = balanced_accuracy(seeing, *points)
    # Chance is 0.5; see RECIPE for what was measured.
    assert accuracy >= 0.85, f"{kind}: VisTA with {modality} scored {accuracy:.3f}"
    masked_accuracy = balanced_accuracy(blind, *points)
    assert masked_accuracy <= 0.7, f"{kind}: VisTA without {modality} scored {masked_accuracy:.3f}"
