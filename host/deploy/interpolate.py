"""Turning 10 Hz waypoints into 1 kHz targets: linear position + slerp rotation, and speed-limit retiming.

A `Trajectory` is sampled at the control rate (`sample`, or `TrajectorySampler` which precomputes quaternions
and segment twists once so a 1 kHz loop pays a few microseconds per tick). Outside its time span it holds the
first / last waypoint. `limit_speed` is applied by the arm backends when a trajectory arrives: it starts the
trajectory at the CURRENT command (so the first segment interpolates from where the arm is being held instead
of jumping to the first waypoint) and delays waypoints just enough that no segment is faster than the limits.
"""

from __future__ import annotations

import bisect
import logging
import math

import numpy as np
import numpy.typing as npt

from polyumi.host.deploy.types import Trajectory
from polyumi.host.errors import DeployError
from polyumi.learning.geometry import quat_from_matrix, rotation_angle

logger = logging.getLogger(__name__)

__all__ = [
    "MAX_ANGULAR_SPEED",
    "MAX_LINEAR_SPEED",
    "MIN_SEGMENT_S",
    "TrajectorySampler",
    "limit_speed",
    "sample",
    "validate",
]

FloatArray = npt.NDArray[np.float64]

MAX_LINEAR_SPEED = 0.25  # m/s of the TCP along any segment (PolyUMI demonstrations stay well below)
MAX_ANGULAR_SPEED = 1.0  # rad/s of the TCP's rotation along any segment
MIN_SEGMENT_S = 0.001  # one control tick: retimed waypoints stay strictly increasing


def validate(traj: Trajectory) -> None:
    """Raise DeployError unless `traj` has K >= 1 finite rigid poses at strictly increasing times."""
    times = np.asarray(traj.times)
    poses = np.asarray(traj.poses)
    widths = np.asarray(traj.widths)
    if times.ndim != 1 or times.shape[0] == 0:
        raise DeployError(f"Trajectory: expected times of shape (K,) with K >= 1, got {times.shape}")
    k = times.shape[0]
    if poses.shape != (k, 4, 4):
        raise DeployError(f"Trajectory: expected poses of shape ({k}, 4, 4), got {poses.shape}")
    if widths.size and widths.shape != (k,):
        raise DeployError(f"Trajectory: expected widths of shape ({k},) or empty, got {widths.shape}")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(poses)) and np.all(np.isfinite(widths))):
        raise DeployError("Trajectory: times, poses and widths must be finite")
    if k > 1 and np.any(np.diff(times) <= 0):
        raise DeployError(f"Trajectory: times must be strictly increasing, got {times.tolist()}")
    r = poses[:, :3, :3]
    ortho = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max()
    if ortho > 1e-4 or np.any(np.linalg.det(r) < 0):
        raise DeployError(f"Trajectory: poses must hold rotations (|RᵀR − I| = {ortho:.2g})")


class TrajectorySampler:
    """A validated trajectory with its quaternions and per-segment twists precomputed for 1 kHz sampling."""

    def __init__(self, traj: Trajectory) -> None:
        validate(traj)
        self.trajectory = traj
        self.times: list[float] = [float(t) for t in traj.times]
        poses = np.asarray(traj.poses, dtype=np.float64)
        self._pos = poses[:, :3, 3].copy()
        quats = quat_from_matrix(poses[:, :3, :3])
        # Keep consecutive quaternions in the same hemisphere so slerp takes the shorter arc.
        if len(quats) > 1:
            flips = np.where(np.sum(quats[1:] * quats[:-1], axis=1) < 0, -1.0, 1.0)
            quats[1:] *= np.cumprod(flips)[:, None]
        self._quat = quats
        self._widths: list[float] | None = [float(w) for w in traj.widths] if np.asarray(traj.widths).size else None
        k = len(self.times)
        # Per-segment twists, vectorized: v = Δp/Δt, ω = log(R_{i+1} R_iᵀ)/Δt (constant along a slerp segment).
        self._twist = np.zeros((max(k - 1, 0), 6))
        self._theta: list[float] = []
        if k > 1:
            dt = np.diff(np.asarray(self.times))
            self._twist[:, :3] = np.diff(self._pos, axis=0) / dt[:, None]
            rel = poses[1:, :3, :3] @ np.swapaxes(poses[:-1, :3, :3], -1, -2)
            angle = rotation_angle(rel)
            axis = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
            norm = np.linalg.norm(axis, axis=1)
            # near a half turn the antisymmetric part vanishes: the axis is the symmetric part's main column
            for i in np.flatnonzero((norm < 1e-6) & (angle > 1.0)):
                sym = 0.5 * (rel[i] + rel[i].T) + np.eye(3)
                axis[i] = sym[:, int(np.argmax(np.diag(sym)))]
                norm[i] = float(np.linalg.norm(axis[i]))
            ok = norm > 1e-12
            self._twist[ok, 3:] = axis[ok] / norm[ok, None] * (angle[ok] / dt[ok])[:, None]
            dots = np.abs(np.sum(quats[1:] * quats[:-1], axis=1))
            self._theta = np.arccos(np.minimum(dots, 1.0)).tolist()

    @property
    def start(self) -> float:
        return self.times[0]

    @property
    def end(self) -> float:
        return self.times[-1]

    def sample_into(self, t: float, pose: FloatArray, twist: FloatArray | None = None) -> float | None:
        """Write the pose at time t into `pose` (4, 4) (and its twist (6,) into `twist`); return the width
        target (linear between waypoints) or None when the trajectory has no widths. Allocation-free."""
        times = self.times
        k = len(times)
        if t <= times[0] or k == 1:
            i, a, moving = 0, 0.0, False
        elif t >= times[-1]:
            i, a, moving = k - 2, 1.0, False
        else:
            i = bisect.bisect_right(times, t) - 1
            a = (t - times[i]) / (times[i + 1] - times[i])
            moving = True
        if k == 1:
            p = self._pos[0]
            pose[:3, 3] = p
            w, x, y, z = self._quat[0]
        else:
            p0 = self._pos[i]
            p1 = self._pos[i + 1]
            pose[0, 3] = p0[0] + a * (p1[0] - p0[0])
            pose[1, 3] = p0[1] + a * (p1[1] - p0[1])
            pose[2, 3] = p0[2] + a * (p1[2] - p0[2])
            q0 = self._quat[i]
            q1 = self._quat[i + 1]
            theta = self._theta[i]
            if theta < 1e-6:
                w0, w1 = 1.0 - a, a
            else:
                s = math.sin(theta)
                w0, w1 = math.sin((1.0 - a) * theta) / s, math.sin(a * theta) / s
            w = w0 * q0[0] + w1 * q1[0]
            x = w0 * q0[1] + w1 * q1[1]
            y = w0 * q0[2] + w1 * q1[2]
            z = w0 * q0[3] + w1 * q1[3]
            n = math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / n, x / n, y / n, z / n
        pose[0, 0] = 1 - 2 * (y * y + z * z)
        pose[0, 1] = 2 * (x * y - w * z)
        pose[0, 2] = 2 * (x * z + w * y)
        pose[1, 0] = 2 * (x * y + w * z)
        pose[1, 1] = 1 - 2 * (x * x + z * z)
        pose[1, 2] = 2 * (y * z - w * x)
        pose[2, 0] = 2 * (x * z - w * y)
        pose[2, 1] = 2 * (y * z + w * x)
        pose[2, 2] = 1 - 2 * (x * x + y * y)
        pose[3, :3] = 0.0
        pose[3, 3] = 1.0
        if twist is not None:
            if moving:
                twist[:] = self._twist[i]
            else:
                twist[:] = 0.0
        if self._widths is None:
            return None
        if k == 1:
            return self._widths[0]
        return self._widths[i] + a * (self._widths[i + 1] - self._widths[i])

    def sample(self, t: float) -> tuple[FloatArray, float | None]:
        """The pose (4, 4) and width (or None) at time t."""
        pose = np.eye(4)
        width = self.sample_into(t, pose)
        return pose, width

    def twist(self, t: float) -> FloatArray:
        """The (6,) [v, ω] of the segment containing t (zero while holding outside the time span)."""
        out = np.zeros(6)
        self.sample_into(t, np.eye(4), out)
        return out


def sample(traj: Trajectory, t: float) -> tuple[FloatArray, float | None]:
    """The pose (4, 4) and gripper width (None without widths) of `traj` at time t: linear translation and slerp
    rotation between waypoints, the first / last waypoint held outside [times[0], times[-1]].

    For one query; a control loop keeps a `TrajectorySampler` instead (no per-call precomputation)."""
    return TrajectorySampler(traj).sample(t)


def limit_speed(traj: Trajectory, start_pose: npt.ArrayLike, start_time: float, *,
                max_linear: float = MAX_LINEAR_SPEED, max_angular: float = MAX_ANGULAR_SPEED,
                start_width: float | None = None) -> Trajectory:
    """`traj` retimed to start at (start_time, start_pose) with no segment faster than the limits.

    Waypoints at or before `start_time` are dropped (the last one is kept if all are past: it is where the
    trajectory ends). Each kept waypoint i gets t'_i = max(t_i, t'_{i-1} + need_i), need_i being the segment's
    length / max_linear or its rotation / max_angular (whichever is longer, at least one tick): a too-fast
    segment is stretched and later waypoints catch up with their original times as soon as the speed allows, so
    a slow-down does not accumulate lag. Widths are kept (the start gets `start_width`, default the first kept
    width).
    """
    validate(traj)
    if not (max_linear > 0 and max_angular > 0):
        raise DeployError(f"limit_speed: limits must be > 0, got {max_linear} m/s, {max_angular} rad/s")
    start = np.asarray(start_pose, dtype=np.float64)
    if start.shape != (4, 4):
        raise DeployError(f"limit_speed: start_pose must be (4, 4), got {start.shape}")
    times = np.asarray(traj.times, dtype=np.float64)
    poses = np.asarray(traj.poses, dtype=np.float64)
    widths = np.asarray(traj.widths, dtype=np.float64)
    keep = np.flatnonzero(times > start_time)
    if keep.size == 0:
        keep = np.array([times.shape[0] - 1])
    kept_poses = poses[keep]
    all_poses = np.concatenate([start[None], kept_poses])
    dist = np.linalg.norm(np.diff(all_poses[:, :3, 3], axis=0), axis=1)
    rel = all_poses[1:, :3, :3] @ np.swapaxes(all_poses[:-1, :3, :3], -1, -2)
    angle = rotation_angle(rel)
    need = np.maximum(np.maximum(dist / max_linear, angle / max_angular), MIN_SEGMENT_S)
    out_t = np.empty(keep.size + 1)
    out_t[0] = start_time
    stretched = 0
    for j, i in enumerate(keep):
        earliest = out_t[j] + need[j]
        if times[i] < earliest:
            stretched += 1
        out_t[j + 1] = max(times[i], earliest)
    if stretched:
        logger.debug("limit_speed: %d of %d segments slowed to %.2f m/s, %.2f rad/s", stretched, keep.size,
                     max_linear, max_angular)
    out_w = np.zeros(0)
    if widths.size:
        w0 = float(widths[keep[0]]) if start_width is None else float(start_width)
        out_w = np.concatenate([[w0], widths[keep]])
    return Trajectory(times=out_t, poses=all_poses, widths=out_w)
