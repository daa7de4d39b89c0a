"""A simulated tactile sensor that behaves like the picamera2 backend, for tests and demos.

The plant is what the MCU's lighting loop controls: a reflective membrane lit by the LED and by
ambient light leaking through it. Pixel value = exposure x (ambient + LED_GAIN x duty) x
reflectance, where the reflectance map is a grey, slightly textured membrane with moving contact
blobs (Gaussian dents, shaded as if lit from one side). During the warm-up a simulated auto
exposure drives the mean brightness to AE_TARGET; then exposure is locked, so the plant is linear
in duty, as with the real camera. Ambient light drifts slowly and now and then steps x3 or /3.

Frames come on the camera's own thread at config.fps with absolute-deadline pacing (frame k is
exposed at t0 + k x period on the monotonic clock and delivered one period later), so the rate
never drifts; a late thread catches up from a few buffered frames, and beyond those it drops
frames, as a sensor with no free buffer does. To keep the CPU cost low the membrane is rendered at half resolution from
precomputed fields and resized by OpenCV before JPEG encoding. With `frames` (pre-encoded JPEGs)
the camera cycles through them instead and computes the brightnesses from the plant analytically.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from polyumi.daemon.devices.camera import CameraConfig, ExposureState, FrameCallback, TactileFrame, region_mean
from polyumi.daemon.errors import CameraError

logger = logging.getLogger(__name__)

RENDER_SCALE = 2  # render at 1/2 of the output size, then resize (the texture stays visible)
LED_GAIN = 1.0  # scene radiance per unit duty (ambient is in the same units)
AMBIENT_START = 0.1
AMBIENT_RANGE = (0.02, 0.4)  # steps never leave this range (the LED can compensate inside it)
AMBIENT_DRIFT = 0.15  # relative amplitude of the slow drift
AMBIENT_DRIFT_PERIOD_S = 30.0
AE_TARGET = 0.5  # mean brightness the simulated auto exposure aims at during the warm-up
EXPOSURE_US_PER_UNIT = 10_000  # maps the dimensionless exposure onto ExposureTime / AnalogueGain
MAX_EXPOSURE_US = 40_000
COLOUR_GAINS = (1.62, 1.88)  # (red, blue), what AWB settles on for the white LED
TINT_BGR = (0.96, 1.0, 1.04)  # the membrane's colour under the LED, relative to its brightness
MAX_BLOBS = 3
BUFFERS = 4  # frames the simulated sensor can hold while the thread is late (the default)
BLOB_SPAWN_MEAN_S = 1.5


@dataclass
class _Blob:
    """One contact: a Gaussian dent that fades in, slides and fades out (units: render pixels, s)."""

    x: float
    y: float
    vx: float
    vy: float
    sigma: float
    depth: float
    born_s: float
    life_s: float


class SimTactileCamera:
    """Simulated `TactileCamera`: paced JPEG frames whose brightness follows ambient light and LED duty."""

    def __init__(self, config: CameraConfig, clock_ns: Callable[[], int] = time.monotonic_ns, seed: int = 0,
                 frames: list[bytes] | None = None, ambient_step_mean_s: float = 30.0,
                 buffers: int = BUFFERS) -> None:
        if buffers < 1:
            raise CameraError(f"buffers must be >= 1, got {buffers}")
        if frames is not None and (not frames or not all(isinstance(f, bytes) and f for f in frames)):
            raise CameraError("frames must be a non-empty list of JPEG byte strings")
        self.config = config
        self._clock_ns = clock_ns
        self._seed = seed
        self._frames = frames
        self._ambient_step_mean_s = ambient_step_mean_s
        self._buffers = buffers
        self._lock = threading.Lock()
        self._opened = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._duty = 0.5
        self._drop_pending = 0
        self._ambient_level = AMBIENT_START
        self._forced_steps: list[float] = []
        self.ambient = AMBIENT_START  # scene radiance from ambient light in the latest frame
        self.frames_delivered = 0
        self._cpu_ns = 0
        self._cv2: Any = None

    # lifecycle ---------------------------------------------------------------------------------

    def open(self) -> None:
        """Precompute the membrane (and, when rendering, load OpenCV)."""
        if self._opened:
            return
        if self._frames is None:
            try:
                import cv2
            except ImportError as exc:
                raise CameraError("the simulated tactile camera renders with OpenCV: "
                                  "pip install 'polyumi[dev]' (opencv-python-headless)") from exc
            self._cv2 = cv2
        self._rng = np.random.default_rng(self._seed)
        self._lw = max(2, self.config.width // RENDER_SCALE)
        self._lh = max(2, self.config.height // RENDER_SCALE)
        self._membrane = self._make_membrane()
        self._ref_reflectance = region_mean(self._membrane_u8(), self.config.reference_region)
        self._mean_reflectance = float(self._membrane.mean())
        self._yy, self._xx = np.mgrid[0:self._lh, 0:self._lw].astype(np.float32)
        self._blobs: list[_Blob] = []
        self._exposure = 1.0
        self._locked = False
        self._opened = True
        logger.info("simulated tactile camera open: %dx%d at %.1f fps (%s)", self.config.width, self.config.height,
                    self.config.fps, "pre-encoded frames" if self._frames is not None else "rendered")

    def start(self, on_frame: FrameCallback) -> None:
        """Start the frame thread; the first `warmup_s` run with simulated auto exposure."""
        if not self._opened:
            raise CameraError("simulated tactile camera: start() before open()")
        if self._thread is not None:
            raise CameraError("simulated tactile camera is already streaming")
        self._stop.clear()
        self._exposure = 1.0  # each start warms up again; sequence and sim time restart at 0
        self._locked = False
        self._blobs = []
        self._thread = threading.Thread(target=self._run, args=(on_frame,), name="sim-tactile-camera", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the frame thread (idempotent)."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join()

    def close(self) -> None:
        """Stop and forget the precomputed fields (idempotent)."""
        self.stop()
        self._opened = False

    def __enter__(self) -> SimTactileCamera:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # plant inputs ------------------------------------------------------------------------------

    def set_led_duty(self, duty: float) -> None:
        """The LED duty (0..1) now applied; it lights every frame exposed from now on."""
        self._duty = min(max(float(duty), 0.0), 1.0)

    def step_ambient(self, factor: float) -> None:
        """Step the ambient light by `factor` at the next frame (tests; random steps also happen)."""
        with self._lock:
            self._forced_steps.append(factor)

    def drop_next(self, n: int) -> None:
        """Lose the next `n` frames: their sequence numbers and timestamps are skipped."""
        with self._lock:
            self._drop_pending += max(0, n)

    @property
    def cpu_s_per_frame(self) -> float:
        """Mean CPU time this thread spent producing a frame (render + encode, not the callback)."""
        return self._cpu_ns / 1e9 / self.frames_delivered if self.frames_delivered else 0.0

    # the frame thread --------------------------------------------------------------------------

    def _run(self, on_frame: FrameCallback) -> None:
        period_ns = round(1e9 / self.config.fps)
        t0 = self._clock_ns()
        k = 0
        while not self._stop.is_set():
            exposed_ns = t0 + k * period_ns
            deadline = exposed_ns + period_ns  # exposure and read-out done
            wait_ns = deadline - self._clock_ns()
            if wait_ns > 0 and self._stop.wait(wait_ns / 1e9):
                break
            with self._lock:
                dropped = self._drop_pending > 0
                if dropped:
                    self._drop_pending -= 1
            if not dropped:
                t_cpu = time.thread_time_ns()
                frame = self._make_frame(k, exposed_ns, k * period_ns / 1e9)
                self._cpu_ns += time.thread_time_ns() - t_cpu
                self.frames_delivered += 1
                try:
                    on_frame(frame)
                except Exception:
                    # The callback runs on this thread; a bug there must not silently end the stream.
                    logger.exception("tactile frame callback failed for frame %d", k)
            k += 1
            # Frames already exposed wait in the sensor's buffers and go out back to back; only when
            # all the buffers are full does the sensor lose frames (as libcamera does).
            behind = (self._clock_ns() - (t0 + (k + 1) * period_ns)) // period_ns
            if behind >= self._buffers:
                logger.debug("simulated tactile camera %d frame(s) behind; dropping them", behind)
                k += behind

    def _make_frame(self, k: int, exposed_ns: int, t_s: float) -> TactileFrame:
        ambient = self._ambient_at(t_s)
        scene = ambient + LED_GAIN * self._duty
        gain = self._exposure * scene
        if self._frames is not None:
            jpeg = self._frames[k % len(self._frames)]
            reference = min(gain * self._ref_reflectance, 1.0)
            mean = min(gain * self._mean_reflectance, 1.0)
        else:
            jpeg, reference, mean = self._render(t_s, gain)
        if not self._locked and t_s >= self.config.warmup_s:
            self._locked = True  # this frame is the first exposed with the final values
            locked = self._exposure_state()
            logger.info("simulated tactile camera: exposure locked at %d us, gain %.2f",
                        locked.exposure_us, locked.analogue_gain)
        state = self._exposure_state()
        if not self._locked:  # auto exposure for the next frame, damped like a real AGC
            ratio = AE_TARGET / max(mean, 1e-3)
            self._exposure *= min(max(ratio, 0.5), 2.0) ** 0.5
        return TactileFrame(sequence=k, jpeg=jpeg, sensor_timestamp_ns=exposed_ns, received_ns=self._clock_ns(),
                            exposure=state, reference_brightness=reference, mean_brightness=mean)

    def _exposure_state(self) -> ExposureState:
        total_us = self._exposure * EXPOSURE_US_PER_UNIT
        exposure_us = max(1, round(min(total_us, MAX_EXPOSURE_US)))
        gain = total_us / MAX_EXPOSURE_US if total_us > MAX_EXPOSURE_US else 1.0
        return ExposureState(exposure_us=exposure_us, analogue_gain=gain,
                             colour_gains=COLOUR_GAINS, locked=self._locked)

    def _ambient_at(self, t_s: float) -> float:
        """Ambient radiance at time t: a slow drift times a level that occasionally steps x3 or /3."""
        with self._lock:
            steps, self._forced_steps = self._forced_steps, []
        lo, hi = AMBIENT_RANGE
        for factor in steps:
            self._ambient_level = min(max(self._ambient_level * factor, lo), hi)
        period_s = 1.0 / self.config.fps
        if self._ambient_step_mean_s > 0 and self._rng.random() < period_s / self._ambient_step_mean_s:
            up = self._ambient_level * 3 <= hi and (self._ambient_level / 3 < lo or self._rng.random() < 0.5)
            self._ambient_level *= 3.0 if up else 1.0 / 3.0
            logger.debug("simulated ambient light stepped %s to %.3f", "x3" if up else "/3", self._ambient_level)
        drift = 1.0 + AMBIENT_DRIFT * math.sin(2 * math.pi * t_s / AMBIENT_DRIFT_PERIOD_S)
        self.ambient = self._ambient_level * drift
        return self.ambient

    # rendering ---------------------------------------------------------------------------------

    def _make_membrane(self) -> np.ndarray:
        """Reflectance of the undeformed membrane: grey, with a soft mottle and a fine grain."""
        cells = self._rng.normal(0.0, 1.0, (self._lh // 16 + 2, self._lw // 16 + 2)).astype(np.float32)
        ys = np.linspace(0, cells.shape[0] - 1.001, self._lh)
        xs = np.linspace(0, cells.shape[1] - 1.001, self._lw)
        y0, x0 = ys.astype(int), xs.astype(int)
        fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
        c00, c01 = cells[np.ix_(y0, x0)], cells[np.ix_(y0, x0 + 1)]
        c10, c11 = cells[np.ix_(y0 + 1, x0)], cells[np.ix_(y0 + 1, x0 + 1)]
        mottle = (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy
        grain = self._rng.normal(0.0, 1.0, (self._lh, self._lw)).astype(np.float32)
        yy, xx = np.mgrid[0:self._lh, 0:self._lw].astype(np.float32)
        r2 = ((xx / self._lw - 0.5) / 0.7) ** 2 + ((yy / self._lh - 0.5) / 0.7) ** 2
        vignette = 1.0 - 0.12 * r2  # the curved mirror sees the edges a little darker
        membrane = (0.6 + 0.012 * mottle + 0.01 * grain) * vignette
        return np.asarray(np.clip(membrane, 0.0, 1.0), dtype=np.float32)

    def _membrane_u8(self) -> np.ndarray:
        return np.clip(self._membrane * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def _update_blobs(self, t_s: float) -> None:
        self._blobs = [b for b in self._blobs if t_s - b.born_s < b.life_s]
        period_s = 1.0 / self.config.fps
        if len(self._blobs) < MAX_BLOBS and self._rng.random() < period_s / BLOB_SPAWN_MEAN_S:
            w, h = self._lw, self._lh
            # Contacts stay inside the membrane's central area, away from the reference corner.
            self._blobs.append(_Blob(
                x=float(self._rng.uniform(0.3, 0.85) * w), y=float(self._rng.uniform(0.3, 0.8) * h),
                vx=float(self._rng.normal(0, 0.08) * w), vy=float(self._rng.normal(0, 0.08) * h),
                sigma=float(self._rng.uniform(0.04, 0.09) * h), depth=float(self._rng.uniform(0.5, 1.0)),
                born_s=t_s, life_s=float(self._rng.uniform(0.6, 2.5))))

    def _render(self, t_s: float, gain: float) -> tuple[bytes, float, float]:
        """One frame: the deformed membrane at render size, resized, tinted and JPEG-encoded."""
        cv2 = self._cv2
        self._update_blobs(t_s)
        reflectance = self._membrane
        if self._blobs:
            reflectance = reflectance.copy()
            for b in self._blobs:
                age = t_s - b.born_s
                envelope = math.sin(math.pi * min(age / b.life_s, 1.0))
                cx, cy = b.x + b.vx * age, b.y + b.vy * age
                r = 3.0 * b.sigma
                x0, x1 = max(0, int(cx - r)), min(self._lw, int(cx + r) + 1)
                y0, y1 = max(0, int(cy - r)), min(self._lh, int(cy + r) + 1)
                if x0 >= x1 or y0 >= y1:
                    continue
                dx = self._xx[y0:y1, x0:x1] - cx
                dy = self._yy[y0:y1, x0:x1] - cy
                height = (b.depth * envelope) * np.exp(-(dx * dx + dy * dy) / (2 * b.sigma * b.sigma))
                # Shading of the dent's slopes, lit from the upper left, and a darker centre where the
                # mirror no longer reflects the LED straight back.
                slope = (dx + dy) / b.sigma
                reflectance[y0:y1, x0:x1] += height * (0.25 * slope - 0.3)
        grey = np.clip(reflectance * (gain * 255.0), 0, 255).astype(np.uint8)
        reference = region_mean(grey, self.config.reference_region)
        mean = float(grey.mean()) / 255.0
        tinted = cv2.merge([cv2.convertScaleAbs(grey, alpha=a) for a in TINT_BGR])
        colour = cv2.resize(tinted, (self.config.width, self.config.height), interpolation=cv2.INTER_LINEAR)
        ok, buf = cv2.imencode(".jpg", colour, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
        if not ok:
            raise CameraError("simulated tactile camera: OpenCV could not encode a JPEG")
        return buf.tobytes(), reference, mean
