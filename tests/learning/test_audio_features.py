"""The 3×128×48 log-mel audio observation, checked against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyumi.learning.data.audio import (
    AUDIO_SAMPLES,
    HOP_LENGTH,
    N_FFT,
    N_FRAMES,
    N_MELS,
    USED_SAMPLES,
    WIN_LENGTH,
    deltas,
    hz_to_mel,
    log_mel,
    mel_filterbank,
    mel_to_hz,
    power_mel,
)
from polyumi.learning.errors import DatasetError

RATE = 16000


def _tone(freq: float, n: int = AUDIO_SAMPLES, amp: float = 0.5) -> np.ndarray:
    return (amp * np.sin(2 * math.pi * freq * np.arange(n) / RATE)).astype(np.float32)


def _slaney_mel(f: float) -> float:
    """Slaney's mel scale written independently: 3 mels per 200 Hz to 1 kHz, then 27 mels per factor 6.4."""
    return f * 3.0 / 200.0 if f < 1000.0 else 15.0 + 27.0 * math.log(f / 1000.0) / math.log(6.4)


def _slaney_hz(m: float) -> float:
    return m * 200.0 / 3.0 if m < 15.0 else 1000.0 * 6.4 ** ((m - 15.0) / 27.0)


def _band_edges() -> list[tuple[float, float, float]]:
    top = _slaney_mel(8000.0)
    pts = [_slaney_hz(top * i / (N_MELS + 1)) for i in range(N_MELS + 2)]
    return [(pts[i], pts[i + 1], pts[i + 2]) for i in range(N_MELS)]


def test_shape_dtype_and_determinism() -> None:
    x = np.random.default_rng(0).uniform(-0.5, 0.5, AUDIO_SAMPLES).astype(np.float32)
    a = log_mel(x)
    assert a.shape == (3, N_MELS, N_FRAMES) == (3, 128, 48)
    assert a.dtype == np.float32
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, log_mel(x.copy()))
    assert USED_SAMPLES == WIN_LENGTH + (N_FRAMES - 1) * HOP_LENGTH == 7920


def test_against_a_direct_dft_and_an_independent_filterbank() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.3, 0.3, AUDIO_SAMPLES)
    ours = log_mel(x.astype(np.float32))[0]
    n = np.arange(WIN_LENGTH)
    window = 0.5 - 0.5 * np.cos(2 * math.pi * n / WIN_LENGTH)  # periodic Hann
    edges = _band_edges()
    for k in (0, 17, N_FRAMES - 1):
        start = AUDIO_SAMPLES - USED_SAMPLES + k * HOP_LENGTH
        frame = x.astype(np.float32).astype(np.float64)[start : start + WIN_LENGTH] * window
        bins = np.arange(N_FFT // 2 + 1)
        # the DFT as a sum, no FFT: X_b = Σ_n x_n exp(-2πi b n / N_FFT) over the 400 windowed samples
        dft = np.exp(-2j * math.pi * np.outer(bins, n) / N_FFT) @ frame
        power = np.abs(dft) ** 2
        freqs = bins * RATE / N_FFT
        mel = np.zeros(N_MELS)
        for m, (lo, c, hi) in enumerate(edges):
            tri = np.clip(np.minimum((freqs - lo) / (c - lo), (hi - freqs) / (hi - c)), 0.0, None)
            mel[m] = (tri * 2.0 / (hi - lo)) @ power
        ref = 10.0 * np.log10(np.maximum(mel, 1e-10))
        np.testing.assert_allclose(ours[:, k], ref, atol=2e-3)


@pytest.mark.parametrize("freq", [300.0, 1000.0, 2500.0, 6000.0])
def test_a_pure_tone_peaks_in_its_mel_band(freq: float) -> None:
    a = log_mel(_tone(freq))[0]
    centres = np.array([c for _, c, _ in _band_edges()])
    expected = int(np.argmin(np.abs(centres - freq)))
    peak = np.argmax(a, axis=0)
    assert np.all(np.abs(peak - expected) <= 1), (freq, expected, peak[:5])
    assert a[expected].mean() > a.mean() + 20.0  # the band stands far above the rest


def test_only_the_last_7920_samples_count_and_the_newest_frame_ends_on_the_newest_sample() -> None:
    x = np.random.default_rng(2).uniform(-0.2, 0.2, AUDIO_SAMPLES).astype(np.float32)
    base = log_mel(x)
    y = x.copy()
    y[: AUDIO_SAMPLES - USED_SAMPLES] = 0.9  # the 80 oldest samples are dropped
    np.testing.assert_array_equal(log_mel(y), base)
    longer = np.concatenate([np.ones(5000, np.float32) * 0.7, x])  # only the last 0.5 s is used
    np.testing.assert_array_equal(log_mel(longer), base)
    z = x.copy()
    z[-1] = 0.95  # the newest sample is in the newest frame only
    changed = np.abs(power_mel(z) - power_mel(x)).max(axis=0) > 0
    assert changed[-1] and not changed[:-1].any()
    w = x.copy()
    # the oldest used sample is in the oldest frame only (+1: the periodic Hann window's first tap is 0)
    w[AUDIO_SAMPLES - USED_SAMPLES + 1] = 0.95
    changed = np.abs(power_mel(w) - power_mel(x)).max(axis=0) > 0
    assert changed[0] and not changed[1:].any()


def test_int16_short_input_and_silence() -> None:
    x = np.random.default_rng(3).integers(-20000, 20000, AUDIO_SAMPLES).astype(np.int16)
    np.testing.assert_allclose(log_mel(x), log_mel(x.astype(np.float32) / 32768.0), atol=1e-4)
    short = _tone(700.0, 3000)
    padded = np.concatenate([np.zeros(AUDIO_SAMPLES - 3000, np.float32), short])
    np.testing.assert_array_equal(log_mel(short), log_mel(padded))
    silent = log_mel(np.zeros(AUDIO_SAMPLES, np.float32))
    np.testing.assert_array_equal(silent[0], -100.0)  # the floor, finite
    np.testing.assert_array_equal(silent[1:], 0.0)
    with pytest.raises(DatasetError, match="1-D mono"):
        log_mel(np.zeros((2, AUDIO_SAMPLES), np.float32))
    with pytest.raises(DatasetError, match="float32 in"):
        log_mel(np.zeros(AUDIO_SAMPLES, np.int32))


def test_deltas_follow_the_htk_regression() -> None:
    t = np.arange(N_FRAMES, dtype=np.float64)
    ramp = np.stack([3.0 * t, -0.5 * t])
    d = deltas(ramp)
    slope = np.broadcast_to([[3.0], [-0.5]], (2, N_FRAMES - 4))
    np.testing.assert_allclose(d[:, 2:-2], slope)  # the slope, away from the edges
    # at the edge, replicated padding: d_0 = (1·(c1 - c0) + 2·(c2 - c0)) / 10
    np.testing.assert_allclose(d[0, 0], (1 * 3.0 + 2 * 6.0) / 10.0)
    np.testing.assert_allclose(deltas(deltas(ramp))[:, 4:-4], 0.0, atol=1e-12)
    x = np.random.default_rng(4).standard_normal(AUDIO_SAMPLES).astype(np.float32) * 0.1
    a = log_mel(x)
    np.testing.assert_allclose(a[1], deltas(a[0].astype(np.float64)), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(a[2], deltas(deltas(a[0].astype(np.float64))), rtol=1e-4, atol=1e-3)


def test_filterbank_has_no_empty_band_and_increasing_centres() -> None:
    fb = mel_filterbank()
    assert fb.shape == (N_MELS, N_FFT // 2 + 1)
    assert np.all(fb.max(axis=1) > 0)
    assert np.all(np.diff(np.argmax(fb, axis=1)) >= 0)
    f = np.array([0.0, 500.0, 1000.0, 4000.0, 8000.0])
    np.testing.assert_allclose(mel_to_hz(hz_to_mel(f)), f, atol=1e-9)
    np.testing.assert_allclose(hz_to_mel(f), [_slaney_mel(v) for v in f], atol=1e-9)
