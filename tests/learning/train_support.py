"""Shared helpers of the training, policy, CLI and modality tests: tiny configs and small synthetic stores."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from polyumi.learning.train.config import TrainConfig, load_config

#: Small, fast and deterministic: batch 4, loading in the test process, short warm-up, no validation by default.
TINY = ("preset=tiny", "data.batch_size=4", "data.num_workers=0", "optim.warmup_steps=2", "log_every=2",
        "val_every=0", "ema_decay=0.9", "max_steps=4", "data.val_fraction=0.25")


def tiny_config(*sets: str, policy: str = "vista") -> TrainConfig:
    return load_config(None, [*TINY, *sets], policy=policy)


def make_store(path: Path, kind: str = "wipe", *, episodes: int = 4, seconds: float = 1.5, seed: int = 0) -> Path:
    from polyumi.learning.synth import synth_store

    return synth_store(path, kind=kind, episodes=episodes, seconds=seconds, seed=seed, image_hw=(64, 64))


def state_equal(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Tensors, nested dicts and lists compare exactly."""
    if a.keys() != b.keys():
        return False
    for k, x in a.items():
        y = b[k]
        if isinstance(x, torch.Tensor):
            if not (isinstance(y, torch.Tensor) and x.shape == y.shape and torch.equal(x, y)):
                return False
        elif isinstance(x, dict):
            if not (isinstance(y, dict) and state_equal(x, y)):
                return False
        elif isinstance(x, list | tuple):
            if not (isinstance(y, list | tuple) and len(x) == len(y)
                    and state_equal({str(i): v for i, v in enumerate(x)}, {str(i): v for i, v in enumerate(y)})):
                return False
        elif x != y:
            return False
    return True


def metrics(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
