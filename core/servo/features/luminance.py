"""The luminance feature s = I (eqs. 6-12): its interaction matrix L_I = -grad(I) L_x and the
normal equations the LM law needs of it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from core.servo.features.gradient import crop, feature_gradient

InteractionMode = Literal["desired", "current", "mean"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (ViSP's px, py, u0, v0) and the constant depth Z (m) of eq. 8."""

    px: float
    py: float
    u0: float
    v0: float
    depth_m: float


def luminance_interaction(
    gu: NDArray, gv: NDArray, k: Intrinsics, border: int = 10, cropped: bool = False
) -> NDArray[np.float32]:
    """L_I = -grad(I) L_x (eqs. 8-12) for every feature pixel, columns (vx, vy, vz, wx, wy, wz).

    Row order is ViSP's (i outer, j inner). The vz column is included for the intensity-only
    baseline; the hybrid law drops it. ``cropped``: ``gu``, ``gv`` are the feature pixels'
    gradients already (as :func:`feature_gradient` gives them), not full-frame ones.
    """
    if not cropped:
        gu, gv = crop(gu, border), crop(gv, border)
    h, w = gu.shape
    x = ((np.arange(border, border + w, dtype=np.float64) - k.u0) / k.px).astype(np.float32)[None, :]
    y = ((np.arange(border, border + h, dtype=np.float64) - k.v0) / k.py).astype(np.float32)[:, None]
    Ix = gu * np.float32(k.px)
    Iy = gv * np.float32(k.py)
    inv_z = np.float32(1.0 / k.depth_m)
    L = np.empty((6, h, w), np.float32)
    L[0] = Ix * inv_z
    L[1] = Iy * inv_z
    L[2] = -(x * Ix + y * Iy) * inv_z
    L[3] = -x * y * Ix - (1 + y * y) * Iy
    L[4] = (1 + x * x) * Ix + x * y * Iy
    L[5] = x * Iy - y * Ix
    return L.reshape(6, h * w).T


def gram(L: NDArray[np.float32], block_rows: int = 4096) -> NDArray[np.float64]:
    """L^T L in float64, accumulated over row blocks small enough to stay in cache."""
    out = np.zeros((L.shape[1], L.shape[1]))
    for start in range(0, L.shape[0], block_rows):
        b = L[start : start + block_rows].astype(np.float64)
        out += b.T @ b
    return out


def _eq12_polynomials(k: Intrinsics) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eq. 12 as polynomials: column c of L_I is gu P[c](x, y) + gv Q[c](x, y).

    P[c, q, p] is the coefficient of y^q x^p; the intrinsics' px, py, 1/Z are folded in.
    """
    P, Q = np.zeros((6, 3, 3)), np.zeros((6, 3, 3))
    inv_z = 1.0 / k.depth_m
    P[0, 0, 0] = Q[1, 0, 0] = inv_z
    P[2, 0, 1], Q[2, 1, 0] = -inv_z, -inv_z
    P[3, 1, 1], Q[3, 0, 0], Q[3, 2, 0] = -1.0, -1.0, -1.0
    P[4, 0, 0], P[4, 0, 2], Q[4, 1, 1] = 1.0, 1.0, 1.0
    P[5, 1, 0], Q[5, 0, 1] = -1.0, 1.0
    return P * k.px, Q * k.py


def _monomials(k: Intrinsics, border: int, shape: tuple[int, int], degree: int) -> tuple[NDArray, NDArray]:
    """(y^q per feature row, x^p per feature column) for q, p <= ``degree``, in float64."""
    h, w = shape
    y = (np.arange(border, border + h) - k.v0) / k.py
    x = (np.arange(border, border + w) - k.u0) / k.px
    return np.vander(y, degree + 1, increasing=True), np.vander(x, degree + 1, increasing=True)


def _moments(f: NDArray[np.float32], Y: NDArray, X: NDArray) -> NDArray[np.float64]:
    """M[q, p] = sum over pixels of y^q x^p f (x per column, y per row)."""
    return Y.T @ (f @ X.astype(f.dtype, copy=False))


def _gradient_product_moments(
    gu: NDArray[np.float32], gv: NDArray[np.float32], Y: NDArray, X: NDArray, block_rows: int = 32
) -> NDArray[np.float64]:
    """The moments of gu^2, gu gv and gv^2 (3 x q x p), in float64.

    A few rows at a time, in buffers reused across blocks: they stay in cache, and large
    temporaries would be page-faulted in afresh on every rebuild.
    """
    h, w = gu.shape
    M = np.zeros((3, Y.shape[1], X.shape[1]))
    uv, f = np.empty((2, block_rows, w)), np.empty((3, block_rows, w))
    for r in range(0, h, block_rows):
        n = min(block_rows, h - r)
        u, v, fn = uv[0, :n], uv[1, :n], f[:, :n]
        u[...], v[...] = gu[r : r + n], gv[r : r + n]
        np.multiply(u, u, out=fn[0])
        np.multiply(u, v, out=fn[1])
        np.multiply(v, v, out=fn[2])
        M += np.matmul(Y[r : r + n].T, np.matmul(fn, X))
    return M


class LuminanceMoments:
    """L^T L and L^T e of eq. 12's L_I from the gradient alone, without forming the N x 6 L_I.

    Every column of L_I is gu P(x, y) + gv Q(x, y) with x constant along image columns and
    y along rows, so both products reduce to moments sum(y^q x^p f) of a few images f, one
    matrix product each. ``gu``, ``gv``: the feature pixels' gradient (grey levels per pixel).
    """

    def __init__(self, gu: NDArray[np.float32], gv: NDArray[np.float32], k: Intrinsics, border: int):
        self.gu, self.gv = np.ascontiguousarray(gu), np.ascontiguousarray(gv)
        P, Q = _eq12_polynomials(k)
        self._P, self._Q = P.reshape(6, 9), Q.reshape(6, 9)
        self._Y, self._X = _monomials(k, border, self.gu.shape, 2)
        M = _gradient_product_moments(self.gu, self.gv, *_monomials(k, border, self.gu.shape, 4))
        # Products of two degree-2 polynomials: (q, p) x (q', p') -> moment (q + q', p + p').
        q, p = np.divmod(np.arange(9), 3)
        uu, uv, vv = M[:, q[:, None] + q[None, :], p[:, None] + p[None, :]]
        P, Q = self._P, self._Q
        cross = P @ uv @ Q.T
        self.LtL = P @ uu @ P.T + cross + cross.T + Q @ vv @ Q.T
        """L^T L (6 x 6, float64)."""

    def Lte(self, e: NDArray[np.float32]) -> NDArray[np.float64]:
        """L^T e for an error ``e`` over the feature pixels (row-major)."""
        e = e.reshape(self.gu.shape)
        Mu = _moments(cv2.multiply(e, self.gu), self._Y, self._X)
        Mv = _moments(cv2.multiply(e, self.gv), self._Y, self._X)
        return self._P @ Mu.ravel() + self._Q @ Mv.ravel()


@dataclass(frozen=True, eq=False)
class LuminanceFeature:
    """s = I over the feature pixels (eq. 6), as ViSP's ``vpFeatureLuminance``: built from one
    image, it knows its error against a desired feature and its interaction matrix (eq. 12).
    Immutable: a new image is a new feature."""

    intensities: NDArray[np.float32]
    """Grey levels of the feature pixels, row-major (i outer, j inner)."""
    gu: NDArray[np.float32]
    gv: NDArray[np.float32]
    """The image gradient at the feature pixels (grey per px), ViSP's filter."""
    intrinsics: Intrinsics
    border: int

    @classmethod
    def build_from(cls, image: NDArray, intrinsics: Intrinsics, border: int = 10) -> LuminanceFeature:
        img = np.asarray(image, np.float32)
        gu, gv = feature_gradient(img, border)
        return cls(np.ascontiguousarray(crop(img, border)).ravel(), gu, gv, intrinsics, border)

    @property
    def dimension(self) -> int:
        return self.intensities.size

    def error(self, desired: LuminanceFeature) -> NDArray[np.float32]:
        """e_I = I - I* (eq. 6), grey levels."""
        if desired.intensities.shape != self.intensities.shape:
            raise ValueError(f"features of {self.dimension} and {desired.dimension} pixels cannot be compared")
        return self.intensities - desired.intensities

    def interaction(self) -> NDArray[np.float32]:
        """L_I (N x 6) from this image's gradient (eqs. 8-12)."""
        return luminance_interaction(self.gu, self.gv, self.intrinsics, self.border, cropped=True)
