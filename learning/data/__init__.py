"""Samples for training: observation features, normalization, augmentation, the Dataset and its loader.

The names below are imported lazily (PEP 562): ``polyumi.learning.data.features`` and ``.audio`` need only numpy
and cv2, so the store writer (host processing) and deployment code can use THE feature functions without
importing torch; the Dataset and the Normalizer load torch when first used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from polyumi.learning.data.augment import AugmentConfig
    from polyumi.learning.data.dataset import (
        DatasetConfig,
        EpisodeDataset,
        compute_normalizer,
        make_loader,
        policy_inputs,
        split_episodes,
    )
    from polyumi.learning.data.features import RawObservation, model_inputs, observation_at
    from polyumi.learning.data.normalize import Normalizer

_WHERE = {
    "AugmentConfig": "augment",
    "DatasetConfig": "dataset",
    "EpisodeDataset": "dataset",
    "compute_normalizer": "dataset",
    "make_loader": "dataset",
    "policy_inputs": "dataset",
    "split_episodes": "dataset",
    "RawObservation": "features",
    "model_inputs": "features",
    "observation_at": "features",
    "Normalizer": "normalize",
}

__all__ = [
    "AugmentConfig",
    "DatasetConfig",
    "EpisodeDataset",
    "Normalizer",
    "RawObservation",
    "compute_normalizer",
    "make_loader",
    "model_inputs",
    "observation_at",
    "policy_inputs",
    "split_episodes",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
