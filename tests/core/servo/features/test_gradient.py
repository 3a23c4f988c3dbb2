"""Tests for core.servo.features.gradient: ViSP's derivative filter (eq. 9)."""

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
    crop,
    feature_gradient,
    image_gradient,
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


@pytest.mark.parametrize("a, b", [(0.7, -1.3), (-2.0, 0.25), (3.0, 0.0), (0.0, 5.0)])
def test_gradient_of_a_ramp_is_its_slope(a, b):
    """Unit gain on a linear ramp; gu along j (columns), gv along i (rows), positive uphill."""
    ii, jj = np.mgrid[0:64, 0:80].astype(np.float32)
    img = (100.0 + a * jj + b * ii).astype(np.float32)
    gu, gv = image_gradient(img)
    inner = (slice(3, -3), slice(3, -3))  # the 7-tap filter reaches 3 px; the edge is mirrored
    np.testing.assert_allclose(gu[inner], a, atol=2e-4)
    np.testing.assert_allclose(gv[inner], b, atol=2e-4)


def test_gradient_matches_visp_formula_on_random_uint8():
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, size=(40, 50), dtype=np.uint8)
    gu, gv = image_gradient(img)
    assert gu.dtype == np.float32 and gv.dtype == np.float32 and gu.shape == img.shape
    I = img.astype(np.float64)
    for i, j in [(3, 3), (10, 17), (20, 25), (36, 46), (25, 8)]:
        hu = (2047 * (I[i, j + 1] - I[i, j - 1]) + 913 * (I[i, j + 2] - I[i, j - 2])
              + 112 * (I[i, j + 3] - I[i, j - 3])) / 8418
        hv = (2047 * (I[i + 1, j] - I[i - 1, j]) + 913 * (I[i + 2, j] - I[i - 2, j])
              + 112 * (I[i + 3, j] - I[i - 3, j])) / 8418
        assert gu[i, j] == pytest.approx(hu, abs=1e-4)
        assert gv[i, j] == pytest.approx(hv, abs=1e-4)


@pytest.mark.parametrize("border", [0, 2, 3, 10, 31])
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_feature_gradient_is_the_cropped_full_frame_gradient(border, dtype):
    img = np.random.default_rng(5).integers(0, 256, size=(70, 90)).astype(dtype)
    gu, gv = image_gradient(img)
    fu, fv = feature_gradient(img, border)
    assert fu.shape == fv.shape == crop(img, border).shape
    # Equal up to float rounding: OpenCV's SIMD blocking depends on the image width.
    np.testing.assert_allclose(fu, crop(gu, border), rtol=0, atol=1e-6 * np.abs(gu).max())
    np.testing.assert_allclose(fv, crop(gv, border), rtol=0, atol=1e-6 * np.abs(gv).max())
