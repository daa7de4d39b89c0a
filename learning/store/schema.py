"""The episode store's schema (version 1): constants and the typed, validated in-memory form of one episode.

docs/episode-store.md describes the on-disk layout; this module is its executable half. Everything the writer
stores passes through these dataclasses, whose ``__post_init__`` checks shapes, dtypes, clocks and rigidity
so that a bad episode fails where it is made, with a message that says what was expected and what was given.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from polyumi.learning.data.audio import AUDIO_RATE, PCM_SCALE
from polyumi.learning.errors import SchemaError, StoreError
from polyumi.learning.geometry import rigidity_error

logger = logging.getLogger(__name__)

FORMAT = "polyumi-episodes"
SCHEMA_VERSION: int = 1
#: Versions this code reads (a v2 reader would list 1 here too and migrate on read; see docs/episode-store.md).
READABLE_VERSIONS: tuple[int, ...] = (1,)
#: How far a stored pose may be from a rigid transform (max |R^T R - I|, |det R - 1|, bottom row).
RIGID_TOL = 1e-4
#: Plausible gripper widths in metres; catches millimetres passed by mistake.
MAX_WIDTH_M = 0.5
MIN_WIDTH_M = -0.01
EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")
#: Audio samples per zarr chunk (1 s): a 0.5 s training window touches one or two chunks.
AUDIO_CHUNK = AUDIO_RATE
#: Clock checks (EpisodeData): every stream's first time lies in this window around the episode start (s).
#: Catches a unix/monotonic clock left unsubtracted (1.7e9 s) and milliseconds passed as seconds.
FIRST_TIME_RANGE_S = (-1.0, 5.0)
#: Every stream's span lies inside the pose span widened by this much (s), and the pose span ends within it of
#: the latest other stream: the Dataset samples on the pose span, so the streams must cover the same interval.
SPAN_SLACK_S = 1.0
#: Plausible median sample interval of a sampled stream (s): 10 kHz .. 1 Hz.
MEDIAN_INTERVAL_RANGE_S = (1e-4, 1.0)
#: Audio anchors: the implied sample rate may differ from AUDIO_RATE by at most this fraction (clock drift is ppm).
ANCHOR_RATE_TOL = 0.05


def _times(t: npt.ArrayLike, n: int, name: str) -> npt.NDArray[np.float64]:
    ta = np.asarray(t)
    if ta.ndim != 1 or ta.shape[0] != n:
        raise StoreError(f"{name}: expected shape ({n},) matching the samples, got {ta.shape}")
    if not np.issubdtype(ta.dtype, np.floating) and not np.issubdtype(ta.dtype, np.integer):
        raise StoreError(f"{name}: expected float seconds, got dtype {ta.dtype}")
    tf = ta.astype(np.float64)
    if not np.all(np.isfinite(tf)):
        raise StoreError(f"{name}: expected finite times, got {int(np.sum(~np.isfinite(tf)))} non-finite")
    if n > 1:
        d = np.diff(tf)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0))
            a, b = float(tf[i]), float(tf[i + 1])
            raise StoreError(f"{name}: expected strictly increasing times, got t[{i}]={a!r} then t[{i + 1}]={b!r}")
    return tf


def _rigid_poses(matrix: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    """(N>=1, 4, 4) finite float rigid transforms as float64, or StoreError naming `name`."""
    m = np.asarray(matrix)
    if m.ndim != 3 or m.shape[1:] != (4, 4) or m.shape[0] < 1:
        raise StoreError(f"{name}: expected (N>=1, 4, 4), got {m.shape}")
    if not np.issubdtype(m.dtype, np.floating):
        raise StoreError(f"{name}: expected float, got dtype {m.dtype}")
    m = m.astype(np.float64)
    if not np.all(np.isfinite(m)):
        raise StoreError(f"{name}: expected finite values, got NaN or inf")
    err = rigidity_error(m)
    if np.any(err > RIGID_TOL):
        i = int(np.argmax(err))
        raise StoreError(
            f"{name}[{i}]: expected a rigid transform (orthonormal R, det +1, bottom row 0 0 0 1, "
            f"tolerance {RIGID_TOL}), got error {float(err[i]):.3g}"
        )
    return m


def check_root_attrs(attrs: dict[str, Any], path: Path | str) -> int:
    """The schema version of an existing store's root attrs, or SchemaError saying what this code reads."""
    fmt = attrs.get("format")
    if fmt != FORMAT:
        raise SchemaError(
            f"{path}: expected format {FORMAT!r} (schema versions {list(READABLE_VERSIONS)}), got {fmt!r}"
        )
    ver = attrs.get("schema_version")
    if not isinstance(ver, int) or ver not in READABLE_VERSIONS:
        newer = isinstance(ver, int) and ver > SCHEMA_VERSION
        raise SchemaError(
            f"{path}: expected {FORMAT} schema_version in {list(READABLE_VERSIONS)}, got {ver!r}"
            + (" (written by a newer polyumi: upgrade to read it)" if newer else "")
        )
    return ver


@dataclass
class ImageStream:
    """A camera's frames: (N, H, W, 3) uint8 RGB and their times (N,) float64 s, strictly increasing."""

    frames: np.ndarray
    t: np.ndarray
    name: str = "images"

    def __post_init__(self) -> None:
        f = self.frames
        if not isinstance(f, np.ndarray):
            raise StoreError(f"{self.name}.frames: expected a numpy array, got {type(f).__name__}")
        if f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] < 1 or f.shape[1] < 1 or f.shape[2] < 1:
            raise StoreError(f"{self.name}.frames: expected (N>=1, H, W, 3) RGB, got shape {f.shape}")
        if f.dtype != np.uint8:
            raise StoreError(f"{self.name}.frames: expected dtype uint8 RGB, got {f.dtype}")
        self.t = _times(self.t, f.shape[0], f"{self.name}.t")


@dataclass
class AudioStream:
    """Mono contact audio at 16 kHz: pcm (M,) int16, or float in [-1, 1] (stored as int16).

    ``t0`` is the time of sample 0 on the episode timeline; ``anchors`` (K, 2) = (sample index, time) pairs, when
    the sync stage measured drift, give the time of any sample by piecewise-linear interpolation instead.
    """

    pcm: np.ndarray
    rate: int = AUDIO_RATE
    t0: float = 0.0
    anchors: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = self.pcm
        if not isinstance(p, np.ndarray) or p.ndim != 1:
            raise StoreError(f"audio.pcm: expected a 1-D mono array, got {getattr(p, 'shape', type(p).__name__)}")
        if p.dtype == np.int16:
            pass
        elif np.issubdtype(p.dtype, np.floating):
            if p.size and not np.all(np.isfinite(p)):
                raise StoreError("audio.pcm: expected finite samples, got NaN or inf")
            peak = float(np.max(np.abs(p))) if p.size else 0.0
            if peak > 1.0 + 1e-6:
                raise StoreError(f"audio.pcm: expected float samples in [-1, 1], got peak {peak:.3g}")
            # The same 32768 full scale as reading (x / 32768): exact round trip; +1.0 clips to 32767.
            self.pcm = np.clip(np.round(p.astype(np.float64) * PCM_SCALE), -32768, 32767).astype(np.int16)
        else:
            raise StoreError(f"audio.pcm: expected int16 or float in [-1, 1], got dtype {p.dtype}")
        if int(self.rate) != AUDIO_RATE:
            raise StoreError(f"audio.rate: expected {AUDIO_RATE} Hz (resample before storing), got {self.rate}")
        self.rate = int(self.rate)
        if not math.isfinite(float(self.t0)):
            raise StoreError(f"audio.t0: expected a finite time, got {self.t0}")
        self.t0 = float(self.t0)
        if self.anchors is not None:
            a = np.asarray(self.anchors, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 2:
                raise StoreError(f"audio.anchors: expected (K>=2, 2) (sample index, time), got {a.shape}")
            if np.any(np.diff(a[:, 0]) <= 0) or np.any(np.diff(a[:, 1]) <= 0):
                raise StoreError("audio.anchors: expected sample indices and times both strictly increasing")
            self.anchors = a


@dataclass
class PoseStream:
    """End-effector (TCP) poses in the episode's workspace frame: t (N,) s and matrix (N, 4, 4) rigid, metres."""

    t: np.ndarray
    matrix: np.ndarray

    def __post_init__(self) -> None:
        self.matrix = _rigid_poses(self.matrix, "pose.matrix")
        self.t = _times(self.t, self.matrix.shape[0], "pose.t")


@dataclass
class GripperStream:
    """Gripper opening: t (N,) s and width (N,) metres (stored float32)."""

    t: np.ndarray
    width: np.ndarray

    def __post_init__(self) -> None:
        w = np.asarray(self.width)
        if w.ndim != 1 or w.shape[0] < 1:
            raise StoreError(f"gripper.width: expected (N>=1,), got {w.shape}")
        if not (np.issubdtype(w.dtype, np.floating) or np.issubdtype(w.dtype, np.integer)):
            raise StoreError(f"gripper.width: expected float metres, got dtype {w.dtype}")
        wf = w.astype(np.float32)
        if not np.all(np.isfinite(wf)):
            raise StoreError("gripper.width: expected finite widths, got NaN or inf")
        lo, hi = float(wf.min()), float(wf.max())
        if lo < MIN_WIDTH_M or hi > MAX_WIDTH_M:
            raise StoreError(
                f"gripper.width: expected metres in [{MIN_WIDTH_M}, {MAX_WIDTH_M}], got [{lo:.4g}, {hi:.4g}]"
            )
        self.width = wf
        self.t = _times(self.t, wf.shape[0], "gripper.t")


#: A CommandStream's arrays (its fields, in order) and the dtypes they are stored as (group ``commands/``).
COMMAND_DTYPES: dict[str, str] = {"chunk_t": "float64", "obs_t": "float64", "chunk": "int32", "t": "float64",
                                  "matrix": "float64", "width": "float32"}


@dataclass
class CommandStream:
    """What the robot was told (a rollout's, optional): every chunk's trajectory as it was sent to the arm.

    Per chunk c: ``chunk_t[c]`` when it was sent, ``obs_t[c]`` the time of the observation it was predicted from
    (``chunk_t - obs_t`` is its latency), both (C,) s. Per commanded point: ``chunk`` (K,) the chunk it belongs
    to (non-decreasing), ``t`` (K,) its time (increasing within a chunk), ``matrix`` (K, 4, 4) the absolute TCP
    target, ``width`` (K,) the finger target in metres, NaN where none was commanded. A chunk replaces the one
    before from its ``chunk_t`` on, so the target in force at time t is the newest chunk sent at or before t.
    """

    chunk_t: np.ndarray
    obs_t: np.ndarray
    chunk: np.ndarray
    t: np.ndarray
    matrix: np.ndarray
    width: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.chunk_t).shape[0] if np.ndim(self.chunk_t) == 1 else 0
        if c < 1:
            raise StoreError(f"commands.chunk_t: expected (C>=1,) send times, got shape {np.shape(self.chunk_t)}")
        self.chunk_t = _times(self.chunk_t, c, "commands.chunk_t")
        obs = np.asarray(self.obs_t, dtype=np.float64)
        if obs.shape != (c,) or not np.all(np.isfinite(obs)) or np.any(obs > self.chunk_t + 1e-9):
            raise StoreError(f"commands.obs_t: expected ({c},) finite times, each at or before its chunk_t")
        self.obs_t = obs
        self.matrix = _rigid_poses(self.matrix, "commands.matrix")
        k = self.matrix.shape[0]
        idx = np.asarray(self.chunk)
        if idx.shape != (k,) or not np.issubdtype(idx.dtype, np.integer):
            raise StoreError(f"commands.chunk: expected ({k},) integer chunk indices, got {idx.shape} {idx.dtype}")
        if k and (idx[0] < 0 or idx[-1] >= c or np.any(np.diff(idx) < 0)):
            raise StoreError(f"commands.chunk: expected non-decreasing indices in [0, {c}), got [{idx.min()}, "
                             f"{idx.max()}]")
        self.chunk = idx.astype(np.int32)
        t = np.asarray(self.t, dtype=np.float64)
        if t.shape != (k,) or not np.all(np.isfinite(t)):
            raise StoreError(f"commands.t: expected ({k},) finite times, got {t.shape}")
        same = np.diff(self.chunk) == 0
        if np.any(np.diff(t)[same] <= 0):
            raise StoreError("commands.t: expected strictly increasing times within each chunk")
        self.t = t
        w = np.asarray(self.width, dtype=np.float32)
        finite = w[np.isfinite(w)] if w.shape == (k,) else w
        if w.shape != (k,) or np.any(np.isinf(w)) or (finite.size and (finite.min() < MIN_WIDTH_M
                                                                      or finite.max() > MAX_WIDTH_M)):
            raise StoreError(f"commands.width: expected ({k},) metres in [{MIN_WIDTH_M}, {MAX_WIDTH_M}] or NaN")
        self.width = w


@dataclass
class EpisodeMeta:
    """What an episode is: the task, optional class label / scene / outcome, and free-form quality and provenance.

    ``provenance`` should say where the episode came from (source sessions, digests, software version) so a
    trained policy can be traced back to its recordings. Everything must be JSON-serialisable.
    """

    task: str
    label: str | None = None
    scene: str | None = None
    success: bool | None = None
    quality: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise StoreError(f"meta.task: expected a non-empty string, got {self.task!r}")
        for name in ("label", "scene"):
            v = getattr(self, name)
            if v is not None and not isinstance(v, str):
                raise StoreError(f"meta.{name}: expected a string or None, got {type(v).__name__}")
        if self.success is not None and not isinstance(self.success, bool):
            raise StoreError(f"meta.success: expected a bool or None, got {type(self.success).__name__}")
        for name in ("quality", "provenance"):
            if not isinstance(getattr(self, name), dict):
                raise StoreError(f"meta.{name}: expected a dict, got {type(getattr(self, name)).__name__}")

    def to_attrs(self) -> dict[str, Any]:
        """The episode group's metadata attrs (the writer adds duration_s, uid and complete)."""
        return {
            "task": self.task,
            "label": self.label,
            "scene": self.scene,
            "success": self.success,
            "quality": dict(self.quality),
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> EpisodeMeta:
        """Rebuild the metadata from an episode group's attrs."""
        try:
            return cls(
                task=attrs["task"],
                label=attrs.get("label"),
                scene=attrs.get("scene"),
                success=attrs.get("success"),
                quality=dict(attrs.get("quality") or {}),
                provenance=dict(attrs.get("provenance") or {}),
            )
        except KeyError as exc:
            raise StoreError(f"episode attrs: expected key {exc}, got keys {sorted(attrs)}") from exc


@dataclass
class EpisodeData:
    """One aligned demonstration, ready to write: every stream on the same episode timeline (t=0 = start)."""

    wrist: ImageStream
    tactile: ImageStream
    audio: AudioStream
    pose: PoseStream
    gripper: GripperStream
    meta: EpisodeMeta
    commands: CommandStream | None = None  # rollouts: what the robot was told (absent in demonstrations)

    def __post_init__(self) -> None:
        for name, cls in (
            ("wrist", ImageStream),
            ("tactile", ImageStream),
            ("audio", AudioStream),
            ("pose", PoseStream),
            ("gripper", GripperStream),
            ("meta", EpisodeMeta),
        ):
            v = getattr(self, name)
            if not isinstance(v, cls):
                raise StoreError(f"episode.{name}: expected {cls.__name__}, got {type(v).__name__}")
        if self.commands is not None and not isinstance(self.commands, CommandStream):
            raise StoreError(f"episode.commands: expected CommandStream or None, got {type(self.commands).__name__}")
        self.wrist.name = "wrist"
        self.tactile.name = "tactile"
        self._check_clocks()

    def audio_span(self) -> tuple[float, float] | None:
        """(time of the first sample, time of the last sample) on the episode timeline; None without samples."""
        m = int(self.audio.pcm.size)
        if m == 0:
            return None
        if self.audio.anchors is not None:
            a = self.audio.anchors
            ends = interp_extrapolate(np.array([0.0, float(m - 1)]), a[:, 0], a[:, 1])
            return float(ends[0]), float(ends[1])
        return self.audio.t0, self.audio.t0 + (m - 1) / self.audio.rate

    def _check_clocks(self) -> None:
        """All streams on ONE episode timeline in seconds (t=0 = start): near-zero starts, overlapping spans,
        plausible sample intervals. Host processing writes these stores, so this is the guard against a clock
        left unsubtracted or a unit mix-up (the Dataset would otherwise build a grid of billions of samples)."""
        lo, hi = FIRST_TIME_RANGE_S
        streams = {
            "wrist.t": self.wrist.t,
            "tactile.t": self.tactile.t,
            "pose.t": self.pose.t,
            "gripper.t": self.gripper.t,
        }
        spans: dict[str, tuple[float, float]] = {k: (float(t[0]), float(t[-1])) for k, t in streams.items()}
        audio = self.audio_span()
        if audio is not None:
            spans["audio"] = audio
        if self.commands is not None:  # when chunks were sent (their targets may run past the end)
            spans["commands.chunk_t"] = (float(self.commands.chunk_t[0]), float(self.commands.chunk_t[-1]))
        for name, (first, _) in spans.items():
            if not lo <= first <= hi:
                raise StoreError(
                    f"{name}: expected the first time within [{lo:g}, {hi:g}] s of the episode start (t=0), got "
                    f"{first:.6g} s; subtract the episode's start time (seconds on the episode timeline)"
                )
        imin, imax = MEDIAN_INTERVAL_RANGE_S
        for name, t in streams.items():
            if t.shape[0] < 2:
                continue
            med = float(np.median(np.diff(t)))
            if not imin <= med <= imax:
                raise StoreError(
                    f"{name}: expected a median sample interval in [{imin:g}, {imax:g}] s, got {med:.6g} s; "
                    "expected seconds on the episode timeline"
                )
        if self.audio.anchors is not None:
            a = self.audio.anchors
            rate = float((a[-1, 0] - a[0, 0]) / (a[-1, 1] - a[0, 1]))
            if abs(rate / self.audio.rate - 1.0) > ANCHOR_RATE_TOL:
                raise StoreError(
                    f"audio.anchors: expected about {self.audio.rate} samples per second of time "
                    f"(within {ANCHOR_RATE_TOL:.0%}), got {rate:.6g}; expected times in seconds"
                )
        p0, p1 = spans["pose.t"]
        for name, (first, last) in spans.items():
            if name == "pose.t":
                continue
            if first < p0 - SPAN_SLACK_S or last > p1 + SPAN_SLACK_S:
                raise StoreError(
                    f"{name}: expected a span inside the pose span [{p0:.6g}, {p1:.6g}] s ± {SPAN_SLACK_S:g} s, "
                    f"got [{first:.6g}, {last:.6g}] s; every stream must be on the same episode timeline"
                )
        latest = max(last for name, (_, last) in spans.items() if name != "pose.t")
        if p1 > latest + SPAN_SLACK_S:
            raise StoreError(
                f"pose.t: expected the pose span to end within {SPAN_SLACK_S:g} s of the other streams' last time "
                f"({latest:.6g} s), got {p1:.6g} s; every stream must be on the same episode timeline"
            )

    @property
    def duration_s(self) -> float:
        """The time of the latest sample of any stream (t=0 is the episode start; audio: its last sample)."""
        ends = [float(self.wrist.t[-1]), float(self.tactile.t[-1]), float(self.pose.t[-1]), float(self.gripper.t[-1])]
        audio = self.audio_span()
        if audio is not None:
            ends.append(audio[1])
        return max(ends)


def interp_extrapolate(x: npt.NDArray[np.float64], xp: npt.NDArray[np.float64], fp: npt.NDArray[np.float64]) -> Any:
    """np.interp, extended past the ends with the end segments' slopes (how audio anchors time every sample)."""
    y = np.interp(x, xp, fp)
    lo_slope = (fp[1] - fp[0]) / (xp[1] - xp[0])
    hi_slope = (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
    y = np.where(x < xp[0], fp[0] + (x - xp[0]) * lo_slope, y)
    return np.where(x > xp[-1], fp[-1] + (x - xp[-1]) * hi_slope, y)
