"""The episode store: the processed, aligned demonstration format (zarr v3, schema 1), its writer and reader.

docs/episode-store.md describes the layout.
"""

from polyumi.learning.store.reader import AudioArray, Episode, EpisodeStore, ImageArray
from polyumi.learning.store.schema import (
    FORMAT,
    SCHEMA_VERSION,
    AudioStream,
    CommandStream,
    EpisodeData,
    EpisodeMeta,
    GripperStream,
    ImageStream,
    PoseStream,
)
from polyumi.learning.store.writer import EpisodeStoreWriter, write_episodes

__all__ = [
    "FORMAT",
    "SCHEMA_VERSION",
    "AudioArray",
    "AudioStream",
    "CommandStream",
    "Episode",
    "EpisodeData",
    "EpisodeMeta",
    "EpisodeStore",
    "EpisodeStoreWriter",
    "GripperStream",
    "ImageArray",
    "ImageStream",
    "PoseStream",
    "write_episodes",
]
