"""Tests for core.servo.features.defocus_terms: the defocus term of L_I."""

from __future__ import annotations

import numpy as np
import pytest

from core.geometry import rotation_from_rotvec
from core.servo.features import (
    DefocusPlane,
    crop,
    defocus_interaction,
    plane_depth_rates,
)
from tests.core.servo.scenes import K_MICRO, K_WIDE, M_PX_PER_M, TILTED_PLANE, H, W, _scene


@pytest.mark.parametrize("k", [K_MICRO, K_WIDE], ids=["microscope", "wide-angle"])
def test_plane_depth_rates_match_finite_differences(k):
    """dZ/dt at a fixed pixel equals the central difference of the plane's depth there after the
    camera moves by +-h along each twist component (the scene still)."""
    border = 10
    offset, rates = plane_depth_rates(TILTED_PLANE, k, border, (H, W))
    x = (np.arange(border, W - border) - k.u0) / k.px
    y = (np.arange(border, H - border) - k.v0) / k.py
    X, Y = (a.ravel() for a in np.meshgrid(x, y))
    rays = np.stack([X, Y, np.ones_like(X)])
    n, c = np.asarray(TILTED_PLANE.normal_c), TILTED_PLANE.offset_m

    def depth_after(twist):  # camera displaced by (R, t): points in the new frame are R^T (P - t)
        R, t = rotation_from_rotvec(twist[3:]), twist[:3]
        return (c - n @ t) / ((R.T @ n) @ rays)

    np.testing.assert_allclose(offset, c / (n @ rays) - TILTED_PLANE.focus_depth_m, rtol=1e-12)
    for col in range(6):
        h = 1e-7 if col < 3 else 1e-7 / k.depth_m
        step = np.zeros(6)
        step[col] = h
        fd = (depth_after(step) - depth_after(-step)) / (2 * h)
        assert np.linalg.norm(rates[:, col] - fd) <= 1e-6 * np.linalg.norm(fd) + 1e-12, col


def test_defocus_interaction_matches_finite_differences_of_the_blur():
    """For a level plane 60 µm beyond focus (blur 2.4 px plus the optics' 0.6 px), each column
    equals dI/dZ (central difference of the analytically blurred :func:`_scene` over the depth)
    times that pixel's dZ/dt: the chain of eq. 15 and the heat equation dI/d(sigma^2/2) = Laplacian."""
    border, sigma_optics, depth = 10, 0.6, 0.1 + 60e-6
    plane = DefocusPlane((0.0, 0.0, -1.0), -depth, 0.1, M_PX_PER_M)

    def image(z: float) -> np.ndarray:
        return _scene(uu, vv, float(np.hypot(sigma_optics, M_PX_PER_M * (z - 0.1))))

    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    D = defocus_interaction(image(depth).astype(np.float32), plane, K_MICRO, border)
    assert D.shape == ((H - 2 * border) * (W - 2 * border), 6) and D.dtype == np.float32
    h = 1e-7
    dI_dZ = crop((image(depth + h) - image(depth - h)) / (2 * h), border).ravel()
    _, rates = plane_depth_rates(plane, K_MICRO, border, (H, W))
    for col in (2, 3, 4):  # vz, wx, wy: a level plane's depth ignores vx, vy and wz
        fd = dI_dZ * rates[:, col]
        assert np.linalg.norm(D[:, col] - fd) <= 1e-3 * np.linalg.norm(fd), col
    np.testing.assert_allclose(D[:, [0, 1, 5]], 0.0, atol=1e-9 * np.abs(D).max())


def test_defocus_term_is_zero_for_a_reference_in_focus(smooth_random):
    """A level plane in focus: defocus changes I only at second order, so L_I is eq. 12's alone."""
    plane = DefocusPlane((0.0, 0.0, -1.0), -0.1, 0.1, M_PX_PER_M)
    assert np.abs(defocus_interaction(smooth_random, plane, K_MICRO, 10)).max() == 0.0
