"""Rigid-body geometry shared by the stage, the microscope and the control law.

Conventions (SI units throughout: metres, radians):

* A stage pose ``q = (x, y, z, rx, ry, rz)`` is the SmarPod-style pose of the top plate
  relative to its home pose, about a pivot point ``c`` (metres, base frame F):
  ``T_FP(q) = Trans(c + t) @ R(r) @ Trans(-c)`` with ``t = (x, y, z)`` and the fixed-axis
  rotation ``R(r) = Rz(rz) @ Ry(ry) @ Rx(rx)``.
* A twist is ``(v, w)``: the linear velocity of a reference point and the angular velocity,
  both in the coordinates of one frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def rot_x(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_angles(r: Array) -> Array:
    """Fixed-axis XYZ rotation ``Rz(rz) Ry(ry) Rx(rx)`` (radians), multiplied out."""
    cx, sx, cy, sy = math.cos(r[0]), math.sin(r[0]), math.cos(r[1]), math.sin(r[1])
    cz, sz = math.cos(r[2]), math.sin(r[2])
    return np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ]
    )


def angles_from_rotation(R: Array) -> Array:
    """Inverse of :func:`rotation_from_angles` for |ry| < 90 degrees (radians)."""
    ry = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    rx = np.arctan2(R[2, 1], R[2, 2])
    rz = np.arctan2(R[1, 0], R[0, 0])
    return np.array([rx, ry, rz])


def angular_rate_matrix(r: Array) -> Array:
    """E(r) with ``w = E(r) @ dr/dt`` for ``R = Rz Ry Rx`` (w in the base frame)."""
    _, ry, rz = r
    cz, sz, cy, sy = math.cos(rz), math.sin(rz), math.cos(ry), math.sin(ry)
    return np.array([[cz * cy, -sz, 0.0], [sz * cy, cz, 0.0], [-sy, 0.0, 1.0]])


def skew(w: Array) -> Array:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotvec_from_rotation(R: Array) -> Array:
    """Theta-u rotation vector (radians) of a rotation matrix."""
    cos_t = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_t)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return axis / 2.0
    return axis * theta / (2.0 * np.sin(theta))


def rotation_from_rotvec(u: Array) -> Array:
    """Rodrigues' formula: rotation matrix of a theta-u vector (radians)."""
    theta = float(np.linalg.norm(u))
    K = skew(u)
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * (K @ K)


def homogeneous(R: Array, t: Array) -> Array:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: Array) -> Array:
    R, t = T[:3, :3], T[:3, 3]
    return homogeneous(R.T, -R.T @ t)


def twist_transform(R_ab: Array, p_ab: Array) -> Array:
    """6x6 velocity twist matrix ``aV_b`` (ViSP's vpVelocityTwistMatrix).

    Maps a twist expressed in frame b at b's origin to frame a at a's origin, where
    ``R_ab`` and ``p_ab`` are the rotation and origin of b seen from a.
    """
    V = np.zeros((6, 6))
    V[:3, :3] = R_ab
    V[:3, 3:] = skew(p_ab) @ R_ab
    V[3:, 3:] = R_ab
    return V


def platform_transform(q: Array, pivot: Array) -> Array:
    """T_FP(q): top-plate pose in the base frame for stage pose ``q`` about ``pivot`` (m, rad)."""
    R = rotation_from_angles(q[3:])
    c = np.asarray(pivot, dtype=float)
    return homogeneous(R, c + q[:3] - R @ c)


def pose_from_platform_transform(T_FP: Array, pivot: Array) -> Array:
    """Inverse of :func:`platform_transform`: the stage pose q (m, rad) of a top-plate pose.

    T_FP = Trans(c + t) R Trans(-c), so the angles come from R and t = p - c + R c.
    """
    R, p = T_FP[:3, :3], T_FP[:3, 3]
    c = np.asarray(pivot, dtype=float)
    return np.concatenate([p - c + R @ c, angles_from_rotation(R)])
