"""Tests for core.servo.features.luminance: L_I (eqs. 8-12), its moments and LuminanceFeature."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.geometry import rotation_from_rotvec
from core.servo.config import TrialConfig
from core.servo.features import (
    DefocusModel,
    DefocusPlane,
    GradientEnergyFeature,
    Intrinsics,
    LuminanceMoments,
    crop,
    feature_gradient,
    image_gradient,
    luminance_interaction,
)
from core.servo.zdrive.peak import FocusPeak
from core.trial import build_microscope

H, W = 240, 320


M_PX_PER_M = 40e3  # Optics.defocus_px_per_m


K_MICRO = Intrinsics(px=20000.0, py=20000.0, u0=W / 2, v0=H / 2, depth_m=0.1)


K_WIDE = Intrinsics(px=260.0, py=240.0, u0=150.0, v0=130.0, depth_m=0.5)  # the x y terms matter


def _smooth_random(seed: int = 1, blur: float = 2.0) -> np.ndarray:
    """A seeded Gaussian-blurred white-noise image: structure at the scale defocus acts on."""
    r = np.random.default_rng(seed).standard_normal((H, W)).astype(np.float32)
    return (128.0 + 40.0 * cv2.GaussianBlur(r, (0, 0), blur, borderType=cv2.BORDER_REFLECT)).astype(np.float32)


@pytest.fixture(scope="module")
def smooth_random() -> np.ndarray:
    return _smooth_random()


@pytest.fixture(scope="module")
def microscope():
    """Noise-free 320x240 microscope over the default procedural die."""
    return build_microscope(TrialConfig.build(noise=0.0, width_px=W, height_px=H))


# ----------------------------------------------------------------------------------------
# image_gradient
# ----------------------------------------------------------------------------------------


def _scene(u: np.ndarray, v: np.ndarray, sigma: float = 0.0) -> np.ndarray:
    """Smooth analytic image (pixel coordinates u = column, v = row), blurred analytically by a
    Gaussian of std ``sigma`` px: periods >= 300 px so that the 7-tap filter's gain error (about
    0.5 w^2) stays near 1e-4."""
    out = np.full(np.broadcast(u, v).shape, 128.0)
    for amp, a, b, phase in ((40.0, 1 / 347.0, 1 / 419.0, 0.3), (30.0, 1 / 389.0, -1 / 307.0, 0.5 * np.pi)):
        w2 = (2 * np.pi) ** 2 * (a * a + b * b)
        out += amp * np.exp(-0.5 * sigma**2 * w2) * np.sin(2 * np.pi * (a * u + b * v) + phase)
    s2 = 55.0**2 + sigma**2
    return out + 50.0 * 55.0**2 / s2 * np.exp(-((u - 140.0) ** 2 + (v - 100.0) ** 2) / (2 * s2))


def _Lx(x, y, Z):
    """Eq. 8 with ViSP's vz column: rows (x_dot, y_dot) per camera velocity component."""
    one = np.ones_like(x)
    zero = np.zeros_like(x)
    return (np.stack([-one / Z, zero, x / Z, x * y, -(1 + x * x), y]),
            np.stack([zero, -one / Z, y / Z, 1 + y * y, -x * y, -x]))


TILTED_PLANE = DefocusPlane(normal_c=tuple(rotation_from_rotvec(np.array([0.01, -0.02, 0.0])) @ [0.0, 0.0, -1.0]),
                            offset_m=-0.1, focus_depth_m=0.1 - 20e-6, m_px_per_m=M_PX_PER_M)


@pytest.fixture(scope="module")
def model(smooth_random) -> DefocusModel:
    return DefocusModel(smooth_random)


@pytest.fixture(scope="module")
def gradient_feature(microscope) -> GradientEnergyFeature:
    return GradientEnergyFeature(microscope.render(np.zeros(6)).astype(np.float32), M_PX_PER_M)


@pytest.fixture(scope="module")
def pair(microscope):
    desired = microscope.render(np.zeros(6)).astype(np.float32)
    current = microscope.render(np.array([3e-6, -2e-6, 10e-6, 0, 0, 0.002]))
    return desired, current


@pytest.fixture(scope="module")
def smooth_model(smooth_random) -> DefocusModel:
    return DefocusModel(smooth_random)


def _dithered_samples(peak: FocusPeak, z0: float, n: int, noise: float, seed: int = 0, scale_slope: float = 0.0):
    """Samples as the servo takes them: alternating dither about a setpoint drifting onto z0,
    focus at z0, G scaled by 1 + ``scale_slope`` (z - z0) as the image scale does."""
    rng = np.random.default_rng(seed)
    G0 = 50.0
    for i in range(n):
        z = z0 + 0.5 * peak.dither_m * np.exp(-i / 5) + peak.dither_m * (1 if i % 2 else -1)
        G = G0 * peak.model.G(peak.m * abs(z - z0)) / peak.model.G0 * (1 + scale_slope * (z - z0))
        peak.add(z, G + noise * rng.standard_normal(), sigma_px=peak.m * abs(z - z0))


@pytest.fixture(scope="module")
def wide_scene() -> np.ndarray:
    """A smooth random scene twice the frame's size, to cut shifted frames from."""
    r = np.random.default_rng(7).standard_normal((2 * H, 2 * W)).astype(np.float32)
    return 128.0 + 400.0 * cv2.GaussianBlur(r, (0, 0), 6.0, borderType=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("k", [
    Intrinsics(px=20000.0, py=20000.0, u0=W / 2, v0=H / 2, depth_m=0.1),  # the microscope's
    Intrinsics(px=260.0, py=240.0, u0=150.0, v0=130.0, depth_m=0.5),  # wide angle: x y terms matter
], ids=["microscope", "wide-angle"])
def test_luminance_interaction_matches_brightness_constancy(k):
    """dI/dt of the analytically warped image I(x - x_dot dt) equals L_I v, column by column."""
    border = 10
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    img = _scene(uu, vv).astype(np.float32)
    L = luminance_interaction(*image_gradient(img), k, border)
    assert L.shape == ((H - 2 * border) * (W - 2 * border), 6) and L.dtype == np.float32
    u, v = crop(uu, border), crop(vv, border)
    x, y = (u - k.u0) / k.px, (v - k.v0) / k.py
    Lx, Ly = _Lx(x, y, k.depth_m)
    errors = []
    for c in range(6):
        # scale each velocity so the largest pixel displacement rate is ~1 px per unit time
        speed = np.max(np.hypot(k.px * Lx[c], k.py * Ly[c]))
        h = 1e-3 / speed
        du, dv = k.px * Lx[c] * h, k.py * Ly[c] * h
        fd = (_scene(u - du, v - dv) - _scene(u + du, v + dv)) / (2 * h)  # (I(+h) - I(-h)) / 2h
        rel = np.linalg.norm(L[:, c] - fd.ravel()) / np.linalg.norm(fd)
        errors.append(rel)
    assert max(errors) <= 1e-3, errors


# ----------------------------------------------------------------------------------------
# The defocus term of L_I for a planar, defocused reference (eqs. 13-15)
# ----------------------------------------------------------------------------------------


def test_luminance_interaction_row_order_is_row_major():
    """Row r of L_I belongs to feature pixel (i, j) = divmod(r, width) + border (ViSP's order)."""
    k = Intrinsics(300.0, 300.0, 40.0, 30.0, 1.0)
    rng = np.random.default_rng(3)
    gu = rng.standard_normal((60, 80)).astype(np.float32)
    gv = rng.standard_normal((60, 80)).astype(np.float32)
    L = luminance_interaction(gu, gv, k, border=5)
    for i, j in [(5, 5), (5, 74), (54, 5), (30, 41)]:
        r = (i - 5) * 70 + (j - 5)
        x, y = (j - k.u0) / k.px, (i - k.v0) / k.py
        Ix, Iy = gu[i, j] * k.px, gv[i, j] * k.py
        Lx, Ly = _Lx(np.array(x), np.array(y), k.depth_m)
        np.testing.assert_allclose(L[r], -(Ix * Lx + Iy * Ly), rtol=1e-5, atol=1e-3)


# ----------------------------------------------------------------------------------------
# DefocusModel (eqs. 13-26)
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [K_MICRO, Intrinsics(px=260.0, py=240.0, u0=150.0, v0=130.0, depth_m=0.5)],
                         ids=["microscope", "wide-angle"])
@pytest.mark.parametrize("border", [10, 23])
def test_luminance_moments_equal_products_of_the_explicit_interaction_matrix(smooth_random, k, border):
    L = luminance_interaction(*image_gradient(smooth_random), k, border).astype(np.float64)
    e = np.random.default_rng(3).standard_normal(L.shape[0]).astype(np.float32)
    m = LuminanceMoments(*feature_gradient(smooth_random, border), k, border)
    LtL = L.T @ L
    np.testing.assert_allclose(m.LtL, LtL, rtol=1e-5, atol=1e-9 * np.abs(LtL).max())
    # |L_c . e| <= |L_c| |e|: the scale against which rounding in L^T e is judged.
    scale = np.sqrt(np.diag(LtL)) * np.linalg.norm(e)
    np.testing.assert_allclose(m.Lte(e), L.T @ e.astype(np.float64), rtol=0, atol=1e-6 * scale.max())
    np.testing.assert_array_less(np.abs(m.Lte(e) - L.T @ e.astype(np.float64)), 1e-6 * scale)


def test_the_feature_built_from_an_image_gives_its_error_and_interaction():
    """ViSP's split: LuminanceFeature.build_from(image) is immutable, error(desired) is I - I*
    over the feature pixels (eq. 6) and interaction() is L_I of its own image (eq. 12), equal
    to luminance_interaction of the image's gradient; features of other sizes do not compare."""
    from dataclasses import FrozenInstanceError

    from core.servo.features import LuminanceFeature, feature_gradient

    rng = np.random.default_rng(5)
    desired = _smooth_random(1)
    current = desired + rng.normal(0, 2.0, desired.shape).astype(np.float32)
    s, s_star = LuminanceFeature.build_from(current, K_WIDE), LuminanceFeature.build_from(desired, K_WIDE)
    np.testing.assert_array_equal(s.error(s_star), (current[10:-10, 10:-10] - desired[10:-10, 10:-10]).ravel())
    L = luminance_interaction(*feature_gradient(current, 10), K_WIDE, 10, cropped=True)
    np.testing.assert_array_equal(s.interaction(), L)
    assert s.dimension == L.shape[0] and L.shape[1] == 6
    with pytest.raises(ValueError, match="cannot be compared"):
        s.error(LuminanceFeature.build_from(desired[:-2], K_WIDE))
    with pytest.raises(FrozenInstanceError):
        s.border = 3  # type: ignore[misc]


def test_the_interaction_predicts_the_change_of_the_image_under_a_shift():
    """Finite differences: the error of an image shifted by d pixels in u is L_I's vx column
    times the shift in metres at depth Z (brightness constancy, eqs. 10-11), to first order."""
    from core.servo.features import LuminanceFeature

    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_px = 0.05
    desired = _scene(u, v, 2.0)
    moved = _scene(u - d_px, v, 2.0)  # the scene moved +d_px in u: the camera moved -d_px
    s_star = LuminanceFeature.build_from(desired, K_MICRO)
    e = LuminanceFeature.build_from(moved, K_MICRO).error(s_star)
    vx = -d_px * K_MICRO.depth_m / K_MICRO.px  # camera velocity x (m) that moves the scene +d_px
    predicted = s_star.interaction()[:, 0] * vx
    assert np.corrcoef(e, predicted)[0, 1] > 0.99
    assert float(e @ predicted / (predicted @ predicted)) == pytest.approx(1.0, rel=0.05)
