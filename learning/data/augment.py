"""Training-time augmentation (train=True and AugmentConfig.enabled only): colour jitter, random crop, audio gain
and noise. Deterministic given the numpy Generator the Dataset derives from the worker's torch seed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from polyumi.learning.errors import ConfigError

logger = logging.getLogger(__name__)


@dataclass
class AugmentConfig:
    """Augmentation strengths; ``enabled`` False (the default) makes every option a no-op.

    color_jitter: brightness/contrast/saturation factors drawn from [1-s, 1+s] per sample and camera;
    crop_scale: side fraction of a random square crop resized back (1.0 = none; eval never crops);
    audio_gain_db: gain drawn from ±this many dB; audio_noise_db: white noise RMS re full scale (None = off).
    """

    enabled: bool = False
    color_jitter: float = 0.2
    crop_scale: float = 0.9
    audio_gain_db: float = 6.0
    audio_noise_db: float | None = -40.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"augment.enabled: expected a bool, got {self.enabled!r}")
        if not 0.0 <= float(self.color_jitter) < 1.0:
            raise ConfigError(f"augment.color_jitter: expected a strength in [0, 1), got {self.color_jitter}")
        if not 0.5 <= float(self.crop_scale) <= 1.0:
            raise ConfigError(f"augment.crop_scale: expected a side fraction in [0.5, 1], got {self.crop_scale}")
        if not 0.0 <= float(self.audio_gain_db) <= 40.0:
            raise ConfigError(f"augment.audio_gain_db: expected dB in [0, 40], got {self.audio_gain_db}")
        if self.audio_noise_db is not None and not -120.0 <= float(self.audio_noise_db) <= 0.0:
            raise ConfigError(
                f"augment.audio_noise_db: expected dB re full scale in [-120, 0] or None, got {self.audio_noise_db}"
            )


def augment_images(
    frames: npt.NDArray[np.uint8], cfg: AugmentConfig, rng: np.random.Generator
) -> npt.NDArray[np.uint8]:
    """Augment one camera's history (H, S, S, 3) uint8 with the SAME crop and jitter for every frame.

    The crop is a random square of side ``crop_scale·S`` resized back to S (INTER_LINEAR: it upsamples); jitter
    scales brightness, then contrast about the mean grey, then saturation about each pixel's grey.
    """
    if not cfg.enabled:
        return frames
    out = frames.astype(np.float32)
    n, h, w, _ = frames.shape
    side = round(cfg.crop_scale * min(h, w))
    if side < min(h, w):
        y0 = int(rng.integers(0, h - side + 1))
        x0 = int(rng.integers(0, w - side + 1))
        out = np.stack(
            [cv2.resize(f[y0 : y0 + side, x0 : x0 + side], (w, h), interpolation=cv2.INTER_LINEAR) for f in out]
        )
    j = float(cfg.color_jitter)
    if j > 0:
        b, c, s = rng.uniform(1.0 - j, 1.0 + j, size=3)
        out = out * b
        grey = out @ np.array([0.299, 0.587, 0.114], dtype=np.float32)  # (n, h, w)
        mean = grey.reshape(n, -1).mean(axis=1)[:, None, None, None]
        out = (out - mean) * c + mean
        grey = (out @ np.array([0.299, 0.587, 0.114], dtype=np.float32))[..., None]
        out = (out - grey) * s + grey
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def augment_audio(
    pcm: npt.NDArray[np.float32], cfg: AugmentConfig, rng: np.random.Generator
) -> npt.NDArray[np.float32]:
    """Random gain and additive white noise on the waveform (before log-mel), clipped to [-1, 1]."""
    if not cfg.enabled:
        return pcm
    out = pcm.astype(np.float64)
    if cfg.audio_gain_db > 0:
        out = out * 10.0 ** (rng.uniform(-cfg.audio_gain_db, cfg.audio_gain_db) / 20.0)
    if cfg.audio_noise_db is not None:
        out = out + rng.standard_normal(out.shape[0]) * 10.0 ** (cfg.audio_noise_db / 20.0)
    return np.clip(out, -1.0, 1.0).astype(np.float32)
