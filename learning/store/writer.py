"""Write episodes into a zarr v3 episode store: create a new store or append to an existing one.

Each episode is written under ``episodes/<id>`` with ``complete`` false; its arrays follow, and ``complete: true``
is set LAST, so an interrupted write leaves an episode that readers skip with a warning (and a later ``add`` of
the same id overwrites). Frames are chunked one per chunk (random access by the Dataset) and compressed with
zarr's default codec chain (zstd). Every chunk is written, all-zero ones included, so a chunk missing on disk
is always damage (``EpisodeStore.verify`` finds it) and never a black frame in disguise.

One writer at a time: the writer holds an exclusive ``flock`` on the store folder from open to ``close()``; a
second writer (another process, or another writer object in this one) gets a StoreError at once.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import uuid
import weakref
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from polyumi.learning.errors import SchemaError, StoreError
from polyumi.learning.store.reader import array_digest
from polyumi.learning.store.schema import (
    AUDIO_CHUNK,
    COMMAND_DTYPES,
    EPISODE_ID_RE,
    FORMAT,
    SCHEMA_VERSION,
    EpisodeData,
    ImageStream,
    check_root_attrs,
)

logger = logging.getLogger(__name__)

#: zarr array config: write every chunk, all-zero ones too (zarr 3 skips them by default and reads the fill value).
ARRAY_CONFIG: dict[str, Any] = {"write_empty_chunks": True}


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return f"polyumi {version('polyumi')}"
    except Exception:  # an uninstalled checkout still writes stores
        return "polyumi (unknown version)"


def _lock_folder(path: Path) -> int | None:
    """An exclusive, non-blocking flock on the store folder itself (a lock FILE inside would be a stray object
    in the zarr hierarchy); None where the filesystem cannot lock (warned: then nothing stops a second writer)."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as exc:
        os.close(fd)
        raise StoreError(
            f"{path}: another EpisodeStoreWriter is writing to this store (one writer at a time); "
            "wait for it to close, or write to another store and merge"
        ) from exc
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EBADF, errno.EINVAL):
            logger.warning("%s: cannot lock the store (%s); make sure only one writer uses it", path, exc)
            return None
        raise
    return fd


def _unlock(fd: int) -> None:
    with contextlib.suppress(OSError):
        os.close(fd)  # closing the descriptor releases the flock


class EpisodeStoreWriter:
    """Creates the store at ``path`` (or opens an existing one to append); use as a context manager.

    ``image_size``: when set, every frame goes through THE resize (``features.resize_image``: centre square
    crop, INTER_AREA) to ``image_size``² before it is stored, and the store records the size in its root attrs
    (``image_size``) and each episode's attrs; the Dataset's resize is then the identity and a sample reads
    kilobytes instead of megabytes. Appending to a store created with an image size uses that size (passing
    another raises StoreError). Appending to a store of another schema version raises SchemaError.
    """

    def __init__(self, path: Path | str, image_size: int | None = None) -> None:
        import zarr

        if image_size is not None and (isinstance(image_size, bool) or not isinstance(image_size, int)
                                       or image_size < 1):
            raise StoreError(f"image_size: expected a positive integer or None, got {image_size!r}")
        self.path = Path(path)
        self._lock_fd: int | None = None
        self._finalizer: Callable[[], object] | None = None
        self._closed = False
        try:
            existing = (self.path / "zarr.json").exists()
            if not existing and self.path.exists() and any(self.path.iterdir()):
                raise StoreError(f"{self.path}: expected an episode store or an empty/new folder, got other files")
            self.path.mkdir(parents=True, exist_ok=True)
            self._lock_fd = _lock_folder(self.path)
            if existing:
                root = zarr.open_group(str(self.path), mode="r+", zarr_format=3)
                check_root_attrs(dict(root.attrs), self.path)
                stored: Any = root.attrs.get("image_size")
                if stored is not None:
                    if image_size is not None and image_size != stored:
                        raise StoreError(
                            f"{self.path}: expected image_size {stored} (this store holds {stored}² frames), "
                            f"got {image_size}"
                        )
                    image_size = int(stored)
            else:
                # "w-" creates in place ("w" would delete and recreate the folder, dropping the lock's inode)
                root = zarr.open_group(str(self.path), mode="w-", zarr_format=3)
                root.attrs.update(
                    {
                        "format": FORMAT,
                        "schema_version": SCHEMA_VERSION,
                        "created_by": _software_version(),
                        "image_size": image_size,
                    }
                )
            self._episodes = root.require_group("episodes")
        except BaseException as exc:
            self._release()
            if isinstance(exc, (StoreError, SchemaError)) or not isinstance(exc, Exception):
                raise
            # zarr raises plain ValueError/FileNotFoundError/JSON errors
            raise StoreError(f"{self.path}: cannot open the episode store for writing: {exc}") from exc
        self.image_size = image_size
        self._root: Any = root
        self._finalizer = weakref.finalize(self, _unlock, self._lock_fd) if self._lock_fd is not None else None

    def _release(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # runs _unlock once; later calls are no-ops
        elif self._lock_fd is not None:
            _unlock(self._lock_fd)
        self._lock_fd = None

    def __enter__(self) -> EpisodeStoreWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _next_id(self) -> str:
        existing = set(self._episodes.group_keys())
        n = len(existing)
        while f"ep{n:06d}" in existing:
            n += 1
        return f"ep{n:06d}"

    def add(self, episode: EpisodeData, episode_id: str | None = None) -> str:
        """Write one validated episode and return its id (``ep000000``, ``ep000001``, … when not given)."""
        if self._closed:
            raise StoreError(f"{self.path}: the writer is closed")
        if not isinstance(episode, EpisodeData):
            raise StoreError(f"add: expected EpisodeData, got {type(episode).__name__}")
        eid = self._next_id() if episode_id is None else episode_id
        if not EPISODE_ID_RE.match(eid):
            raise StoreError(f"episode id: expected letters, digits, '_', '.', '-' (<= 128), got {eid!r}")
        if eid in set(self._episodes.group_keys()):
            old = self._episodes[eid]
            if old.attrs.get("complete") is True:
                raise StoreError(f"{self.path}: episode {eid!r} already exists (ids are never overwritten)")
            logger.warning("overwriting incomplete episode %s in %s", eid, self.path)
            del self._episodes[eid]
        try:
            import zarr

            with zarr.config.set({"async.concurrency": 32}):  # many small frame chunks: more writes in flight
                self._write(eid, episode)
        except Exception as exc:
            raise StoreError(f"{self.path}: writing episode {eid!r} failed (left incomplete): {exc}") from exc
        logger.debug("wrote episode %s (%.2f s) to %s", eid, episode.duration_s, self.path)
        return eid

    def _frames(self, stream: ImageStream) -> np.ndarray:
        if self.image_size is None:
            return stream.frames
        from polyumi.learning.data.features import resize_image

        s = self.image_size
        if stream.frames.shape[1:3] == (s, s):
            return stream.frames
        return np.stack([resize_image(f, s) for f in stream.frames])

    def _write(self, eid: str, ep: EpisodeData) -> None:
        g = self._episodes.create_group(eid)
        attrs = ep.meta.to_attrs()
        attrs.update(
            {"duration_s": ep.duration_s, "uid": uuid.uuid4().hex, "image_size": self.image_size, "complete": False}
        )
        g.attrs.update(attrs)
        arrays: dict[str, dict[str, Any]] = {}

        def put(group: Any, name: str, data: np.ndarray, chunks: tuple[int, ...], dtype: str, small: bool) -> None:
            data = np.ascontiguousarray(data, dtype=dtype)
            arr = group.create_array(name, shape=data.shape, chunks=chunks, dtype=dtype, config=ARRAY_CONFIG)
            if data.size:
                arr[...] = data
            rec: dict[str, Any] = {"shape": list(data.shape)}
            if small:
                rec["sha256"] = array_digest(data)
            arrays[f"{group.basename}/{name}"] = rec

        for name in ("wrist", "tactile"):
            stream = getattr(ep, name)
            frames = self._frames(stream)
            sg = g.create_group(name)
            n, h, w, _ = frames.shape
            put(sg, "frames", frames, (1, h, w, 3), "uint8", small=False)
            put(sg, "t", stream.t, (max(n, 1),), "float64", small=True)
        ag = g.create_group("audio")
        m = int(ep.audio.pcm.shape[0])
        put(ag, "pcm", ep.audio.pcm, (AUDIO_CHUNK,), "int16", small=False)
        if ep.audio.anchors is not None:
            k = ep.audio.anchors.shape[0]
            put(ag, "anchors", ep.audio.anchors, (k, 2), "float64", small=True)
        ag.attrs.update({"rate": ep.audio.rate, "t0": ep.audio.t0})
        pg = g.create_group("pose")
        n = ep.pose.t.shape[0]
        put(pg, "t", ep.pose.t, (n,), "float64", small=True)
        put(pg, "matrix", ep.pose.matrix, (n, 4, 4), "float64", small=True)
        gg = g.create_group("gripper")
        n = ep.gripper.t.shape[0]
        put(gg, "t", ep.gripper.t, (n,), "float64", small=True)
        put(gg, "width", ep.gripper.width, (n,), "float32", small=True)
        if ep.commands is not None:
            cg = g.create_group("commands")
            for name, dtype in COMMAND_DTYPES.items():  # each whole in one chunk
                data = getattr(ep.commands, name)
                put(cg, name, data, data.shape, dtype, small=True)
        n_frames = {cam: arrays[f"{cam}/frames"]["shape"][0] for cam in ("wrist", "tactile")}
        g.attrs.update({"arrays": arrays, "n_frames": n_frames, "n_samples": m})
        g.attrs["complete"] = True  # LAST: readers only see episodes whose every array is on disk

    def close(self) -> None:
        """Nothing is buffered (every add is on disk when it returns); closing releases the writer lock."""
        self._closed = True
        self._release()


def write_episodes(path: Path | str, episodes: list[EpisodeData] | tuple[EpisodeData, ...]) -> list[str]:
    """Convenience: append several episodes and return their ids."""
    with EpisodeStoreWriter(path) as w:
        return [w.add(e) for e in episodes]
