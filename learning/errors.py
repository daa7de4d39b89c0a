"""The learning stack's exception tree; file, zarr and torch errors are translated where they arise.

    LearningError
    ├── StoreError            (an episode store cannot be read or written)
    │   └── SchemaError       (the store's format or version is not one this code reads)
    ├── DatasetError          (episodes cannot be turned into samples: too short, missing streams)
    ├── ConfigError           (a training or model config is invalid; says expected vs got)
    └── CheckpointError       (a run folder or checkpoint is missing, incomplete or incompatible)
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class LearningError(Exception):
    """Base of every error the learning stack raises on purpose."""


class StoreError(LearningError):
    """An episode store cannot be read or written."""


class SchemaError(StoreError):
    """The store's format or schema version is not one this code reads."""


class DatasetError(LearningError):
    """Episodes cannot be turned into training samples."""


class ConfigError(LearningError):
    """A config is invalid: the message names the key, what was expected and what was given."""


class CheckpointError(LearningError):
    """A run folder or checkpoint is missing, incomplete or does not fit this code."""


def unknown_key_message(full: str, key: str, known: Iterable[str]) -> str:
    """The message for a config key nobody reads: the closest known one (a typo is the usual cause), then all."""
    names = sorted(known)
    close = difflib.get_close_matches(key, names, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"{full}: unknown key{hint} (known here: {', '.join(names)})"
