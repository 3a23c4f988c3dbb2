"""Tests for core.geometry: rotations, rotation vectors, angular rates and twist transforms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import (
    angles_from_rotation,
    angular_rate_matrix,
    homogeneous,
    invert,
    platform_transform,
    rot_x,
    rot_y,
    rot_z,
    rotation_from_angles,
    rotation_from_rotvec,
    rotvec_from_rotation,
    skew,
    twist_transform,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=40)
angle = st.floats(-3.1, 3.1)
angles = st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)).map(np.array)
vec3 = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array)


def _vee(S):
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def _is_rotation(R):
    return np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)


def test_elementary_rotations_turn_counterclockwise():
    a = 0.3
    np.testing.assert_allclose(rot_z(a) @ [1, 0, 0], [np.cos(a), np.sin(a), 0], atol=1e-15)
    np.testing.assert_allclose(rot_x(a) @ [0, 1, 0], [0, np.cos(a), np.sin(a)], atol=1e-15)
    np.testing.assert_allclose(rot_y(a) @ [0, 0, 1], [np.sin(a), 0, np.cos(a)], atol=1e-15)


@SETTINGS
@given(r=angles)
def test_angles_round_trip(r):
    R = rotation_from_angles(r)
    assert _is_rotation(R)
    np.testing.assert_allclose(R, rot_z(r[2]) @ rot_y(r[1]) @ rot_x(r[0]), atol=1e-15)
    np.testing.assert_allclose(angles_from_rotation(R), r, atol=1e-9)


@SETTINGS
@given(u=vec3, scale=st.floats(0.0, 3.0))
def test_rotvec_round_trip(u, scale):
    n = np.linalg.norm(u)
    u = u / n * scale if n > 1e-6 else np.zeros(3)
    R = rotation_from_rotvec(u)
    assert _is_rotation(R)
    np.testing.assert_allclose(rotvec_from_rotation(R), u, atol=1e-9)
    if scale > 1e-6:
        np.testing.assert_allclose(R @ u, u, atol=1e-12)  # the axis is fixed


@pytest.mark.parametrize("u", [np.array([1e-10, -2e-10, 3e-11]), np.array([0.0, 0.0, 1e-7])])
def test_rotvec_small_angles(u):
    R = rotation_from_rotvec(u)
    np.testing.assert_allclose(rotvec_from_rotation(R), u, rtol=1e-6, atol=1e-18)
    np.testing.assert_allclose(R, np.eye(3) + skew(u), atol=1e-13)


def test_rotvec_matches_angles_for_single_axis():
    np.testing.assert_allclose(rotvec_from_rotation(rot_x(0.4)), [0.4, 0, 0], atol=1e-14)
    np.testing.assert_allclose(rotvec_from_rotation(rot_y(-1.2)), [0, -1.2, 0], atol=1e-14)
    np.testing.assert_allclose(rotvec_from_rotation(rot_z(2.5)), [0, 0, 2.5], atol=1e-12)


@SETTINGS
@given(a=vec3, b=vec3)
def test_skew_is_the_cross_product(a, b):
    np.testing.assert_allclose(skew(a) @ b, np.cross(a, b), atol=1e-15)
    np.testing.assert_allclose(skew(a), -skew(a).T)


@SETTINGS
@given(r=angles)
def test_angular_rate_matrix_matches_finite_differences(r):
    """w = E(r) r_dot with skew(w) = dR/dt R^T (w in the base frame), column by column."""
    E = angular_rate_matrix(r)
    R = rotation_from_angles(r)
    h = 1e-6
    for k in range(3):
        dr = np.zeros(3)
        dr[k] = h
        dR = (rotation_from_angles(r + dr) - rotation_from_angles(r - dr)) / (2 * h)
        S = dR @ R.T
        np.testing.assert_allclose(S, -S.T, atol=1e-8)
        np.testing.assert_allclose(_vee(S), E[:, k], atol=1e-8)


def _moving_point(X, u, w, c, t):
    """Rigid motion with angular velocity w about point c and translational velocity u of c."""
    return rotation_from_rotvec(w * t) @ (X - c) + c + u * t


@SETTINGS
@given(r=angles, p=vec3, u=vec3, w=vec3, c=vec3)
def test_twist_transform_moves_the_reference_point(r, p, u, w, c):
    """aV_b maps (v at b's origin, w) in b coordinates to (v at a's origin, w) in a coordinates."""
    R_ab = rotation_from_angles(r)
    h = 1e-6
    vel = lambda X: (_moving_point(X, u, w, c, h) - _moving_point(X, u, w, c, -h)) / (2 * h)
    v_b = R_ab.T @ vel(p)  # velocity of the body point at b's origin, b coordinates
    w_b = R_ab.T @ w
    twist_a = twist_transform(R_ab, p) @ np.concatenate([v_b, w_b])
    np.testing.assert_allclose(twist_a[:3], vel(np.zeros(3)), atol=1e-8)
    np.testing.assert_allclose(twist_a[3:], w, atol=1e-12)


@SETTINGS
@given(r1=angles, p1=vec3, r2=angles, p2=vec3)
def test_twist_transform_composes_and_inverts(r1, p1, r2, p2):
    T_ab = homogeneous(rotation_from_angles(r1), p1)
    T_bc = homogeneous(rotation_from_angles(r2), p2)
    T_ac = T_ab @ T_bc
    V = lambda T: twist_transform(T[:3, :3], T[:3, 3])
    np.testing.assert_allclose(V(T_ab) @ V(T_bc), V(T_ac), atol=1e-12)
    np.testing.assert_allclose(V(T_ab) @ V(invert(T_ab)), np.eye(6), atol=1e-12)


@SETTINGS
@given(r=angles, t=vec3)
def test_invert(r, t):
    T = homogeneous(rotation_from_angles(r), t)
    np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T @ invert(T), np.eye(4), atol=1e-12)


@SETTINGS
@given(t=vec3, r=st.tuples(*[st.floats(-0.4, 0.4)] * 3).map(np.array), c=vec3)
def test_platform_transform_rotates_about_the_pivot(t, r, c):
    q = np.concatenate([t * 1e-2, r])
    T = platform_transform(q, c)
    R = rotation_from_angles(r)
    # T_FP = Trans(c + t) R Trans(-c)
    expected = homogeneous(np.eye(3), c + q[:3]) @ homogeneous(R, np.zeros(3)) @ homogeneous(np.eye(3), -c)
    np.testing.assert_allclose(T, expected, atol=1e-14)
    # the pivot moves by t, whatever the rotation
    np.testing.assert_allclose((T @ np.r_[c, 1.0])[:3], c + q[:3], atol=1e-14)


def test_platform_transform_home_and_pure_rotation():
    c = np.array([0.0, 0.0, 0.5e-3])
    np.testing.assert_allclose(platform_transform(np.zeros(6), c), np.eye(4), atol=1e-15)
    T = platform_transform(np.array([0, 0, 0, 0, 0, np.pi / 2]), c)
    np.testing.assert_allclose(T @ [1e-3, 0, 0.5e-3, 1], [0, 1e-3, 0.5e-3, 1], atol=1e-15)


def test_pose_from_platform_transform_inverts_platform_transform():
    from core.geometry import platform_transform, pose_from_platform_transform

    rng = np.random.default_rng(3)
    pivot = np.array([1e-3, -2e-3, 0.5e-3])
    for _ in range(50):
        q = np.concatenate([rng.uniform(-5e-3, 5e-3, 3), rng.uniform(-0.15, 0.15, 3)])
        assert np.allclose(pose_from_platform_transform(platform_transform(q, pivot), pivot), q, atol=1e-12)
