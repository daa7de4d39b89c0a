"""Observation and action features: the ONE place both the Dataset and deployment (load_policy) build them.

Anything a policy sees at training time is made here and nowhere else, so the robot computes exactly what the
model was trained on. docs/dataset.md documents every frame convention; in short:

* images: centre crop to a square, then ``cv2.INTER_AREA`` to 224×224 (``resize_image``), uint8 CHW (the
  model divides by 255 on its device: a batch crosses processes and the PCIe bus at a quarter of float32's size);
* audio: ``log_mel`` of the 0.5 s ending at t (see ``polyumi.learning.data.audio``);
* state s_t (16) = [p (3, workspace frame, m), rot6d(R) (6), gripper width (1, m), rot6d(R_0ᵀ R) (6)];
* action j (j = 0..15) = the pose at t + (j+1)/rate relative to the CURRENT pose:
  T_rel = T_t⁻¹ T_{t+(j+1)/rate} → [translation in the current EE frame (3), rot6d(R_rel) (6), w_j - w_t (1)].
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import numpy.typing as npt

from polyumi.learning.data.audio import (
    AUDIO_RATE,
    AUDIO_SAMPLES,
    AUDIO_WINDOW_S,
    HOP_LENGTH,
    N_FFT,
    N_FRAMES,
    N_MELS,
    WIN_LENGTH,
    log_mel,
)
from polyumi.learning.errors import DatasetError
from polyumi.learning.geometry import (
    interpolate_poses,
    make_pose,
    matrix_from_rot6d,
    pose_inverse,
    rot6d_from_matrix,
)

if TYPE_CHECKING:
    from polyumi.learning.store.reader import Episode

logger = logging.getLogger(__name__)

__all__ = [
    "ACTION_DIM",
    "ACTION_HORIZON",
    "ACTION_ROT6D_DIMS",
    "AUDIO_RATE",
    "AUDIO_SAMPLES",
    "AUDIO_WINDOW_S",
    "FEATURES_VERSION",
    "HISTORY",
    "HOP_LENGTH",
    "IMAGE_SIZE",
    "MODALITIES",
    "N_FFT",
    "N_FRAMES",
    "N_MELS",
    "RATE_HZ",
    "STATE_DIM",
    "STATE_ROT6D_DIMS",
    "WIN_LENGTH",
    "RawObservation",
    "action_chunk",
    "action_target",
    "action_times",
    "chunk_to_targets",
    "history_times",
    "image_to_chw",
    "log_mel",
    "model_inputs",
    "observation_at",
    "resize_image",
    "sample_at",
    "state_vector",
]

IMAGE_SIZE = 224
HISTORY = 2
RATE_HZ = 10.0
ACTION_HORIZON = 16
ACTION_DIM = 10
STATE_DIM = 16
#: The policies' input names (models/base.py imports this one definition).
MODALITIES: tuple[str, ...] = ("wrist", "tactile", "audio", "state")
#: Bump with ANY change to what this module or data/audio.py computes (it keys the cached normalizer statistics).
#: 2: rot6d dims identity-normalized; images uint8.
FEATURES_VERSION = 2
#: The rot6d components of the state (rot6d(R) and rot6d(R_0ᵀR)) and of the action (rot6d(R_rel)): unit-vector
#: entries already in [-1, 1], so they are not min/max-normalized (see normalize.py).
STATE_ROT6D_DIMS: tuple[int, ...] = (3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15)
ACTION_ROT6D_DIMS: tuple[int, ...] = (3, 4, 5, 6, 7, 8)


def resize_image(frame: npt.ArrayLike, size: int = IMAGE_SIZE) -> npt.NDArray[np.uint8]:
    """THE image resize contract: centre crop to a square (the shorter side), then cv2.INTER_AREA to size×size.

    Cropping keeps the aspect ratio, so contact shapes and scene geometry are not stretched differently for
    cameras of different aspect; INTER_AREA averages the source pixels under each output pixel, which does not
    alias when shrinking a 2.7K GoPro or 1.2 MP tactile frame 5–10× (bilinear would sample and shimmer).
    """
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
        raise DatasetError(f"image: expected (H, W, 3) uint8 RGB, got shape {f.shape} dtype {f.dtype}")
    if size < 1:
        raise DatasetError(f"image size: expected a positive integer, got {size}")
    h, w = f.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    sq = f[y0 : y0 + s, x0 : x0 + s]
    if s == size:
        return np.ascontiguousarray(sq)
    interp = cv2.INTER_AREA if s > size else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(np.ascontiguousarray(sq), (size, size), interpolation=interp), dtype=np.uint8)


def image_to_chw(frame: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """(S, S, 3) uint8 → (3, S, S) uint8, contiguous (the model converts to float / 255 on its device)."""
    return np.ascontiguousarray(frame.transpose(2, 0, 1), dtype=np.uint8)


def _poses(x: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2:] != (4, 4):
        raise DatasetError(f"{name}: expected (..., 4, 4) poses, got {p.shape}")
    return p


def _pose(x: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    p = np.asarray(x, dtype=np.float64)
    if p.shape != (4, 4):
        raise DatasetError(f"{name}: expected a (4, 4) pose, got {p.shape}")
    return p


def state_vector(pose: npt.ArrayLike, width: npt.ArrayLike, start_pose: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """s_t (16,) float32 = [p (3), rot6d(R) (6), width (1), rot6d(R_startᵀ R) (6)], all in the workspace frame.

    Batched too: poses (..., 4, 4) and widths (...) give (..., 16).
    """
    t = _poses(pose, "pose")
    w = np.broadcast_to(np.asarray(width, dtype=np.float64), t.shape[:-2])
    s = _pose(start_pose, "start_pose")
    r = t[..., :3, :3]
    rel = s[:3, :3].T @ r
    parts = [t[..., :3, 3], rot6d_from_matrix(r), w[..., None], rot6d_from_matrix(rel)]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def action_times(t: float, horizon: int = ACTION_HORIZON, rate_hz: float = RATE_HZ) -> npt.NDArray[np.float64]:
    """The times the chunk's actions refer to: t + (j+1)/rate for j = 0..horizon-1 (never the current pose)."""
    return float(t) + (np.arange(horizon, dtype=np.float64) + 1.0) / float(rate_hz)


def action_chunk(
    future_poses: npt.ArrayLike, future_widths: npt.ArrayLike, pose: npt.ArrayLike, width: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """(K, 10) float32: per future pose, [T_cur⁻¹ T_j translation (3), rot6d(R_rel) (6), w_j - w (1)].

    Batched too: future poses (..., K, 4, 4), widths (..., K), current poses (..., 4, 4), widths (...) give
    (..., K, 10).
    """
    fp = _poses(future_poses, "future_poses")
    fw = np.asarray(future_widths, dtype=np.float64)
    cur = _poses(pose, "pose")
    if fp.ndim < 3 or fw.shape != fp.shape[:-2] or cur.shape[:-2] != fp.shape[:-3]:
        raise DatasetError(
            f"action_chunk: expected poses (..., K, 4, 4), widths (..., K) and current poses (..., 4, 4), got "
            f"{fp.shape}, {fw.shape} and {cur.shape}"
        )
    w = np.broadcast_to(np.asarray(width, dtype=np.float64), cur.shape[:-2])
    rel = pose_inverse(cur)[..., None, :, :] @ fp
    parts = [rel[..., :3, 3], rot6d_from_matrix(rel[..., :3, :3]), (fw - w[..., None])[..., None]]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def chunk_to_targets(
    chunk: npt.ArrayLike, pose: npt.ArrayLike, width: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The inverse of action_chunk: absolute target poses (K, 4, 4) and widths (K,) from the pose at OBSERVATION time.

    The rotation passes through Gram–Schmidt, so any network output maps to valid rigid targets.
    """
    c = np.asarray(chunk, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != ACTION_DIM:
        raise DatasetError(f"chunk_to_targets: expected (K, {ACTION_DIM}), got {c.shape}")
    rel = make_pose(matrix_from_rot6d(c[:, 3:9]), c[:, :3])
    return _pose(pose, "pose")[None] @ rel, float(width) + c[:, 9]


@dataclass
class RawObservation:
    """What the robot (or a replayed episode) gives the policy at one step; histories are oldest first."""

    wrist: Sequence[np.ndarray]
    tactile: Sequence[np.ndarray]
    audio: np.ndarray
    poses: Sequence[np.ndarray]
    widths: Sequence[float]
    start_pose: np.ndarray


def model_inputs(
    obs: RawObservation, image_size: int = IMAGE_SIZE, modalities: Collection[str] = MODALITIES
) -> dict[str, np.ndarray]:
    """The model's UNnormalized inputs: wrist/tactile (H, 3, S, S) uint8, audio (3, 128, 48) float32, state (H, 16)
    float32. The models convert images to float / 255 on their device.

    Modalities not listed are zero-filled (same shapes and dtypes), which saves the image resize or log-mel for
    policies that do not use them.
    """
    h = len(obs.poses)
    if h < 1 or len(obs.widths) != h or len(obs.wrist) != h or len(obs.tactile) != h:
        raise DatasetError(
            f"observation: expected equal histories, got wrist {len(obs.wrist)}, tactile {len(obs.tactile)}, "
            f"poses {len(obs.poses)}, widths {len(obs.widths)}"
        )
    out: dict[str, np.ndarray] = {}
    for name in ("wrist", "tactile"):
        if name in modalities:
            out[name] = np.stack([image_to_chw(resize_image(f, image_size)) for f in getattr(obs, name)])
        else:
            out[name] = np.zeros((h, 3, image_size, image_size), dtype=np.uint8)
    out["audio"] = log_mel(obs.audio) if "audio" in modalities else np.zeros((3, N_MELS, N_FRAMES), np.float32)
    if "state" in modalities:
        out["state"] = state_vector(np.stack([np.asarray(p, dtype=np.float64) for p in obs.poses]),
                                    np.asarray(obs.widths, dtype=np.float64), obs.start_pose)
    else:
        out["state"] = np.zeros((h, STATE_DIM), np.float32)
    return out


def history_times(t: float, history: int = HISTORY, rate_hz: float = RATE_HZ) -> npt.NDArray[np.float64]:
    """The observation times t - k/rate for k = history-1 .. 0 (oldest first)."""
    return float(t) - (np.arange(history - 1, -1, -1, dtype=np.float64)) / float(rate_hz)


def frame_indices(frame_t: npt.NDArray[np.float64], times: npt.ArrayLike, t_obs: float) -> npt.NDArray[np.int64]:
    """Per history time, the latest frame at or before it; before the stream's first frame, its first frame —
    provided that one is at or before the observation time ``t_obs`` (so never a frame from after t_obs).
    """
    idx = np.searchsorted(frame_t, np.asarray(times, dtype=np.float64), side="right").astype(np.int64) - 1
    if frame_t.shape[0] == 0 or frame_t[0] > t_obs:
        first = float(frame_t[0]) if frame_t.size else None
        raise DatasetError(f"no frame at or before t={t_obs:.3f} s (first frame at {first})")
    return np.maximum(idx, 0)


def _pose_width(ep: Episode, times: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Interpolated poses (clamped slerp) and widths (linear, clamped) at ``times``: ONE call for all of them."""
    poses = interpolate_poses(ep.pose_t, ep.pose, times)
    widths = np.interp(times, ep.gripper_t, ep.gripper_width.astype(np.float64))
    return poses, widths


def _observation(
    ep: Episode,
    t: float,
    times: npt.NDArray[np.float64],
    poses: npt.NDArray[np.float64],
    widths: npt.NDArray[np.float64],
    modalities: Collection[str],
) -> RawObservation:
    history = times.shape[0]
    images: dict[str, list[np.ndarray]] = {}
    for name in ("wrist", "tactile"):
        stream = getattr(ep, name)
        if name in modalities:
            data = stream.get(frame_indices(stream.t, times, t))
            images[name] = [data[k] for k in range(history)]
        else:
            images[name] = [np.zeros((1, 1, 3), np.uint8)] * history
    audio = ep.audio.window(t, AUDIO_WINDOW_S) if "audio" in modalities else np.zeros(AUDIO_SAMPLES, np.float32)
    return RawObservation(
        wrist=images["wrist"],
        tactile=images["tactile"],
        audio=audio,
        poses=[poses[k] for k in range(history)],
        widths=[float(w) for w in widths],
        start_pose=ep.pose[0],
    )


def observation_at(
    ep: Episode,
    t: float,
    history: int = HISTORY,
    rate_hz: float = RATE_HZ,
    modalities: Collection[str] = MODALITIES,
) -> RawObservation:
    """The raw observation an episode gives at time t (the Dataset and replay both use it).

    Images: the latest frame at or before each history time (before a stream's first frame, that first frame,
    which is still not after t); poses: interpolate_poses (clamped); widths: linear, clamped; audio: the 0.5 s
    ending at t, zero-padded before the recording. Streams not in ``modalities`` are left as 1×1 black frames /
    silence (model_inputs zero-fills them anyway).
    """
    times = history_times(t, history, rate_hz)
    poses, widths = _pose_width(ep, times)
    return _observation(ep, t, times, poses, widths, modalities)


def sample_at(
    ep: Episode,
    t: float,
    history: int = HISTORY,
    rate_hz: float = RATE_HZ,
    horizon: int = ACTION_HORIZON,
    modalities: Collection[str] = MODALITIES,
) -> tuple[RawObservation, npt.NDArray[np.float32]]:
    """observation_at(ep, t) and action_target(ep, t) together, interpolating the poses of both in one call
    (the Dataset's per-sample path; the results are identical to calling the two)."""
    h_times = history_times(t, history, rate_hz)
    a_times = action_times(t, horizon, rate_hz)
    poses, widths = _pose_width(ep, np.concatenate([h_times, a_times]))
    obs = _observation(ep, t, h_times, poses[:history], widths[:history], modalities)
    # history_times ends at t itself: the current pose and width are the last history entries
    return obs, action_chunk(poses[history:], widths[history:], poses[history - 1], float(widths[history - 1]))


def action_target(
    ep: Episode, t: float, horizon: int = ACTION_HORIZON, rate_hz: float = RATE_HZ
) -> npt.NDArray[np.float32]:
    """The demonstrated action chunk (K, 10) at time t: poses at action_times, clamped (repeat the last pose)."""
    times = np.concatenate([[float(t)], action_times(t, horizon, rate_hz)])
    poses, widths = _pose_width(ep, times)
    return action_chunk(poses[1:], widths[1:], poses[0], float(widths[0]))
