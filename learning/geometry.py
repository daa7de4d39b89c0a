"""Rigid-body helpers for poses and rotations: numpy float64, batched over leading dimensions.

Conventions: rotation matrices act on column vectors; poses are 4×4 homogeneous matrices ``T = [[R, p], [0, 1]]``
mapping points of the moving frame into the reference frame; quaternions are ``(w, x, y, z)`` with ``w >= 0``
returned; rot6d is the first two COLUMNS of R (Zhou et al. 2019, "On the continuity of rotation representations").
Kept numpy-only: the models never see matrices, only the features built from them.
"""

from __future__ import annotations

import logging

import numpy as np
import numpy.typing as npt

from polyumi.learning.errors import LearningError

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

_EPS = 1e-12


def _as_float(x: npt.ArrayLike) -> FloatArray:
    return np.asarray(x, dtype=np.float64)


def _check_tail(x: FloatArray, tail: tuple[int, ...], name: str) -> None:
    if x.shape[x.ndim - len(tail) :] != tail or x.ndim < len(tail):
        raise LearningError(f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {x.shape}")


def rot6d_from_matrix(rotation: npt.ArrayLike) -> FloatArray:
    """The continuous 6D rotation representation: column 0 then column 1 of R, shape (..., 6)."""
    r = _as_float(rotation)
    _check_tail(r, (3, 3), "rotation")
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def matrix_from_rot6d(x: npt.ArrayLike) -> FloatArray:
    """Gram–Schmidt of the two 3-vectors into a rotation (..., 3, 3); the exact inverse of rot6d_from_matrix on SO(3).

    Any 6-vector with two non-parallel halves maps to a valid rotation, which is why network outputs use it.
    """
    v = _as_float(x)
    _check_tail(v, (6,), "rot6d")
    a1, a2 = v[..., :3], v[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = np.where(n1 > _EPS, a1 / np.maximum(n1, _EPS), np.array([1.0, 0.0, 0.0]))
    a2p = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2p, axis=-1, keepdims=True)
    # Degenerate input (second half ~parallel to the first): any perpendicular keeps the output a rotation.
    helper = np.where(np.abs(b1[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    perp = np.cross(b1, helper)
    perp = perp / np.linalg.norm(perp, axis=-1, keepdims=True)
    ok = n2 > 1e-9 * np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-300)
    b2 = np.where(ok, a2p / np.maximum(n2, 1e-300), perp)
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_from_quat(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4) ordered (w, x, y, z); the input is normalized first."""
    qa = _as_float(q)
    _check_tail(qa, (4,), "quaternion")
    qa = qa / np.maximum(np.linalg.norm(qa, axis=-1, keepdims=True), _EPS)
    w, x, y, z = qa[..., 0], qa[..., 1], qa[..., 2], qa[..., 3]
    out = np.empty((*qa.shape[:-1], 3, 3), dtype=np.float64)
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def quat_from_matrix(rotation: npt.ArrayLike) -> FloatArray:
    """Unit quaternions (..., 4) as (w, x, y, z) with w >= 0, from rotation matrices (..., 3, 3).

    Shepperd's method: each matrix uses the formula built on the largest of (trace, R00, R11, R22), which never
    divides by a small number (the plain trace formula fails near 180° turns). No LAPACK: it runs per sample in
    DataLoader workers, where a BLAS/LAPACK thread pool on shared cores is slow.
    """
    r = _as_float(rotation)
    _check_tail(r, (3, 3), "rotation")
    m00, m01, m02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    m10, m11, m12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    m20, m21, m22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    choice = np.argmax(np.stack([tr, m00, m11, m22], axis=-1), axis=-1)
    cand = np.empty((4, *r.shape[:-2], 4), dtype=np.float64)
    # case 0: w largest
    cand[0] = np.stack([1.0 + tr, m21 - m12, m02 - m20, m10 - m01], axis=-1)
    # case 1: x largest
    cand[1] = np.stack([m21 - m12, 1.0 + m00 - m11 - m22, m01 + m10, m02 + m20], axis=-1)
    # case 2: y largest
    cand[2] = np.stack([m02 - m20, m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21], axis=-1)
    # case 3: z largest
    cand[3] = np.stack([m10 - m01, m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22], axis=-1)
    q = np.take_along_axis(np.moveaxis(cand, 0, -2), choice[..., None, None], axis=-2)[..., 0, :]
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return np.asarray(np.where(q[..., :1] < 0, -q, q), dtype=np.float64)


def pose_inverse(pose: npt.ArrayLike) -> FloatArray:
    """The inverse of rigid transforms (..., 4, 4): [[R^T, -R^T p], [0, 1]] (no general matrix inverse)."""
    t = _as_float(pose)
    _check_tail(t, (4, 4), "pose")
    r = t[..., :3, :3]
    p = t[..., :3, 3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, p)
    out[..., 3, 3] = 1.0
    return out


def make_pose(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> FloatArray:
    """Assemble poses (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    r = _as_float(rotation)
    p = _as_float(translation)
    out = np.zeros((*np.broadcast_shapes(r.shape[:-2], p.shape[:-1]), 4, 4), dtype=np.float64)
    out[..., :3, :3] = r
    out[..., :3, 3] = p
    out[..., 3, 3] = 1.0
    return out


def slerp(q0: npt.ArrayLike, q1: npt.ArrayLike, alpha: npt.ArrayLike) -> FloatArray:
    """Spherical interpolation between unit quaternions (..., 4) along the shorter arc; alpha in [0, 1]."""
    a = _as_float(q0)
    b = _as_float(q1)
    u = _as_float(alpha)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-9
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(near, u, np.sin(u * theta) / safe)
    q = w0 * a + w1 * b
    return np.asarray(q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS), dtype=np.float64)


def interpolate_poses(t_src: npt.ArrayLike, poses: npt.ArrayLike, t_query: npt.ArrayLike) -> FloatArray:
    """Poses (M, 4, 4) at t_query from samples (t_src[N], poses[N, 4, 4]): linear translation, slerp rotation.

    Clamped at both ends (a query before the first or after the last sample returns that sample): extrapolating
    a trajectory invents motion that was never demonstrated. t_src must be strictly increasing.
    """
    ts = _as_float(t_src)
    tp = _as_float(poses)
    tq = np.atleast_1d(_as_float(t_query))
    if ts.ndim != 1 or tp.shape != (ts.shape[0], 4, 4):
        raise LearningError(f"interpolate_poses: expected t (N,) and poses (N, 4, 4), got {ts.shape} and {tp.shape}")
    if ts.shape[0] == 0:
        raise LearningError("interpolate_poses: expected at least one pose sample, got 0")
    if ts.shape[0] == 1:
        return np.broadcast_to(tp[0], (tq.shape[0], 4, 4)).copy()
    if np.any(np.diff(ts) <= 0):
        raise LearningError("interpolate_poses: expected strictly increasing times")
    tc = np.clip(tq, ts[0], ts[-1])
    hi = np.clip(np.searchsorted(ts, tc, side="right"), 1, ts.shape[0] - 1)
    lo = hi - 1
    alpha = (tc - ts[lo]) / (ts[hi] - ts[lo])
    p = tp[lo, :3, 3] + alpha[:, None] * (tp[hi, :3, 3] - tp[lo, :3, 3])
    r = matrix_from_quat(slerp(quat_from_matrix(tp[lo, :3, :3]), quat_from_matrix(tp[hi, :3, :3]), alpha))
    return make_pose(r, p)


def project_to_so3(matrix: npt.ArrayLike) -> FloatArray:
    """The nearest rotation (Frobenius norm) to each (..., 3, 3) matrix, via SVD with the determinant fixed to +1."""
    m = _as_float(matrix)
    _check_tail(m, (3, 3), "matrix")
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    fix = np.ones((*m.shape[:-2], 3), dtype=np.float64)
    fix[..., 2] = d
    return np.asarray((u * fix[..., None, :]) @ vt, dtype=np.float64)


def rotation_mean(rotations: npt.ArrayLike, weights: npt.ArrayLike | None = None) -> FloatArray:
    """The weighted chordal L2 mean of rotations (K, 3, 3): the weighted matrix average projected onto SO(3).

    Deployment's temporal ensembling averages overlapping chunk predictions with it; for rotations within a
    few tens of degrees it is practically the geodesic mean and needs no iteration.
    """
    r = _as_float(rotations)
    if r.ndim != 3 or r.shape[1:] != (3, 3) or r.shape[0] == 0:
        raise LearningError(f"rotation_mean: expected (K, 3, 3) with K >= 1, got {r.shape}")
    w = np.ones(r.shape[0]) if weights is None else _as_float(weights)
    if w.shape != (r.shape[0],) or np.any(w < 0) or float(w.sum()) <= 0:
        raise LearningError(f"rotation_mean: expected {r.shape[0]} non-negative weights with a positive sum, got {w}")
    m = np.einsum("k,kij->ij", w / w.sum(), r)
    return project_to_so3(m)


def rotation_angle(rotation: npt.ArrayLike) -> FloatArray:
    """The rotation angle in radians (...,) of each (..., 3, 3) rotation, in [0, pi]."""
    r = _as_float(rotation)
    _check_tail(r, (3, 3), "rotation")
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.asarray(np.arccos(np.clip(cos, -1.0, 1.0)), dtype=np.float64)


def rigidity_error(pose: npt.ArrayLike) -> FloatArray:
    """How far each (..., 4, 4) matrix is from a rigid transform: max of |R^T R - I|, |det R - 1|, bottom row."""
    t = _as_float(pose)
    _check_tail(t, (4, 4), "pose")
    r = t[..., :3, :3]
    ortho = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(axis=(-2, -1))
    det = np.abs(np.linalg.det(r) - 1.0)
    bottom = np.abs(t[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    return np.asarray(np.maximum(np.maximum(ortho, det), bottom), dtype=np.float64)


def random_rotations(rng: np.random.Generator, n: int) -> FloatArray:
    """n rotations (n, 3, 3) uniformly distributed on SO(3) (normalized Gaussian quaternions); for tests and synth."""
    return matrix_from_quat(rng.standard_normal((n, 4)))


def axis_angle_matrix(axis: npt.ArrayLike, angle: npt.ArrayLike) -> FloatArray:
    """Rotations (..., 3, 3) about unit axes (..., 3) by angles (...,) in radians (Rodrigues)."""
    a = _as_float(axis)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    th = _as_float(angle)[..., None, None]
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    return np.asarray(np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k), dtype=np.float64)
