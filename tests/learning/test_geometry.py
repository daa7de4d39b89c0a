"""Rotations and poses: representation round trips, interpolation, the chordal rotation mean."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from polyumi.learning.errors import LearningError
from polyumi.learning.geometry import (
    axis_angle_matrix,
    interpolate_poses,
    make_pose,
    matrix_from_quat,
    matrix_from_rot6d,
    pose_inverse,
    project_to_so3,
    quat_from_matrix,
    random_rotations,
    rigidity_error,
    rot6d_from_matrix,
    rotation_angle,
    rotation_mean,
)

finite = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=finite).filter(lambda q: float(np.linalg.norm(q)) > 1e-3)
vec6 = arrays(np.float64, (6,), elements=finite).filter(
    lambda v: min(float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))) > 1e-3
    and float(np.linalg.norm(np.cross(v[:3], v[3:]))) > 1e-3 * float(np.linalg.norm(v[:3]) * np.linalg.norm(v[3:]))
)
SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, database=None)


def _is_rotation(r: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(np.allclose(r.T @ r, np.eye(3), atol=tol) and abs(np.linalg.det(r) - 1.0) < tol)


@SETTINGS
@given(quats)
def test_rot6d_round_trip_on_any_rotation(q: np.ndarray) -> None:
    r = matrix_from_quat(q)
    six = rot6d_from_matrix(r)
    assert six.shape == (6,)
    np.testing.assert_allclose(six[:3], r[:, 0])  # columns, not rows
    np.testing.assert_allclose(six[3:], r[:, 1])
    np.testing.assert_allclose(matrix_from_rot6d(six), r, atol=1e-12)


@SETTINGS
@given(vec6)
def test_any_6d_vector_maps_to_a_rotation_whose_first_column_follows_it(v: np.ndarray) -> None:
    r = matrix_from_rot6d(v)
    assert _is_rotation(r, 1e-8)
    np.testing.assert_allclose(r[:, 0], v[:3] / np.linalg.norm(v[:3]), atol=1e-9)
    assert float(r[:, 1] @ v[3:]) > 0  # Gram–Schmidt keeps the second vector's side


def test_degenerate_6d_vectors_still_give_rotations() -> None:
    bad = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 2, 0, 0], [0, 1, 0, 0, -3, 0], [1, 0, 0, 1e-300, 0, 0]], float)
    for r in matrix_from_rot6d(bad):
        assert _is_rotation(r, 1e-12)


@SETTINGS
@given(quats)
def test_quaternion_round_trip_with_non_negative_w(q: np.ndarray) -> None:
    r = matrix_from_quat(q)
    q2 = quat_from_matrix(r)
    assert q2[0] >= 0
    assert abs(np.linalg.norm(q2) - 1.0) < 1e-12
    qn = q / np.linalg.norm(q)
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_allclose(matrix_from_quat(q2), r, atol=1e-12)


def test_quaternion_conventions_and_half_turns() -> None:
    r = axis_angle_matrix([0.0, 0.0, 1.0], math.pi / 2)
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # acts on column vectors
    c = math.cos(math.pi / 4)
    np.testing.assert_allclose(quat_from_matrix(r), [c, 0.0, 0.0, c], atol=1e-12)  # (w, x, y, z)
    rng = np.random.default_rng(1)
    axes = rng.standard_normal((50, 3))
    half = axis_angle_matrix(axes, np.full(50, math.pi))  # the trace formula divides by ~0 here
    np.testing.assert_allclose(matrix_from_quat(quat_from_matrix(half)), half, atol=1e-12)
    np.testing.assert_allclose(rotation_angle(half), math.pi, atol=1e-7)


def test_batched_shapes() -> None:
    rng = np.random.default_rng(0)
    r = random_rotations(rng, 24).reshape(2, 3, 4, 3, 3)
    assert rot6d_from_matrix(r).shape == (2, 3, 4, 6)
    assert matrix_from_rot6d(rot6d_from_matrix(r)).shape == (2, 3, 4, 3, 3)
    assert quat_from_matrix(r).shape == (2, 3, 4, 4)
    t = make_pose(r, rng.standard_normal((2, 3, 4, 3)))
    assert t.shape == (2, 3, 4, 4, 4)
    np.testing.assert_allclose(pose_inverse(t) @ t, np.broadcast_to(np.eye(4), t.shape), atol=1e-12)
    with pytest.raises(LearningError, match=r"expected shape \(\.\.\., 3, 3\)"):
        rot6d_from_matrix(np.zeros((4, 4)))


def test_pose_inverse_is_the_rigid_inverse() -> None:
    rng = np.random.default_rng(2)
    t = make_pose(random_rotations(rng, 10), rng.standard_normal((10, 3)))
    np.testing.assert_allclose(pose_inverse(t), np.linalg.inv(t), atol=1e-12)
    assert np.all(rigidity_error(t) < 1e-12)
    bad = t.copy()
    bad[0, :3, :3] *= 1.01
    reflect = t.copy()
    reflect[1, :3, 0] *= -1
    err = rigidity_error(np.stack([bad[0], reflect[1], t[2]]))
    assert err[0] > 0.01 and err[1] > 1.0 and err[2] < 1e-12


def test_interpolation_is_linear_in_translation_and_geodesic_in_rotation() -> None:
    r0 = np.eye(3)
    r1 = axis_angle_matrix([0.0, 0.0, 1.0], 1.0)
    poses = np.stack([make_pose(r0, [0.0, 0.0, 0.0]), make_pose(r1, [1.0, 2.0, 3.0])])
    out = interpolate_poses([0.0, 2.0], poses, [0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(out[0], poses[0], atol=1e-12)
    np.testing.assert_allclose(out[3], poses[1], atol=1e-12)
    np.testing.assert_allclose(out[1, :3, 3], [0.25, 0.5, 0.75])
    np.testing.assert_allclose(out[1, :3, :3], axis_angle_matrix([0.0, 0.0, 1.0], 0.25), atol=1e-12)
    np.testing.assert_allclose(out[2, :3, :3], axis_angle_matrix([0.0, 0.0, 1.0], 0.5), atol=1e-12)
    assert all(_is_rotation(p[:3, :3]) for p in out)


def test_interpolation_clamps_and_takes_the_short_arc() -> None:
    r1 = axis_angle_matrix([1.0, 0.0, 0.0], 3.0)  # 172°: the short way is through 86°, not 274°/2
    poses = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.0]), make_pose(r1, [1.0, 0.0, 0.0])])
    out = interpolate_poses([1.0, 2.0], poses, [-5.0, 1.5, 9.0])
    np.testing.assert_allclose(out[0], poses[0], atol=1e-12)  # no extrapolation
    np.testing.assert_allclose(out[2], poses[1], atol=1e-12)
    np.testing.assert_allclose(rotation_angle(out[1, :3, :3]), 1.5, atol=1e-9)
    one = interpolate_poses([0.0], poses[:1], [3.0, 4.0])
    assert one.shape == (2, 4, 4)
    with pytest.raises(LearningError, match="strictly increasing"):
        interpolate_poses([0.0, 0.0], poses, [0.0])


def test_rotation_mean() -> None:
    axis = np.array([0.3, -0.5, 0.8])
    pair = axis_angle_matrix(np.stack([axis, axis]), np.array([0.4, -0.4]))
    np.testing.assert_allclose(rotation_mean(pair), np.eye(3), atol=1e-12)
    rng = np.random.default_rng(3)
    q = random_rotations(rng, 1)[0]
    small = axis_angle_matrix(rng.standard_normal((5, 3)), rng.uniform(0.0, 0.3, 5))
    w = rng.uniform(0.1, 1.0, 5)
    m = rotation_mean(small, w)
    assert _is_rotation(m)
    np.testing.assert_allclose(rotation_mean(q[None] @ small, w), q @ m, atol=1e-10)  # left-invariant
    np.testing.assert_allclose(rotation_mean(np.stack([q, q, q])), q, atol=1e-12)
    # weights pull the mean: all weight on one rotation returns it
    np.testing.assert_allclose(rotation_mean(small, [0, 0, 1.0, 0, 0]), small[2], atol=1e-12)
    with pytest.raises(LearningError, match="non-negative weights"):
        rotation_mean(small, -w)
    with pytest.raises(LearningError, match="K >= 1"):
        rotation_mean(np.zeros((0, 3, 3)))


def test_project_to_so3_fixes_noise_and_reflections() -> None:
    rng = np.random.default_rng(4)
    r = random_rotations(rng, 20)
    noisy = r + rng.normal(0.0, 1e-4, r.shape)
    p = project_to_so3(noisy)
    assert all(_is_rotation(x) for x in p)
    assert np.abs(p - r).max() < 1e-3
    flipped = r.copy()
    flipped[:, :, 2] *= -1  # det -1: the nearest rotation still has det +1
    assert np.allclose(np.linalg.det(project_to_so3(flipped)), 1.0)
