"""Read an episode store: read-only, lazy (frames and audio stay in zarr until indexed), schema-checked.

``EpisodeStore`` refuses stores of another format or an unknown schema version with SchemaError, saying what
it reads; an episode whose metadata cannot be read is skipped with a warning (``skipped`` says why), and
``verify()`` checks every episode's arrays chunk by chunk. ``Episode`` objects pickle without their zarr handles:
the small arrays (timestamps, poses, widths) travel in the pickle, and the frame/audio arrays are reopened by path
in the process that next reads them (a DataLoader worker), once, then kept.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from polyumi.learning.data.audio import PCM_SCALE
from polyumi.learning.errors import SchemaError, StoreError
from polyumi.learning.store.schema import (
    COMMAND_DTYPES,
    FORMAT,
    READABLE_VERSIONS,
    CommandStream,
    EpisodeMeta,
    check_root_attrs,
    interp_extrapolate,
)

logger = logging.getLogger(__name__)

#: Arrays every schema-1 episode holds (``audio/anchors`` is optional), relative to the episode group.
EPISODE_ARRAYS = (
    "wrist/frames",
    "wrist/t",
    "tactile/frames",
    "tactile/t",
    "audio/pcm",
    "pose/t",
    "pose/matrix",
    "gripper/t",
    "gripper/width",
)
#: The optional arrays of a rollout's commands (``CommandStream``): all present or none.
COMMAND_ARRAYS = tuple(f"commands/{name}" for name in COMMAND_DTYPES)


def array_digest(data: npt.ArrayLike) -> str:
    """sha256 of an array's C-order bytes (the writer records it for the small arrays; verify() compares)."""
    return hashlib.sha256(np.ascontiguousarray(data).tobytes()).hexdigest()


def _local_path(node: Any) -> Path | None:
    """The folder of a zarr node in a local directory store (None for other stores: then no reopen by path)."""
    root = getattr(node.store, "root", None)
    return None if root is None else Path(root) / str(node.path)


class _LazyArray:
    """A zarr array opened by path on first use in each process and then kept (no per-read reopen, no LRU)."""

    def __init__(self, handle: Any) -> None:
        self.path = _local_path(handle)
        self._handle = handle
        self._pid = os.getpid()

    def get(self) -> Any:
        if self._handle is None or self._pid != os.getpid():
            import zarr

            if self.path is None:
                raise StoreError("an episode array of a non-local zarr store cannot be reopened after pickling")
            self._handle = zarr.open_array(str(self.path), mode="r", zarr_format=3)
            self._pid = os.getpid()
        return self._handle

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_handle": None, "_pid": -1}


class ImageArray:
    """A camera stream of an episode: ``t`` (N,) in memory, ``frames`` (N, H, W, 3) uint8 lazily in zarr.

    Reads that fail (a corrupt or unreadable chunk) raise StoreError naming the episode, the stream and the index.
    """

    def __init__(self, group: Any, *, episode_id: str = "?", stream: str = "images") -> None:
        frames = group["frames"]
        self._frames = _LazyArray(frames)
        self.t: npt.NDArray[np.float64] = np.asarray(group["t"][...], dtype=np.float64)
        self.shape: tuple[int, ...] = tuple(int(s) for s in frames.shape)
        self.episode_id = episode_id
        self.stream = stream

    @property
    def frames(self) -> Any:
        """The zarr array (index → numpy uint8), opened in this process on first use."""
        return self._frames.get()

    def __len__(self) -> int:
        return self.shape[0]

    def _error(self, what: object, exc: Exception) -> StoreError:
        return StoreError(
            f"episode {self.episode_id!r}: {self.stream} frame {what}: cannot read ({type(exc).__name__}: {exc}); "
            "EpisodeStore.verify() lists the damaged chunks"
        )

    def __getitem__(self, index: Any) -> np.ndarray:
        """Frames by index, slice or sorted index list -> numpy uint8."""
        try:
            return np.asarray(self.frames[index], dtype=np.uint8)
        except (IndexError, TypeError):
            raise
        except Exception as exc:
            raise self._error(index, exc) from exc

    def get(self, indices: npt.ArrayLike) -> np.ndarray:
        """Frames (K, H, W, 3) for any (possibly repeated, unsorted) index list, reading each chunk once."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        uniq, inverse = np.unique(idx, return_inverse=True)
        try:
            data = np.asarray(self.frames.get_orthogonal_selection((uniq,)), dtype=np.uint8)
        except IndexError:
            raise
        except Exception as exc:
            raise self._error(uniq.tolist(), exc) from exc
        return data[inverse]

    def index_at(self, times: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Per time, the index of the latest frame at or before it; -1 where there is none (never a future frame)."""
        return np.searchsorted(self.t, np.asarray(times, dtype=np.float64), side="right").astype(np.int64) - 1


class AudioArray:
    """The episode's mono 16 kHz audio: int16 ``pcm`` lazily in zarr, timed by anchors when present else t0 + i/rate."""

    def __init__(self, group: Any, *, episode_id: str = "?") -> None:
        pcm = group["pcm"]
        self._pcm = _LazyArray(pcm)
        attrs = dict(group.attrs)
        self.rate = int(attrs["rate"])
        self.t0 = float(attrs["t0"])
        self.anchors: npt.NDArray[np.float64] | None = (
            np.asarray(group["anchors"][...], dtype=np.float64) if "anchors" in group else None
        )
        self.n_samples = int(pcm.shape[0])
        self.episode_id = episode_id

    @property
    def pcm(self) -> Any:
        """The zarr int16 array, opened in this process on first use."""
        return self._pcm.get()

    def __len__(self) -> int:
        return self.n_samples

    def time_of(self, sample_index: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Episode time of (fractional) sample indices; anchors extrapolate with their end segments' slopes."""
        i = np.asarray(sample_index, dtype=np.float64)
        if self.anchors is None:
            return self.t0 + i / self.rate
        return np.asarray(interp_extrapolate(i, self.anchors[:, 0], self.anchors[:, 1]), dtype=np.float64)

    def index_at(self, t: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The (fractional) sample index at episode time ``t``: the inverse of time_of."""
        ta = np.asarray(t, dtype=np.float64)
        if self.anchors is None:
            return (ta - self.t0) * self.rate
        return np.asarray(interp_extrapolate(ta, self.anchors[:, 1], self.anchors[:, 0]), dtype=np.float64)

    def _read(self, lo: int, hi: int) -> npt.NDArray[np.float32]:
        try:
            return np.asarray(self.pcm[lo:hi], dtype=np.float32) / np.float32(PCM_SCALE)
        except Exception as exc:
            raise StoreError(
                f"episode {self.episode_id!r}: audio samples {lo}..{hi}: cannot read ({type(exc).__name__}: {exc}); "
                "EpisodeStore.verify() lists the damaged chunks"
            ) from exc

    def window(self, t_end: float, seconds: float) -> npt.NDArray[np.float32]:
        """The ``round(seconds*rate)`` samples ending with the last sample at or before ``t_end``, float32 in [-1, 1].

        Zero-padded where the window reaches before the recording's start (or past its end).
        """
        n = round(seconds * self.rate)
        end = int(np.floor(float(self.index_at(t_end)) + 1e-9)) + 1  # exclusive; the sample at t_end is included
        start = end - n
        out = np.zeros(n, dtype=np.float32)
        lo, hi = max(start, 0), min(end, self.n_samples)
        if hi > lo:
            out[lo - start : hi - start] = self._read(lo, hi)
        return out

    def samples(self) -> npt.NDArray[np.float32]:
        """All samples as float32 in [-1, 1] (reads the whole stream)."""
        return self._read(0, self.n_samples)


class Episode:
    """One complete episode; poses, widths and timestamps are loaded, frames and audio stay in zarr.

    Pickles without zarr handles (a DataLoader worker reopens the big arrays by path, once per process).
    """

    def __init__(self, episode_id: str, group: Any) -> None:
        self.id = episode_id
        try:
            attrs = dict(group.attrs)
            self.attrs = attrs
            self.meta = EpisodeMeta.from_attrs(attrs)
            self.duration_s = float(attrs["duration_s"])
            self.uid = str(attrs.get("uid", ""))
            self.wrist = ImageArray(group["wrist"], episode_id=episode_id, stream="wrist")
            self.tactile = ImageArray(group["tactile"], episode_id=episode_id, stream="tactile")
            self.audio = AudioArray(group["audio"], episode_id=episode_id)
            self.pose_t: npt.NDArray[np.float64] = np.asarray(group["pose/t"][...], dtype=np.float64)
            self.pose: npt.NDArray[np.float64] = np.asarray(group["pose/matrix"][...], dtype=np.float64)
            self.gripper_t: npt.NDArray[np.float64] = np.asarray(group["gripper/t"][...], dtype=np.float64)
            self.gripper_width: npt.NDArray[np.float32] = np.asarray(group["gripper/width"][...], dtype=np.float32)
            #: What the robot was told (rollouts only; None for demonstrations).
            self.commands: CommandStream | None = None
            if "commands" in group:
                cg = group["commands"]
                self.commands = CommandStream(**{k: np.asarray(cg[k][...]) for k in COMMAND_DTYPES})
        except StoreError:
            raise
        except Exception as exc:  # a missing array or attr, or a chunk that does not decode
            raise StoreError(f"episode {episode_id!r}: does not follow schema 1: {type(exc).__name__}: {exc}") from exc

    def __repr__(self) -> str:
        return f"Episode({self.id!r}, task={self.meta.task!r}, {self.duration_s:.2f} s)"

    def start_pose(self) -> npt.NDArray[np.float64]:
        """The episode's first end-effector pose (the reference of the state's relative rotation)."""
        return np.asarray(self.pose[0], dtype=np.float64)


class EpisodeStore:
    """A read-only view of an episode store; ``ids()`` lists complete episodes only (incomplete ones warn)."""

    def __init__(self, path: Path | str) -> None:
        import zarr

        self.path = Path(path)
        if not self.path.exists():
            raise StoreError(f"{self.path}: no episode store there")
        if not (self.path / "zarr.json").exists():
            if (self.path / ".zgroup").exists():
                raise SchemaError(
                    f"{self.path}: a zarr format 2 store; this code reads zarr format 3 {FORMAT} "
                    f"schema versions {list(READABLE_VERSIONS)}"
                )
            raise SchemaError(
                f"{self.path}: not a zarr v3 store; this code reads {FORMAT} schema versions {list(READABLE_VERSIONS)}"
            )
        try:
            root = zarr.open_group(str(self.path), mode="r", zarr_format=3)
            attrs = dict(root.attrs)
        except Exception as exc:
            raise StoreError(f"{self.path}: cannot open the episode store: {exc}") from exc
        self.schema_version: int = check_root_attrs(attrs, self.path)
        self.attrs = attrs
        self._root: Any = root
        #: Episodes left out of ids(), with the reason (incomplete write, unreadable metadata).
        self.skipped: dict[str, str] = {}
        self._attrs: dict[str, dict[str, Any]] = {}
        self._ids = self._scan()

    def _scan(self) -> list[str]:
        episodes_dir = self.path / "episodes"
        if not (episodes_dir / "zarr.json").exists():
            return []
        try:
            eps = self._root["episodes"]
        except Exception as exc:
            raise StoreError(f"{self.path}: cannot open the episodes group: {type(exc).__name__}: {exc}") from exc
        # Every sub-folder is an episode; listing folders (not zarr's group_keys) lets ONE corrupt zarr.json be
        # skipped with a warning instead of making the whole store unopenable.
        names = sorted(p.name for p in episodes_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
        ids: list[str] = []
        for name in names:
            try:
                attrs = dict(eps[name].attrs)
            except Exception as exc:
                reason = f"unreadable metadata ({type(exc).__name__}: {exc})"
                self.skipped[name] = reason
                logger.warning("%s: skipping episode %s: %s", self.path, name, reason)
                continue
            if attrs.get("complete") is True:
                ids.append(name)
                self._attrs[name] = attrs
            else:
                self.skipped[name] = "incomplete (its write did not finish)"
                logger.warning("%s: skipping incomplete episode %s (its write did not finish)", self.path, name)
        return ids

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (EpisodeStore, (self.path,))

    def __len__(self) -> int:
        return len(self._ids)

    def ids(self) -> list[str]:
        """Sorted ids of the complete episodes."""
        return list(self._ids)

    def episode(self, key: int | str) -> Episode:
        """An episode by position in ids() or by id."""
        if isinstance(key, (int, np.integer)):
            if not -len(self._ids) <= int(key) < len(self._ids):
                raise StoreError(f"{self.path}: episode index expected in [0, {len(self._ids)}), got {key}")
            eid = self._ids[int(key)]
        else:
            eid = str(key)
            if eid not in self._attrs:
                raise StoreError(f"{self.path}: no complete episode {eid!r} (have {len(self._ids)})")
        try:
            group = self._root["episodes"][eid]
        except Exception as exc:
            raise StoreError(f"episode {eid!r}: cannot open: {type(exc).__name__}: {exc}") from exc
        return Episode(eid, group)

    def episode_attrs(self, key: str) -> dict[str, Any]:
        """An episode's attrs without opening its arrays (cheap: for splits and summaries)."""
        if key not in self._attrs:
            raise StoreError(f"{self.path}: no complete episode {key!r}")
        return dict(self._attrs[key])

    def __iter__(self) -> Any:
        return (self.episode(i) for i in self._ids)

    def __repr__(self) -> str:
        return f"EpisodeStore({str(self.path)!r}, {len(self)} episodes, schema {self.schema_version})"

    def verify(self, *, deep: bool = False) -> list[str]:
        """Problems found, one line each (empty: the store is intact).

        Checks every episode: skipped ones (incomplete, unreadable metadata); each schema array exists with the
        shape recorded in the episode's ``arrays`` attr; every chunk of every array is on disk (zarr reads a
        missing chunk silently as zeros, i.e. a lost frame would look black); the small arrays' sha256 digests
        match; the timestamps match the frame counts. ``deep=True`` also decodes every chunk (reads the data).
        """
        problems = [f"episode {eid!r}: {why}" for eid, why in sorted(self.skipped.items())]
        for eid in self._ids:
            problems.extend(self._verify_episode(eid, deep))
        return problems

    def _verify_episode(self, eid: str, deep: bool) -> list[str]:
        out: list[str] = []
        recorded: dict[str, Any] = dict(self._attrs[eid].get("arrays") or {})
        if not recorded:
            out.append(f"episode {eid!r}: no 'arrays' attr (written before verify() existed): shapes not checked")
        try:
            group = self._root["episodes"][eid]
        except Exception as exc:
            return [f"episode {eid!r}: cannot open: {type(exc).__name__}: {exc}"]
        names = list(EPISODE_ARRAYS) + (["audio/anchors"] if "audio/anchors" in recorded else [])
        if any(name in recorded for name in COMMAND_ARRAYS):
            names += COMMAND_ARRAYS
        shapes: dict[str, tuple[int, ...]] = {}
        for name in names:
            where = f"episode {eid!r}: {name}"
            try:
                arr = group[name]
            except Exception as exc:
                out.append(f"{where}: missing or unreadable ({type(exc).__name__}: {exc})")
                continue
            shape = tuple(int(s) for s in arr.shape)
            shapes[name] = shape
            rec = recorded.get(name)
            if rec is not None and tuple(rec.get("shape", ())) != shape:
                out.append(f"{where}: expected shape {tuple(rec['shape'])} (recorded when written), got {shape}")
            try:
                have, total = int(arr.nchunks_initialized), int(arr.nchunks)
            except Exception as exc:
                out.append(f"{where}: cannot list chunks ({type(exc).__name__}: {exc})")
                continue
            if have != total and (total > 0 and np.prod(shape) > 0):
                out.append(f"{where}: {total - have} of {total} chunks missing on disk (they would read as zeros)")
            digest = rec.get("sha256") if rec is not None else None
            if digest is not None:
                try:
                    if array_digest(arr[...]) != digest:
                        out.append(f"{where}: contents differ from the digest recorded when written")
                except Exception as exc:
                    out.append(f"{where}: cannot decode ({type(exc).__name__}: {exc})")
            elif deep:
                out.extend(f"{where}: {p}" for p in _decode_all(arr))
        for cam in ("wrist", "tactile"):
            f, t = shapes.get(f"{cam}/frames"), shapes.get(f"{cam}/t")
            if f is not None and t is not None and f[0] != t[0]:
                out.append(f"episode {eid!r}: {cam}: {f[0]} frames but {t[0]} timestamps")
        for a, b in (("pose/t", "pose/matrix"), ("gripper/t", "gripper/width"), ("commands/chunk_t", "commands/obs_t"),
                     ("commands/t", "commands/matrix"), ("commands/t", "commands/width"),
                     ("commands/t", "commands/chunk")):
            if a in shapes and b in shapes and shapes[a][0] != shapes[b][0]:
                out.append(f"episode {eid!r}: {a} has {shapes[a][0]} samples, {b} {shapes[b][0]}")
        return out



def _decode_all(arr: Any, batch: int = 16) -> list[str]:
    """Decode every chunk along the first axis, ``batch`` chunks per read (bounded memory); the bad index ranges."""
    step = max(int(arr.chunks[0]), 1)
    n = int(arr.shape[0])
    bad: list[str] = []
    for i in range(0, n, step * batch):
        try:
            arr[i : i + step * batch]
        except Exception:
            for j in range(i, min(i + step * batch, n), step):  # narrow it down to the chunk
                try:
                    arr[j : j + step]
                except Exception as exc:
                    bad.append(f"index {j}..{min(j + step, n) - 1}: cannot decode ({type(exc).__name__}: {exc})")
    return bad
