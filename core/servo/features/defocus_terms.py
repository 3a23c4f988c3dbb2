"""The defocus term of L_I (beyond the paper): near a tilted target each pixel's blur changes
with z and the tilt (eqs. 13-15), which L_I of eq. 12 alone barely sees."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from core.servo.features.gradient import crop
from core.servo.features.luminance import Intrinsics


@dataclass(frozen=True)
class DefocusPlane:
    """A planar reference scene whose defocus the photometric feature models (eqs. 13-15):
    the plane n . P = c in the camera frame (unit normal n, offset c in m), the focal plane's
    depth (m) and m of eq. 15 (px of blur per m of defocus)."""

    normal_c: tuple[float, float, float]
    offset_m: float
    focus_depth_m: float
    m_px_per_m: float


def plane_depth_rates(
    plane: DefocusPlane, k: Intrinsics, border: int, shape: tuple[int, int]
) -> tuple[NDArray, NDArray]:
    """(Z - Z_focus, dZ/dt per twist) at each feature pixel of ``shape`` (full frame).

    Z = c / (n . x~) is the depth of the plane point seen at x~ = (x, y, 1). Under the camera
    twist (v, w) of eq. 8's convention (the camera moves, the scene is still) the plane moves
    by n' = -w x n, c' = -n . v, so at a fixed pixel Z' = -Z n.v / c + (Z^2 / c) (n x x~) . w.
    Returns the offsets (N, m) and the rates (N x 6, m per unit twist), rows as L_I's.
    """
    h, w = shape[0] - 2 * border, shape[1] - 2 * border
    x = (np.arange(border, border + w) - k.u0) / k.px
    y = (np.arange(border, border + h) - k.v0) / k.py
    X, Y = np.meshgrid(x, y)
    n, c = np.asarray(plane.normal_c, float), float(plane.offset_m)
    Z = c / (n[0] * X + n[1] * Y + n[2])
    rates = np.empty((h, w, 6))
    rates[..., :3] = (-Z / c)[..., None] * n
    Z2c = Z * Z / c
    rates[..., 3] = Z2c * (n[1] - n[2] * Y)
    rates[..., 4] = Z2c * (n[2] * X - n[0])
    rates[..., 5] = Z2c * (n[0] * Y - n[1] * X)
    return (Z - plane.focus_depth_m).ravel(), rates.reshape(-1, 6)


def defocus_laplacian(reference: NDArray, m_px_per_m: float, border: int) -> NDArray[np.float64]:
    """m^2 Laplacian(I) per feature pixel (grey per m^2 of defocus variance): by the heat equation
    dI / d(sigma^2 / 2) = Laplacian(I) of a Gaussian blur and eq. 15's sigma = m |Z - Z_f|,
    dI/dZ = m^2 (Z - Z_f) Laplacian(I) (the optics' own blur adds to sigma^2 in quadrature).

    The Laplacian is the 5-point stencil, in float64: the 7-tap derivative filter applied twice
    passes 2 % of it at w = 2 rad/px, so on the die's pixel-scale texture the image would change
    faster with z than modelled, and the LM law would overshoot.
    """
    laplacian = cv2.Laplacian(np.asarray(reference, np.float64), cv2.CV_64F, ksize=1, borderType=cv2.BORDER_REFLECT)
    return m_px_per_m**2 * crop(laplacian, border).ravel()


def defocus_interaction(reference: NDArray, plane: DefocusPlane, k: Intrinsics, border: int) -> NDArray[np.float32]:
    """The intensity change the defocus of a planar scene adds to L_I (N x 6, our addition):
    m^2 (Z - Z_f) Laplacian(I) dZ/dt per pixel (:func:`defocus_laplacian`, :func:`plane_depth_rates`).
    Zero where the reference is in focus (a level target): there defocus changes I only at
    second order and G (eq. 16) measures it instead."""
    offset, rates = plane_depth_rates(plane, k, border, reference.shape)
    a = defocus_laplacian(reference, plane.m_px_per_m, border) * offset
    return (a[:, None] * rates).astype(np.float32)
