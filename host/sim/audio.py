"""The contact microphone of the twin: sound synthesized from the end effector's contact forces and slip.

PolyUMI's contact microphone hears what the gripper touches: knocks when a contact starts and broadband rubbing
while something slides under load. The synthesizer models exactly those two sources plus the microphone's noise:

* impacts: every rise of the total normal force within one physics step (beyond a small threshold that hides
  solver jitter) excites the finger's resonances — a bank of decaying sinusoids — with an amplitude
  proportional to the rise;
* friction: white noise, band-passed to the rubbing band, with an amplitude proportional to Σ normal force ×
  slip speed over the contacts (the frictional power the contact dissipates, up to the friction coefficient),
  low-passed over a few ms (two first-order stages of `friction_smoothing_s`): a solver whose contact opens and
  closes every few steps (MuJoCo's sliding chatter, docs/sim.md) must not turn into a 150-300 Hz buzz;
* a low noise floor (the preamp), so nothing touching means near-silence (≈ -75 dBFS), not digital zeros.

`on_step` runs after every physics step (it only records two numbers per step, the 1 kHz loop stays cheap); the
16 samples per 1 ms step are synthesized in bulk when `read()` is called, with filter states carried across
reads, so the stream is continuous. Pending steps are held in a ring of `buffer_s` seconds: a reader that falls
behind loses the oldest audio (logged), memory never grows.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from polyumi.host.sim.scene import Scene

__all__ = ["AudioParams", "ContactAudio"]

logger = logging.getLogger(__name__)

SAMPLE_RATE = 16_000


@dataclass(frozen=True)
class AudioParams:
    """Loudness and timbre of the synthesized contact audio (amplitudes in full-scale units, [-1, 1])."""

    noise_floor: float = 2e-4  # rms of the microphone's self-noise
    friction_gain: float = 0.06  # rms per (N · m/s) of normal force × slip speed
    friction_band_hz: tuple[float, float] = (300.0, 3000.0)
    friction_smoothing_s: float = 0.003  # per stage of the rub envelope's 2-stage low-pass (-27 dB at 250 Hz)
    impact_gain: float = 0.008  # peak per N of normal-force rise within one physics step
    impact_threshold_n: float = 0.05  # smaller rises per step are solver jitter, not knocks
    # (frequency Hz, decay time constant s, relative amplitude) of the finger's resonances
    impact_modes: tuple[tuple[float, float, float], ...] = ((650.0, 0.025, 1.0), (1700.0, 0.012, 0.6),
                                                             (3900.0, 0.006, 0.35))
    buffer_s: float = 2.0  # how much un-read audio is kept

    def __post_init__(self) -> None:
        if min(self.noise_floor, self.friction_gain, self.impact_gain, self.impact_threshold_n,
               self.friction_smoothing_s) < 0:
            raise ValueError("noise_floor, friction_gain, impact_gain, impact_threshold_n and friction_smoothing_s "
                             "must be >= 0")
        low, high = self.friction_band_hz
        if not 0 < low < high:
            raise ValueError(f"friction_band_hz must be 0 < low < high, got {self.friction_band_hz}")
        if not self.impact_modes or any(f <= 0 or tau <= 0 for f, tau, _ in self.impact_modes):
            raise ValueError(f"impact_modes need positive frequencies and decays, got {self.impact_modes}")
        if not 0.1 <= self.buffer_s <= 60:
            raise ValueError(f"buffer_s must be in [0.1, 60] s, got {self.buffer_s}")


class ContactAudio:
    """Synthesizes float32 contact audio at `sample_rate` from the scene's end-effector contacts."""

    def __init__(self, scene: Scene, sample_rate: int = SAMPLE_RATE, seed: int | None = None,
                 params: AudioParams | None = None) -> None:
        self.params = params or AudioParams()
        self.sample_rate = int(sample_rate)
        timestep = float(scene.model.opt.timestep)
        self.samples_per_step = self.sample_rate * timestep
        if self.samples_per_step < 1:
            raise ValueError(f"sample_rate {sample_rate} Hz gives less than one sample per {timestep} s step")
        high = self.params.friction_band_hz[1]
        if high >= self.sample_rate / 2:
            raise ValueError(f"friction band top {high} Hz is above Nyquist for {sample_rate} Hz")
        self._seed = seed
        self._capacity = math.ceil(self.params.buffer_s / timestep)
        tau = self.params.friction_smoothing_s
        self._rub_alpha = 1.0 - math.exp(-timestep / tau) if tau > 0 else 1.0
        self._bandpass = _bandpass_taps(self.params.friction_band_hz, self.sample_rate)
        self._impact_kernel = _modal_kernel(self.params.impact_modes, self.sample_rate)
        self.dropped_steps = 0
        self.reset()

    def reset(self) -> None:
        """Forget pending audio and filter states (a new episode); the noise restarts from the seed."""
        # Separate streams for the floor and the friction noise, so how reads chop the stream does not matter.
        floor_seed, friction_seed = np.random.SeedSequence(self._seed).spawn(2)
        self._floor_rng = np.random.default_rng(floor_seed)
        self._friction_rng = np.random.default_rng(friction_seed)
        self._impact = np.zeros(self._capacity)
        self._rub = np.zeros(self._capacity)
        self._start = 0  # ring index of the oldest pending step
        self._pending = 0
        self._clock = 0.0  # fractional sample position where the oldest pending step starts
        self._last_force = 0.0
        self._last_rub = 0.0
        self._rub_stages = [0.0, 0.0]  # the rub envelope's low-pass states
        self._noise_history = np.zeros(len(self._bandpass) - 1)
        self._impact_tail = np.zeros(len(self._impact_kernel) - 1)

    @property
    def pending_samples(self) -> int:
        """How many samples the next `read()` returns."""
        return math.floor(self._clock + self._pending * self.samples_per_step) - math.floor(self._clock)

    def on_step(self, scene: Scene) -> None:
        """Record this physics step's contact state (call after every mj_step / mj_step2)."""
        contacts = scene.ee_contact_arrays()
        if contacts.normal_force.size:
            force = float(contacts.normal_force.sum())
            rub = float(contacts.normal_force @ contacts.slip_speed)
        else:
            force = rub = 0.0
        a, stages = self._rub_alpha, self._rub_stages
        stages[0] += a * (rub - stages[0])
        stages[1] += a * (stages[0] - stages[1])
        if rub == 0.0 and stages[1] < 1e-9:  # a contact that has ended goes exactly silent
            stages[0] = stages[1] = 0.0
        rub = stages[1]
        rise = force - self._last_force - self.params.impact_threshold_n
        self._last_force = force
        if self._pending == self._capacity:  # the reader fell behind: drop the oldest step
            self._start = (self._start + 1) % self._capacity
            self._pending -= 1
            self._clock += self.samples_per_step  # its samples are skipped, the stream stays on time
            if self.dropped_steps == 0:
                logger.warning("contact audio: read() fell %.1f s behind; dropping the oldest audio",
                               self.params.buffer_s)
            self.dropped_steps += 1
        index = (self._start + self._pending) % self._capacity
        self._impact[index] = max(rise, 0.0)
        self._rub[index] = rub
        self._pending += 1

    def read(self) -> np.ndarray:
        """The float32 samples in [-1, 1] synthesized since the previous read (empty if no step ran)."""
        if self._pending == 0:
            return np.zeros(0, dtype=np.float32)
        order = (self._start + np.arange(self._pending)) % self._capacity
        impact, rub = self._impact[order], self._rub[order]
        # Sample boundaries of the steps, relative to this read: step k covers [bounds[k], bounds[k + 1]).
        clocks = np.floor(self._clock + self.samples_per_step * np.arange(self._pending + 1)).astype(np.int64)
        bounds = clocks - clocks[0]
        total = int(bounds[-1])
        self._clock += self._pending * self.samples_per_step
        self._start, self._pending = 0, 0
        if total <= 0:
            return np.zeros(0, dtype=np.float32)
        out = self.params.noise_floor * self._floor_rng.standard_normal(total)
        out += self._friction(rub, bounds, total)
        out += self._impacts(impact, bounds[:-1], total)
        return np.tanh(out).astype(np.float32)  # a soft limiter, linear at normal levels

    def _friction(self, rub: np.ndarray, bounds: np.ndarray, total: int) -> np.ndarray:
        noise = self._friction_rng.standard_normal(total)
        padded = np.concatenate([self._noise_history, noise])
        self._noise_history = padded[-len(self._noise_history):].copy()
        band = np.convolve(padded, self._bandpass, mode="valid")  # FIR with its input history carried over
        # Ramp the envelope linearly across each step, from the previous step's value to this step's (reached at
        # its last sample): no 1 kHz zipper noise.
        knots = np.concatenate([[-1.0], bounds[1:] - 1.0])
        values = np.concatenate([[self._last_rub], rub]) * self.params.friction_gain
        envelope = np.interp(np.arange(total, dtype=float), knots, values)
        self._last_rub = float(rub[-1])
        result: np.ndarray = band * envelope
        return result

    def _impacts(self, impact: np.ndarray, starts: np.ndarray, total: int) -> np.ndarray:
        tail = self._impact_tail
        out = np.zeros(total)
        head = min(total, len(tail))
        out[:head] += tail[:head]
        rest = tail[head:]
        if not impact.any():
            self._impact_tail = np.concatenate([rest, np.zeros(len(tail) - len(rest))])
            return out
        excitation = np.zeros(total)
        np.add.at(excitation, np.minimum(starts, total - 1), impact * self.params.impact_gain)
        ring = _fft_convolve(excitation, self._impact_kernel)
        out += ring[:total]
        new_tail = ring[total:]
        new_tail[: len(rest)] += rest
        self._impact_tail = new_tail
        return out


def _bandpass_taps(band: tuple[float, float], sample_rate: int, taps: int = 101) -> np.ndarray:
    """A windowed-sinc FIR band-pass, scaled so white unit noise comes out with unit rms."""
    n = np.arange(taps) - (taps - 1) / 2
    low, high = (f / sample_rate for f in band)
    kernel = 2 * high * np.sinc(2 * high * n) - 2 * low * np.sinc(2 * low * n)
    kernel *= np.hamming(taps)
    result: np.ndarray = kernel / np.sqrt(np.sum(kernel**2))
    return result


def _modal_kernel(modes: tuple[tuple[float, float, float], ...], sample_rate: int) -> np.ndarray:
    """The finger's impulse response: decaying sinusoids, peak-normalized, 5 time constants long."""
    length = int(5 * max(tau for _, tau, _ in modes) * sample_rate)
    t = np.arange(length) / sample_rate
    kernel = sum(a * np.exp(-t / tau) * np.sin(2 * np.pi * f * t) for f, tau, a in modes)
    kernel = np.asarray(kernel, dtype=float)
    result: np.ndarray = kernel / np.max(np.abs(kernel))
    return result


def _fft_convolve(signal: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    size = len(signal) + len(kernel) - 1
    n = 1 << (size - 1).bit_length()
    spectrum = np.fft.rfft(signal, n) * np.fft.rfft(kernel, n)
    result: np.ndarray = np.fft.irfft(spectrum, n)[:size]
    return result
