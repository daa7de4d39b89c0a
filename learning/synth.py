"""Synthetic episode stores: for trying the stack out, and for tests that a policy uses the right modality.

Kinds (docs/dataset.md describes each):

* ``wipe``: a plausible demonstration: approach a board, press, wipe a marker line ~25 cm along the EE's x
  axis (the line disappears in the wrist view where it was wiped), lift. Tactile shows the contact blob while
  pressing; audio carries friction noise while wiping.
* ``audio-cue`` / ``tactile-cue``: the correct action depends on ONE modality only. The EE is still, then moves
  5 cm along its own +y (class 1) or −y (class 0) axis, then is still again. The class is carried for the whole
  episode by a loud tone (600 Hz vs 3.6 kHz) or by a large bright tactile blob (left vs right); every other
  stream is drawn from the same class-independent distribution, with the same timing, so nothing else leaks it.
* ``objects``: labelled grasps for classification: the object's class is visible only in the tactile imprint
  (flat / square / circle / triangle / N) and audible as a class-specific resonance, re-excited by an impact every
  0.15–0.2 s while the object is held (the paper shakes boxes at a 0.15 s period); ``meta.scene`` varies
  wrist background, lighting and noise, and every scene holds every class (so a split by scene keeps all classes).

Every episode uses randomness drawn in the same order whatever its class, so the class cannot leak through
timestamps, poses of the still phase or image statistics. A 4 s episode at 96×96 writes in well under a second.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from polyumi.learning.data.audio import AUDIO_RATE
from polyumi.learning.errors import ConfigError
from polyumi.learning.geometry import axis_angle_matrix, make_pose
from polyumi.learning.store.reader import EpisodeStore
from polyumi.learning.store.schema import (
    AudioStream,
    EpisodeData,
    EpisodeMeta,
    GripperStream,
    ImageStream,
    PoseStream,
)
from polyumi.learning.store.writer import EpisodeStoreWriter

logger = logging.getLogger(__name__)

KINDS = ("wipe", "audio-cue", "tactile-cue", "objects")
OBJECT_CLASSES = ("flat", "square", "circle", "triangle", "N")
WRIST_HZ = 30.0
TACTILE_HZ = 25.0
POSE_HZ = 100.0
GRIPPER_HZ = 50.0
#: Cue tasks: tone frequency per class (far apart on the mel scale: bands ~25 vs ~95 of 128).
CUE_TONES_HZ = (600.0, 3600.0)
CUE_SHIFT_M = 0.05
#: cue_samples keeps still-phase times whose demonstrated chunk moves at least this far along y.
CUE_MIN_SHIFT_M = 0.01

FloatArray = npt.NDArray[np.float64]


def _cue_timing(seconds: float) -> tuple[float, float]:
    """(move start, move duration): 1.5 s still then a 1 s move at 4 s; scaled down for shorter episodes."""
    return min(1.5, 0.375 * seconds), min(1.0, 0.25 * seconds)


def _stamps(rng: np.random.Generator, rate: float, seconds: float, jitter: float = 0.002) -> FloatArray:
    """Sample times at ``rate`` from ~0 to ``seconds`` with a random phase and jitter (strictly increasing)."""
    n = int(seconds * rate) + 1
    t = (np.arange(n) + rng.uniform(0.0, 0.3)) / rate + rng.uniform(-jitter, jitter, n)
    t = np.maximum.accumulate(np.clip(t, 0.0, None)) + np.arange(n) * 1e-7
    return np.asarray(t[t <= seconds], dtype=np.float64)


def _smoothstep(u: FloatArray) -> FloatArray:
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def _base_rotation(rng: np.random.Generator) -> FloatArray:
    """Gripper pointing down (EE z = world −z) with a random yaw of up to ±20°."""
    down = axis_angle_matrix([1.0, 0.0, 0.0], math.pi)
    yaw = axis_angle_matrix([0.0, 0.0, 1.0], rng.uniform(-0.35, 0.35))
    return yaw @ down


def _noise_image(rng: np.random.Generator, hw: tuple[int, int], base: npt.ArrayLike, amp: float) -> FloatArray:
    h, w = hw
    return np.asarray(base, dtype=np.float64)[None, None, :] + rng.normal(0.0, amp, (h, w, 3))


class _Noise:
    """Per-frame sensor noise drawn from a bank of precomputed unit-variance images (fast, same for every class)."""

    def __init__(self, rng: np.random.Generator, hw: tuple[int, int], bank: int = 16) -> None:
        self._rng = rng
        self._bank = rng.standard_normal((bank, hw[0], hw[1], 3)).astype(np.float32)

    def __call__(self, amp: float) -> npt.NDArray[np.float32]:
        return np.asarray(self._bank[int(self._rng.integers(0, self._bank.shape[0]))] * np.float32(amp), np.float32)


def _to_u8(x: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.uint8]:
    return np.asarray(np.clip(np.rint(x), 0, 255), dtype=np.uint8)


def _gel(rng: np.random.Generator, hw: tuple[int, int], tint: FloatArray | None = None) -> FloatArray:
    """The tactile sensor's background: a smooth gradient (the gel's illumination) plus fixed-pattern noise."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = np.stack([150 + 30 * xx, 120 + 25 * yy, 140 + 20 * (1 - xx)], axis=-1)
    if tint is not None:
        base = base + tint
    return base + rng.normal(0.0, 4.0, (h, w, 3))


def _blob(hw: tuple[int, int], cx: float, cy: float, radius: float) -> FloatArray:
    """A soft disc (h, w) in [0, 1] centred at (cx, cy) in pixel units."""
    h, w = hw
    yy, xx = np.mgrid[0:h, 0:w]
    d = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
    return np.asarray(np.clip((radius - d) / max(radius * 0.25, 1.0) + 0.5, 0.0, 1.0), dtype=np.float64)


def _pose_track(times: FloatArray, start: FloatArray, rot: FloatArray, offsets: FloatArray) -> FloatArray:
    """Poses at ``times``: fixed rotation, position start + offsets (n, 3) given in the EE frame."""
    p = start[None, :] + offsets @ rot.T
    return make_pose(np.broadcast_to(rot, (times.shape[0], 3, 3)), p)


# ---------------------------------------------------------------------------------------------------- cue kinds


def _cue_episode(
    rng: np.random.Generator,
    kind: str,
    seconds: float,
    hw: tuple[int, int],
    ep_index: int,
    force_class: int | None = None,
) -> EpisodeData:
    """One cue episode; ``force_class`` (tests) overrides the drawn class without changing any other draw."""
    c = int(rng.integers(0, 2))
    if force_class is not None:
        c = int(force_class)
    noise = _Noise(rng, hw)
    move_start, move_dur = _cue_timing(seconds)
    sign = 1.0 if c == 1 else -1.0
    # From here on, randomness is drawn identically for both classes; only `c`'s direct uses differ.
    rot = _base_rotation(rng)
    start = np.array([0.45, 0.0, 0.25]) + rng.uniform(-0.03, 0.03, 3)
    t_pose = _stamps(rng, POSE_HZ, seconds, 0.0005)
    shift = CUE_SHIFT_M * _smoothstep((t_pose - move_start) / move_dur)
    offsets = np.zeros((t_pose.shape[0], 3))
    offsets[:, 1] = sign * shift
    poses = _pose_track(t_pose, start, rot, offsets)
    t_grip = _stamps(rng, GRIPPER_HZ, seconds)
    width = np.full(t_grip.shape[0], 0.04) + rng.normal(0.0, 0.0005, t_grip.shape[0])

    # Wrist: a textured table seen from above; it slides with the EE's y motion (both directions equally likely).
    t_wrist = _stamps(rng, WRIST_HZ, seconds)
    h, w = hw
    tex = cv2.GaussianBlur(_noise_image(rng, (3 * h, 3 * w), [110, 100, 90], 40.0).astype(np.float32), (0, 0), 2.0)
    px_per_m = h / 0.15
    y_at_wrist = sign * CUE_SHIFT_M * _smoothstep((t_wrist - move_start) / move_dur)
    wrist = np.empty((t_wrist.shape[0], h, w, 3), np.uint8)
    for i, dy in enumerate(y_at_wrist):
        oy = h + round(dy * px_per_m)
        wrist[i] = _to_u8(tex[oy : oy + h, w : 2 * w] + noise(3.0))

    t_tac = _stamps(rng, TACTILE_HZ, seconds)
    gel = _gel(rng, hw)
    tactile = np.empty((t_tac.shape[0], h, w, 3), np.uint8)
    if kind == "tactile-cue":
        cx = w * (0.73 if c == 1 else 0.27)
        mark = _blob(hw, cx, h * 0.5, 0.22 * min(h, w))[..., None] * np.array([100.0, 120.0, 110.0])
        gel = gel + mark
    for i in range(t_tac.shape[0]):
        tactile[i] = _to_u8(gel + noise(3.0))

    n_audio = round(seconds * AUDIO_RATE)
    ta = np.arange(n_audio) / AUDIO_RATE
    hiss = rng.normal(0.0, 0.01, n_audio)
    phase = rng.uniform(0.0, 2 * math.pi)
    tone = 0.4 * np.sin(2 * math.pi * CUE_TONES_HZ[c] * ta + phase)
    audio = tone + hiss if kind == "audio-cue" else hiss
    meta = EpisodeMeta(
        task=kind,
        label=str(c),
        provenance={"synth": {"kind": kind, "move_start_s": move_start, "move_dur_s": move_dur, "index": ep_index}},
    )
    return EpisodeData(
        wrist=ImageStream(wrist, t_wrist),
        tactile=ImageStream(tactile, t_tac),
        audio=AudioStream(audio.astype(np.float32), t0=0.0),
        pose=PoseStream(t_pose, poses),
        gripper=GripperStream(t_grip, width),
        meta=meta,
    )


# --------------------------------------------------------------------------------------------------------- wipe


def _wipe_episode(rng: np.random.Generator, seconds: float, hw: tuple[int, int], ep_index: int) -> EpisodeData:
    h, w = hw
    noise = _Noise(rng, hw)
    rot = _base_rotation(rng)
    board_z = 0.0
    start = np.array([0.35, 0.0, 0.20]) + rng.uniform(-0.03, 0.03, 3)
    length = 0.25 + rng.uniform(-0.02, 0.02)
    # Phases (fractions of the episode): approach, press, wipe, lift.
    a_end, p_end, w_end = 0.2 * seconds, 0.3 * seconds, 0.8 * seconds
    hover = start[2] - board_z
    press = 0.004  # how far the EE pushes past first contact (the eraser's compliance)
    cam = 0.10  # the wrist camera's height above the contact point

    def offsets_at(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """EE-frame offsets from the start (EE z points down: +z is towards the board) and the contact force 0..1."""
        down = hover * _smoothstep(t / a_end) + press * _smoothstep((t - a_end) / (p_end - a_end))
        up = (hover + press) * _smoothstep((t - w_end) / (seconds - w_end))
        off = np.zeros((t.shape[0], 3))
        off[:, 0] = length * _smoothstep((t - p_end) / (w_end - p_end))
        off[:, 2] = down - up
        force = np.clip((off[:, 2] - hover + 0.001) / (press + 0.001), 0.0, 1.0)
        return off, force

    t_pose = _stamps(rng, POSE_HZ, seconds, 0.0005)
    off_pose, _ = offsets_at(t_pose)
    poses = _pose_track(t_pose, start, rot, off_pose)
    t_grip = _stamps(rng, GRIPPER_HZ, seconds)
    closing = _smoothstep(t_grip / (0.1 * seconds))
    width = np.clip(0.03 - 0.012 * closing, 0.0, None) + rng.normal(0, 2e-4, t_grip.shape[0])

    # The board in EE-x/EE-y coordinates (2 px per cm wider than the camera sees), with a marker line along x.
    res = w / 0.12  # px per metre at contact (the camera then sees 12 cm)
    bw, bh = int((length + 0.2) * res) + w, 2 * h
    board = cv2.GaussianBlur(_noise_image(rng, (bh, bw), [215, 215, 205], 6.0).astype(np.float32), (0, 0), 1.5)
    x0 = w // 2 + int(0.05 * res)
    line_y = bh // 2
    clean = board.copy()
    cv2.line(board, (x0, line_y), (x0 + int(length * res), line_y), (30, 60, 160), max(2, h // 24))
    t_wrist = _stamps(rng, WRIST_HZ, seconds)
    off_w, force_w = offsets_at(t_wrist)
    wrist = np.empty((t_wrist.shape[0], h, w, 3), np.uint8)
    erased_to = x0
    for i in range(t_wrist.shape[0]):
        cx = x0 + off_w[i, 0] * res
        if force_w[i] > 0.5 and cx > erased_to:
            y_lo, y_hi = line_y - h // 8, line_y + h // 8
            board[y_lo:y_hi, int(erased_to) : int(cx)] = clean[y_lo:y_hi, int(erased_to) : int(cx)]
            erased_to = int(cx)
        zoom = cam / (cam + max(hover - off_w[i, 2], 0.0))  # 1 at contact, smaller while hovering
        m = np.array([[zoom, 0.0, w / 2 - zoom * cx], [0.0, zoom, h / 2 - zoom * line_y]], dtype=np.float32)
        view = cv2.warpAffine(board, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        wrist[i] = _to_u8(view + noise(2.0))

    t_tac = _stamps(rng, TACTILE_HZ, seconds)
    _, force_t = offsets_at(t_tac)
    gel = _gel(rng, hw)
    tactile = np.empty((t_tac.shape[0], h, w, 3), np.uint8)
    moving = (t_tac > p_end) & (t_tac < w_end)
    for i in range(t_tac.shape[0]):
        shear = -0.06 * w if moving[i] else 0.0
        blob = _blob(hw, w / 2 + shear, h / 2, 0.3 * min(h, w))[..., None] * force_t[i]
        tactile[i] = _to_u8(gel + blob * np.array([70.0, 40.0, -30.0]) + noise(2.0))

    n_audio = round(seconds * AUDIO_RATE)
    ta = np.arange(n_audio) / AUDIO_RATE
    off_a, force_a = offsets_at(ta)
    speed = np.abs(np.gradient(off_a[:, 0], ta))
    friction = rng.normal(0.0, 1.0, n_audio)
    friction = np.convolve(friction, np.ones(8) / 8, mode="same")  # a little low-passed: brushy, not hissy
    audio = 0.6 * friction * force_a * np.clip(speed / 0.3, 0.0, 1.0) + rng.normal(0.0, 0.003, n_audio)
    meta = EpisodeMeta(
        task="wipe",
        success=True,
        provenance={"synth": {"kind": "wipe", "index": ep_index, "wipe_length_m": length}},
    )
    return EpisodeData(
        wrist=ImageStream(wrist, t_wrist),
        tactile=ImageStream(tactile, t_tac),
        audio=AudioStream(np.clip(audio, -1, 1).astype(np.float32)),
        pose=PoseStream(t_pose, poses),
        gripper=GripperStream(t_grip, width),
        meta=meta,
    )


# ------------------------------------------------------------------------------------------------------ objects


def _imprint(cls: str, hw: tuple[int, int]) -> FloatArray:
    """The object's contact pattern (h, w) in [0, 1] as pressed into the gel."""
    h, w = hw
    m = np.zeros((h, w), np.float32)
    c = (w // 2, h // 2)
    r = int(0.3 * min(h, w))
    if cls == "flat":
        m[:] = 0.6
    elif cls == "square":
        cv2.rectangle(m, (c[0] - r, c[1] - r), (c[0] + r, c[1] + r), 1.0, -1)
    elif cls == "circle":
        cv2.circle(m, c, r, 1.0, -1)
    elif cls == "triangle":
        pts = np.array([[c[0], c[1] - r], [c[0] - r, c[1] + r], [c[0] + r, c[1] + r]], np.int32)
        cv2.fillPoly(m, [pts], 1.0)
    else:  # "N"
        t = max(2, r // 3)
        cv2.line(m, (c[0] - r, c[1] + r), (c[0] - r, c[1] - r), 1.0, t)
        cv2.line(m, (c[0] - r, c[1] - r), (c[0] + r, c[1] + r), 1.0, t)
        cv2.line(m, (c[0] + r, c[1] + r), (c[0] + r, c[1] - r), 1.0, t)
    return cv2.GaussianBlur(m, (0, 0), 1.0).astype(np.float64)


def _objects_episode(
    rng: np.random.Generator, seconds: float, hw: tuple[int, int], cls: int, scene: int, ep_index: int
) -> EpisodeData:
    h, w = hw
    name = OBJECT_CLASSES[cls]
    srng = np.random.default_rng([scene, 7919])  # the scene's look: the same for every episode of the scene
    background = srng.uniform(40, 200, 3)
    light = srng.uniform(0.7, 1.3)
    noise_amp = srng.uniform(2.0, 10.0)
    hum = srng.uniform(0.002, 0.01)
    noise = _Noise(rng, hw)
    rot = _base_rotation(rng)
    start = np.array([0.45, 0.0, 0.22]) + rng.uniform(-0.03, 0.03, 3)
    contact_t = 0.35 * seconds + rng.uniform(-0.1, 0.1)
    release_t = 0.75 * seconds
    t_pose = _stamps(rng, POSE_HZ, seconds, 0.0005)
    off = np.zeros((t_pose.shape[0], 3))
    off[:, 2] = 0.1 * _smoothstep(t_pose / contact_t) - 0.1 * _smoothstep((t_pose - release_t) / (seconds - release_t))
    poses = _pose_track(t_pose, start, rot, off)
    t_grip = _stamps(rng, GRIPPER_HZ, seconds)
    closed = _smoothstep((t_grip - contact_t) / 0.3) - _smoothstep((t_grip - release_t) / 0.3)
    width = 0.08 - 0.05 * closed + rng.normal(0, 2e-4, t_grip.shape[0])

    t_wrist = _stamps(rng, WRIST_HZ, seconds)
    wrist_base = cv2.GaussianBlur(_noise_image(rng, hw, background, 25.0).astype(np.float32), (0, 0), 2.0) * light
    # The object as the wrist camera sees it: the same grey box for every class (its shape is hidden by the grip).
    cv2.rectangle(wrist_base, (w // 3, h // 3), (2 * w // 3, 2 * h // 3), (120 * light,) * 3, -1)
    wrist = np.stack([_to_u8(wrist_base + noise(noise_amp)) for _ in t_wrist])

    t_tac = _stamps(rng, TACTILE_HZ, seconds)
    gel = _gel(rng, hw) * light
    pattern = _imprint(name, hw)[..., None] * np.array([80.0, 50.0, -40.0])
    press = np.clip(_smoothstep((t_tac - contact_t) / 0.3) - _smoothstep((t_tac - release_t) / 0.3), 0, 1)
    tactile = np.stack(
        [_to_u8(gel + press[i] * pattern + noise(noise_amp * 0.5)) for i in range(t_tac.shape[0])]
    )

    n_audio = round(seconds * AUDIO_RATE)
    f0 = 400.0 * (1.9**cls)  # 400, 760, 1444, 2744, 5213 Hz: each class rings at its own resonance
    # The held object is shaken: an impact every 0.15-0.2 s from contact to release re-excites the resonance, so
    # every 0.5 s window of the contact phase carries the class. A fixed number of draws (class-independent).
    max_hits = int(seconds / 0.15) + 2
    gaps = rng.uniform(0.15, 0.2, max_hits)
    amps = rng.uniform(0.3, 0.55, max_hits)
    hits = contact_t + np.concatenate([[0.0], np.cumsum(gaps[:-1])])
    audio = rng.normal(0.0, hum, n_audio)
    for t_hit, amp in zip(hits, amps, strict=True):
        if t_hit >= release_t:
            break
        i0 = int(t_hit * AUDIO_RATE)
        seg = np.arange(min(n_audio - i0, int(0.6 * AUDIO_RATE))) / AUDIO_RATE
        ring = np.exp(-seg / 0.12) * np.sin(2 * math.pi * f0 * seg) + 0.3 * np.exp(-seg / 0.06) * np.sin(
            2 * math.pi * 2.7 * f0 * seg
        )
        audio[i0 : i0 + seg.size] += amp * ring
    meta = EpisodeMeta(
        task="grasp-object",
        label=name,
        scene=f"scene{scene:02d}",
        provenance={"synth": {"kind": "objects", "index": ep_index, "contact_s": contact_t}},
    )
    return EpisodeData(
        wrist=ImageStream(wrist, t_wrist),
        tactile=ImageStream(tactile, t_tac),
        audio=AudioStream(np.clip(audio, -1, 1).astype(np.float32)),
        pose=PoseStream(t_pose, poses),
        gripper=GripperStream(t_grip, width),
        meta=meta,
    )


# ---------------------------------------------------------------------------------------------------------- API


def synth_store(
    path: Path | str,
    *,
    kind: str = "wipe",
    episodes: int = 8,
    seconds: float = 4.0,
    seed: int = 0,
    image_hw: tuple[int, int] = (96, 96),
    classes: int = 3,
    scenes_per_class: int = 2,
) -> Path:
    """Write ``episodes`` synthetic episodes of ``kind`` to a store at ``path`` (created, or appended to).

    Cue kinds are class-balanced: episodes 2k and 2k+1 hold one of each class, in random order.

    ``classes`` (2–5) and ``scenes_per_class`` apply to ``objects``: episode i has class i % classes and scene
    (i // classes) % scenes_per_class, so every scene holds every class. Deterministic in ``seed``.
    """
    if kind not in KINDS:
        raise ConfigError(f"synth kind: expected one of {list(KINDS)}, got {kind!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"synth episodes: expected a positive integer, got {episodes!r}")
    if not 1.0 <= float(seconds) <= 600.0:
        raise ConfigError(f"synth seconds: expected 1 to 600 s, got {seconds}")
    if len(image_hw) != 2 or min(image_hw) < 16:
        raise ConfigError(f"synth image_hw: expected (H, W) of at least 16 px, got {image_hw}")
    if kind == "objects" and not 2 <= classes <= len(OBJECT_CLASSES):
        raise ConfigError(f"synth classes: expected 2 to {len(OBJECT_CLASSES)}, got {classes}")
    if kind == "objects" and scenes_per_class < 1:
        raise ConfigError(f"synth scenes_per_class: expected >= 1, got {scenes_per_class}")
    hw = (int(image_hw[0]), int(image_hw[1]))
    out = Path(path)
    with EpisodeStoreWriter(out) as writer:
        for i in range(episodes):
            rng = np.random.default_rng([seed, i])
            ep: EpisodeData
            if kind == "wipe":
                ep = _wipe_episode(rng, float(seconds), hw, i)
            elif kind == "objects":
                ep = _objects_episode(rng, float(seconds), hw, i % classes, (i // classes) % scenes_per_class, i)
            else:
                # Balanced and random: each consecutive pair of episodes holds one of each class, in random order.
                pair = np.random.default_rng([seed, i // 2, 99]).permutation(2)
                ep = _cue_episode(rng, kind, float(seconds), hw, i, force_class=int(pair[i % 2]))
            writer.add(ep)
    logger.info("wrote %d synthetic %s episodes to %s", episodes, kind, out)
    return out


def cue_samples(store: Path | str | EpisodeStore, rate_hz: float = 10.0,
                min_t: float | None = None) -> list[tuple[str, float, int]]:
    """(episode id, time, class) at the still-phase decision times of a cue store.

    Only times whose whole observation lies in the recording count (`min_t`, by default the audio window and
    the image history): before that the 0.5 s audio window is partly zero padding and the cue cannot be heard.

    Times lie on the Dataset's sample grid, at or before the move's start (the state shows no motion yet), where the
    demonstrated action chunk (16 steps) moves at least CUE_MIN_SHIFT_M along the EE's y axis; its sign is + for
    class 1. A policy that uses the cue modality predicts that sign; one that cannot see it is at chance.
    """
    from polyumi.learning.data.audio import AUDIO_WINDOW_S
    from polyumi.learning.data.dataset import sample_times
    from polyumi.learning.data.features import HISTORY, action_target

    first = max(AUDIO_WINDOW_S, (HISTORY - 1) / rate_hz) if min_t is None else float(min_t)
    st = store if isinstance(store, EpisodeStore) else EpisodeStore(store)
    out: list[tuple[str, float, int]] = []
    for eid in st.ids():
        ep = st.episode(eid)
        synth: dict[str, Any] = dict(ep.meta.provenance.get("synth") or {})
        if synth.get("kind") not in ("audio-cue", "tactile-cue") or ep.meta.label not in ("0", "1"):
            continue
        c = int(ep.meta.label)
        move_start = float(synth["move_start_s"])
        for t in sample_times(ep, rate_hz):
            if t > move_start:
                break
            if t < first - 1e-9:
                continue
            y = float(action_target(ep, float(t), 16, rate_hz)[-1, 1])
            if abs(y) >= CUE_MIN_SHIFT_M and (y > 0) == (c == 1):
                out.append((eid, float(t), c))
    return out
