"""The twin's cameras: the wrist (GoPro) view and the tactile finger's internal view.

Each renderer owns one `mujoco.Renderer` (one offscreen GL context) and reuses it for every frame: creating a
context costs far more than a frame, and the software EGL used on CI needs ~20-40 ms per small frame already.
A renderer must be used from the thread that created it (GL contexts are bound to threads).

The tactile image is the MuJoCo render from `tactile_cam`, which looks at the back of the semi-transparent pad,
plus an imprint: the pad's contacts with each object become one pressed patch (their convex hull, soft-edged)
whose depth and size grow with the normal force, tinted and side-lit like a photometric tactile sensor (the gel
takes its LEDs' colour where pressed, one flank brightens, the other darkens), so the policy sees touch in the
image as it does with the real finger.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import mujoco
import numpy as np

from polyumi.host.errors import SimError
from polyumi.host.sim.scene import CAMERA_GEOM_GROUPS, Scene

__all__ = ["CameraRenderer", "ImprintStyle", "TactileRenderer"]

logger = logging.getLogger(__name__)


class CameraRenderer:
    """Renders one camera of `scene` at (width, height) as (H, W, 3) uint8 RGB."""

    def __init__(self, scene: Scene, camera_id: int, width: int, height: int) -> None:
        model = scene.model
        if not 0 <= camera_id < model.ncam:
            raise SimError(f"camera id {camera_id} is not in the scene (it has {model.ncam} cameras)")
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise SimError(f"{width}x{height} exceeds the scene's offscreen buffer "
                           f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}")
        self.scene = scene
        self.camera_id = camera_id
        self.width = width
        self.height = height
        try:
            self._renderer: mujoco.Renderer | None = mujoco.Renderer(model, height, width)
        except Exception as exc:  # mujoco raises FatalError / RuntimeError when no GL backend loads
            raise SimError(f"cannot create an offscreen renderer ({exc}); headless machines need MUJOCO_GL=egl "
                           "(or osmesa) set before mujoco is first imported") from exc
        # The robot's cameras see geom groups 0, 1 and the arm's hulls (not its heavy visual meshes, nor hidden
        # helper geoms in group 3); sites stay hidden.
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = [int(g in CAMERA_GEOM_GROUPS) for g in range(len(self._option.geomgroup))]
        self._option.sitegroup[:] = 0

    def render(self) -> np.ndarray:
        """The current view (call after the physics step whose state should be seen)."""
        if self._renderer is None:
            raise SimError("the renderer is closed")
        self._renderer.update_scene(self.scene.data, camera=self.camera_id, scene_option=self._option)
        image: np.ndarray = self._renderer.render()
        return image

    def close(self) -> None:
        """Release the GL context; idempotent."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@dataclass(frozen=True)
class ImprintStyle:
    """How contacts on the pad look: the dent's radius and depth grow with force and saturate like a gel."""

    radius_m: float = 0.0025  # dent radius (Gaussian sigma) at zero force
    radius_per_sqrt_n: float = 0.0012  # growth with sqrt(normal force)
    max_radius_m: float = 0.008
    saturation_n: float = 6.0  # depth = 1 - exp(-F / saturation)
    max_shift_m: float = 0.002  # how far shear drags the gel (markers and dent) across the pad, at most
    markers: tuple[int, int] = (11, 6)  # the gel's marker dots (columns, rows), evenly over the view
    marker_radius_px: float = 2.0
    marker_darkness: float = 0.55
    shear_saturation_n: float = 20.0  # the shear force that drags it that far
    light: tuple[float, float] = (0.6, -0.8)  # image-plane direction of the shading light (x right, y down)
    opacity: float = 0.75  # how far a full-depth dent blends toward `tint`
    relief: float = 0.35  # side-lit shading of the dent's flanks (fraction of full scale)
    tint: tuple[float, float, float] = (1.0, 0.55, 0.3)  # the pressed gel's colour under its LEDs (RGB 0-1)

    def __post_init__(self) -> None:
        if not 0 < self.radius_m <= self.max_radius_m:
            raise ValueError(f"need 0 < radius_m <= max_radius_m, got {self.radius_m}, {self.max_radius_m}")
        if min(self.markers) < 0 or self.marker_radius_px <= 0 or not 0 <= self.marker_darkness <= 1:
            raise ValueError(f"need markers >= 0, marker_radius_px > 0, 0 <= marker_darkness <= 1; got "
                             f"{self.markers}, {self.marker_radius_px}, {self.marker_darkness}")
        if self.max_shift_m < 0 or self.shear_saturation_n <= 0:
            raise ValueError(f"need max_shift_m >= 0 and shear_saturation_n > 0, got {self.max_shift_m}, "
                             f"{self.shear_saturation_n}")
        if self.radius_per_sqrt_n < 0 or self.saturation_n <= 0 or not 0 <= self.opacity <= 1 or self.relief < 0:
            raise ValueError("need radius_per_sqrt_n >= 0, saturation_n > 0, 0 <= opacity <= 1, relief >= 0; got "
                             f"{self.radius_per_sqrt_n}, {self.saturation_n}, {self.opacity}, {self.relief}")


class TactileRenderer(CameraRenderer):
    """The tactile finger's camera: the render through the pad, the contact imprint and the gel's markers."""

    def __init__(self, scene: Scene, width: int, height: int, style: ImprintStyle | None = None) -> None:
        super().__init__(scene, scene.tactile_camera_id, width, height)
        self.style = style or ImprintStyle()
        self._pixels_y, self._pixels_x = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
        # Pinhole focal length in pixels from the vertical field of view (MuJoCo's camera model).
        self._focal = 0.5 * height / math.tan(math.radians(float(scene.model.cam_fovy[self.camera_id])) / 2)
        cols, rows = self.style.markers
        u, v = np.meshgrid(np.linspace(0.07, 0.93, cols) * width, np.linspace(0.1, 0.9, rows) * height)
        self.marker_rest = np.column_stack([u.ravel(), v.ravel()])  # (n, 2) pixels, where the markers sit unloaded
        radius = self.style.marker_radius_px
        half = math.ceil(3 * radius)
        yy, xx = np.mgrid[-half:half + 1, -half:half + 1].astype(np.float32)
        self._stamp_half = half
        self._stamp_grid = (xx, yy)

    def render(self) -> np.ndarray:
        image = super().render().astype(np.float32)
        height_map, markers = self._press()
        style = self.style
        if height_map is not None:
            gy, gx = np.gradient(height_map)
            lx, ly = style.light
            # The pressed gel takes the colour of its LEDs (blend toward `tint` with the depth), and is lit from
            # the side: the dent's flank facing the light brightens, the other darkens.
            scale = float(max(self.width, self.height)) * 0.1
            relief = np.clip((gx * lx + gy * ly) * scale, -1.0, 1.0) * style.relief
            alpha = (style.opacity * height_map)[..., None]
            tint = np.asarray(style.tint, dtype=np.float32) * 255.0
            image = image * (1.0 - alpha) + alpha * tint + (relief * 255.0)[..., None]
        self._draw_markers(image, markers)
        result: np.ndarray = np.clip(image, 0, 255).astype(np.uint8)
        return result

    def imprint(self) -> np.ndarray | None:
        """The (H, W) float32 dent depth in [0, 1] from what presses on the pad now, or None without contact."""
        return self._press()[0]

    def markers(self) -> np.ndarray:
        """(n, 2) the markers' current image positions (pixels): at rest without shear."""
        return self._press()[1]

    def _press(self) -> tuple[np.ndarray | None, np.ndarray]:
        """The dent depth map and the marker positions.

        MuJoCo reports a flat contact as the corners of its contact polygon, so the contacts with one object are
        merged into their convex hull (one pressed patch with soft edges), whose depth follows the object's total
        normal force; a single point or an edge gives a round or elongated dent. Shear (the tangential force,
        e.g. a held tool dragged over a board) drags the gel's surface along it: the markers inside the patch
        move by up to `max_shift_m`, and the patch with them."""
        scene = self.scene
        contacts = scene.tactile_contacts()
        keep = contacts.normal_force > 1e-3
        if not keep.any():
            return None, self.marker_rest
        data, cam = scene.data, self.camera_id
        rotation = data.cam_xmat[cam].reshape(3, 3)
        local = (contacts.position[keep] - data.cam_xpos[cam]) @ rotation  # camera frame: looks along -z
        depth = np.maximum(-local[:, 2], 1e-4)
        pixels = np.column_stack([self.width / 2 + self._focal * local[:, 0] / depth,
                                  self.height / 2 - self._focal * local[:, 1] / depth])
        force, normal_force = contacts.force[keep], contacts.normal_force[keep]
        shear = (force - contacts.normal[keep] * normal_force[:, None]) @ rotation  # camera frame
        others = contacts.other_geom[keep]
        style = self.style
        out = np.zeros((self.height, self.width), dtype=np.float32)
        markers = self.marker_rest.copy()
        ix = np.clip(self.marker_rest[:, 0].astype(int), 0, self.width - 1)
        iy = np.clip(self.marker_rest[:, 1].astype(int), 0, self.height - 1)
        for other in np.unique(others):
            group = others == other
            total = float(normal_force[group].sum())
            distance = float(depth[group].mean())
            radius_m = min(style.radius_m + style.radius_per_sqrt_n * math.sqrt(total), style.max_radius_m)
            sigma = self._focal * radius_m / distance
            drag = shear[group].sum(axis=0)[:2] * np.array([1.0, -1.0])  # image axes: x right, y down
            magnitude = float(np.hypot(*drag))
            shift = np.zeros(2)
            if magnitude > 1e-6:
                travel = style.max_shift_m * min(magnitude / style.shear_saturation_n, 1.0)
                shift = drag / magnitude * self._focal * travel / distance
            profile = _hull_profile(self._pixels_x, self._pixels_y, pixels[group], sigma)
            markers += profile[iy, ix, None] * shift  # the gel moves where it is held
            shifted = _hull_profile(self._pixels_x, self._pixels_y, pixels[group] + shift, sigma) if (
                magnitude > 1e-6) else profile
            np.maximum(out, (1.0 - math.exp(-total / style.saturation_n)) * shifted, out=out)
        return out, markers

    def _draw_markers(self, image: np.ndarray, markers: np.ndarray) -> None:
        """Darken a small Gaussian dot at each marker position (in place)."""
        style, half = self.style, self._stamp_half
        xx, yy = self._stamp_grid
        for x, y in markers:
            cx, cy = round(x), round(y)
            x0, x1, y0, y1 = cx - half, cx + half + 1, cy - half, cy + half + 1
            if x0 < 0 or y0 < 0 or x1 > self.width or y1 > self.height:
                continue
            dot = np.exp(-((xx - (x - cx)) ** 2 + (yy - (y - cy)) ** 2) / (2 * style.marker_radius_px ** 2))
            image[y0:y1, x0:x1] *= (1.0 - style.marker_darkness * dot)[..., None]


def _hull_profile(px: np.ndarray, py: np.ndarray, points: np.ndarray, sigma: float) -> np.ndarray:
    """1 inside the convex hull of `points` (pixels), falling off as a Gaussian of the distance outside it."""
    hull = _convex_hull(points)
    dist2 = np.full(px.shape, np.inf, dtype=np.float32)
    inside = np.ones(px.shape, dtype=bool) if len(hull) >= 3 else np.zeros(px.shape, dtype=bool)
    for i in range(len(hull)):
        ax, ay = hull[i]
        bx, by = hull[(i + 1) % len(hull)]
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        t = np.clip(((px - ax) * ex + (py - ay) * ey) / length2, 0.0, 1.0) if length2 > 0 else np.zeros_like(px)
        np.minimum(dist2, (px - ax - t * ex) ** 2 + (py - ay - t * ey) ** 2, out=dist2)
        if len(hull) >= 3:
            inside &= (ex * (py - ay) - ey * (px - ax)) >= 0  # left of every edge of the counter-clockwise hull
    dist2[inside] = 0.0
    result: np.ndarray = np.exp(-dist2 / (2 * sigma * sigma))
    return result


def _convex_hull(points: np.ndarray) -> list[tuple[float, float]]:
    """Andrew's monotone chain: the hull's vertices counter-clockwise (1 or 2 points when degenerate)."""
    unique = sorted({(round(float(x), 3), round(float(y), 3)) for x, y in points})
    if len(unique) <= 2:
        return unique

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in unique:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(unique):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    return hull if len(hull) >= 3 else hull[:2]
