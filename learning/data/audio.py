"""The audio observation: a 3×128×48 log-mel spectrogram with deltas, computed here in numpy (no torchaudio).

Exact recipe (docs/dataset.md repeats it):

* input: 16 kHz mono float32 in [-1, 1] (int16 is scaled by 1/32768); the LAST ``AUDIO_SAMPLES`` = 8000
  samples (0.5 s) are the window, zero-padded at the front when fewer are given;
* 48 frames of ``WIN_LENGTH`` = 400 samples (25 ms) every ``HOP_LENGTH`` = 160 (10 ms) span 400 + 47·160 = 7920
  samples: the oldest 80 samples of the window are dropped so that the newest frame ends on the newest sample
  (frame k covers window samples ``80 + 160k .. 80 + 160k + 399``), i.e. no centre padding, nothing from after t;
* periodic Hann window (``0.5 - 0.5 cos(2πn/400)``), zero-padded to ``N_FFT`` = 512, power ``|X_k|²`` for the 257
  bins 0..8 kHz (the padding's position does not change the magnitudes);
* 128 triangular mel filters on the Slaney mel scale (linear below 1 kHz, logarithmic above) from 0 to 8 kHz with
  Slaney area normalisation (2 / (f_hi - f_lo)), as librosa's default: with 31.25 Hz bins, HTK's narrow low
  filters would be empty, Slaney's 46.9 Hz-wide lowest filters always hold a bin;
* ``10·log10(max(P, 1e-10))`` dB (floor -100 dB: digital silence stays finite; no per-window top_db clip, which
  would make the value depend on the loudest frame);
* channel 1 = delta, channel 2 = delta of the delta, each the HTK regression over ±2 frames
  ``d_t = Σ_{n=1..2} n (c_{t+n} - c_{t-n}) / (2 Σ n²) = Σ n (c_{t+n} - c_{t-n}) / 10`` with edge frames
  replicated (torchaudio's ``compute_deltas`` with win_length 5).
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import numpy.typing as npt

from polyumi.learning.errors import DatasetError

logger = logging.getLogger(__name__)

AUDIO_RATE = 16000
#: int16 full scale, both ways: float = int16 / 32768; the store writes clip(round(float * 32768)).
PCM_SCALE = 32768.0
AUDIO_WINDOW_S = 0.5
AUDIO_SAMPLES = 8000
N_MELS = 128
WIN_LENGTH = 400
HOP_LENGTH = 160
N_FFT = 512
N_FRAMES = 48
F_MIN = 0.0
F_MAX = 8000.0
LOG_FLOOR = 1e-10
DELTA_N = 2
#: Samples the 48 frames actually use (the newest ones of the window).
USED_SAMPLES = WIN_LENGTH + (N_FRAMES - 1) * HOP_LENGTH

_F_SP = 200.0 / 3.0  # Slaney: Hz per mel below 1 kHz
_MIN_LOG_HZ = 1000.0
_MIN_LOG_MEL = _MIN_LOG_HZ / _F_SP
_LOGSTEP = np.log(6.4) / 27.0


def hz_to_mel(f: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Slaney's mel scale (Auditory Toolbox; librosa's default): linear to 1 kHz, then logarithmic."""
    fa = np.asarray(f, dtype=np.float64)
    lin = fa / _F_SP
    log = _MIN_LOG_MEL + np.log(np.maximum(fa, 1e-12) / _MIN_LOG_HZ) / _LOGSTEP
    return np.where(fa >= _MIN_LOG_HZ, log, lin)


def mel_to_hz(m: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The inverse of hz_to_mel."""
    ma = np.asarray(m, dtype=np.float64)
    lin = ma * _F_SP
    log = _MIN_LOG_HZ * np.exp(_LOGSTEP * (ma - _MIN_LOG_MEL))
    return np.where(ma >= _MIN_LOG_MEL, log, lin)


@functools.cache
def mel_filterbank() -> npt.NDArray[np.float64]:
    """The (128, 257) filter matrix: triangles between consecutive mel points evaluated at the FFT bin frequencies."""
    bins = np.arange(N_FFT // 2 + 1) * AUDIO_RATE / N_FFT
    pts = mel_to_hz(np.linspace(hz_to_mel(F_MIN), hz_to_mel(F_MAX), N_MELS + 2))
    lo, centre, hi = pts[:-2, None], pts[1:-1, None], pts[2:, None]
    up = (bins[None, :] - lo) / (centre - lo)
    down = (hi - bins[None, :]) / (hi - centre)
    fb = np.maximum(0.0, np.minimum(up, down))
    fb *= (2.0 / (pts[2:] - pts[:-2]))[:, None]
    fb.setflags(write=False)
    return fb


@functools.cache
def hann_window() -> npt.NDArray[np.float64]:
    """The periodic Hann window of WIN_LENGTH samples."""
    n = np.arange(WIN_LENGTH)
    w = 0.5 - 0.5 * np.cos(2.0 * np.pi * n / WIN_LENGTH)
    w.setflags(write=False)
    return w


def _as_float_audio(pcm: npt.ArrayLike) -> npt.NDArray[np.float64]:
    a = np.asarray(pcm)
    if a.ndim != 1:
        raise DatasetError(f"audio: expected a 1-D mono signal, got shape {a.shape}")
    if a.dtype == np.int16:
        return a.astype(np.float64) / PCM_SCALE
    if not np.issubdtype(a.dtype, np.floating):
        raise DatasetError(f"audio: expected float32 in [-1, 1] or int16, got dtype {a.dtype}")
    return a.astype(np.float64)


def frames(pcm: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The (48, 400) analysis frames of the last 0.5 s (front zero-padded), oldest first, unwindowed."""
    a = _as_float_audio(pcm)
    if a.shape[0] < AUDIO_SAMPLES:
        a = np.concatenate([np.zeros(AUDIO_SAMPLES - a.shape[0]), a])
    used = a[a.shape[0] - USED_SAMPLES :]
    idx = np.arange(N_FRAMES)[:, None] * HOP_LENGTH + np.arange(WIN_LENGTH)[None, :]
    return np.asarray(used[idx], dtype=np.float64)


def power_mel(pcm: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Mel power (128, 48) of the window (before the log)."""
    spec = np.fft.rfft(frames(pcm) * hann_window(), n=N_FFT, axis=-1)
    power = spec.real**2 + spec.imag**2  # (48, 257)
    idx, weights, starts = _sparse_filterbank()
    # The filterbank is ~97 % zeros; a gather + segmented sum avoids BLAS, whose thread pool stalls badly when
    # DataLoader workers share a couple of busy cores (a 48×257·257×128 matmul took 5–15 ms there, this 0.1 ms).
    return np.add.reduceat(power[:, idx] * weights, starts, axis=1).T


@functools.cache
def _sparse_filterbank() -> tuple[npt.NDArray[np.intp], npt.NDArray[np.float64], npt.NDArray[np.intp]]:
    """(bin indices, weights, segment starts) of each band's non-zero filter taps, bands in order."""
    fb = mel_filterbank()
    idx: list[int] = []
    weights: list[float] = []
    starts: list[int] = []
    for m in range(fb.shape[0]):
        nz = np.flatnonzero(fb[m])
        if nz.size == 0:  # cannot happen for Slaney 128 bands at n_fft 512; guards a future constant change
            raise DatasetError(f"mel filter {m} has no FFT bin: increase N_FFT or reduce N_MELS")
        starts.append(len(idx))
        idx.extend(nz.tolist())
        weights.extend(fb[m, nz].tolist())
    return np.asarray(idx, dtype=np.intp), np.asarray(weights), np.asarray(starts, dtype=np.intp)


def deltas(x: npt.ArrayLike, n: int = DELTA_N) -> npt.NDArray[np.float64]:
    """HTK regression deltas along the last axis over ±n frames, edges replicated."""
    xa = np.asarray(x, dtype=np.float64)
    t = xa.shape[-1]
    pad = np.concatenate([np.repeat(xa[..., :1], n, axis=-1), xa, np.repeat(xa[..., -1:], n, axis=-1)], axis=-1)
    num = np.zeros_like(xa)
    for k in range(1, n + 1):
        num += k * (pad[..., n + k : n + k + t] - pad[..., n - k : n - k + t])
    return num / (2.0 * sum(k * k for k in range(1, n + 1)))


def log_mel(pcm: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """The audio observation (3, 128, 48) float32: log-mel dB, its delta and delta-delta (see the module doc)."""
    lm = 10.0 * np.log10(np.maximum(power_mel(pcm), LOG_FLOOR))
    d1 = deltas(lm)
    d2 = deltas(d1)
    return np.stack([lm, d1, d2]).astype(np.float32)
