"""Tests for core.servo.features.luminance_reference: the desired luminance feature as the loop holds it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.blur import gaussian_blur
from core.geometry import rotation_from_rotvec
from core.servo.config import TrialConfig
from core.servo.features import (
    DefocusModel,
    DefocusPlane,
    GradientEnergyFeature,
    Intrinsics,
    PhotometricFeature,
    crop,
    defocus_interaction,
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


def test_error_is_current_minus_desired_over_cropped_pixels(pair):
    desired, current = pair
    f = PhotometricFeature(desired, K_MICRO)
    e = f.error(current)
    expected = (current.astype(np.float32)[10:-10, 10:-10] - desired[10:-10, 10:-10]).ravel()
    np.testing.assert_array_equal(e, expected)
    assert f.size == e.size == (H - 20) * (W - 20)
    assert np.all(f.error(desired) == 0)


@pytest.mark.parametrize("mode", ["desired", "current", "mean"])
def test_normal_equations_equal_naive_products(pair, mode):
    desired, current = pair
    f = PhotometricFeature(desired, K_MICRO, mode=mode)
    e = f.error(current)
    LtL, Lte = f.normal_equations(current, e)
    L_des = luminance_interaction(*image_gradient(desired), K_MICRO, 10).astype(np.float64)
    L_cur = luminance_interaction(*image_gradient(current.astype(np.float32)), K_MICRO, 10).astype(np.float64)
    L = {"desired": L_des, "current": L_cur, "mean": 0.5 * (L_des + L_cur)}[mode]
    np.testing.assert_allclose(f.interaction_matrix(current), L, rtol=1e-6, atol=1e-6 * np.abs(L).max())
    np.testing.assert_allclose(LtL, L.T @ L, rtol=1e-5, atol=1e-9 * np.abs(L.T @ L).max())
    np.testing.assert_allclose(Lte, L.T @ e.astype(np.float64), rtol=1e-4, atol=1e-6 * np.abs(L.T @ e).max())
    assert LtL.dtype == np.float64 and Lte.dtype == np.float64 and LtL.shape == (6, 6) and Lte.shape == (6,)


@pytest.mark.parametrize("mode", ["desired", "current", "mean"])
def test_defocus_plane_adds_its_term_to_the_normal_equations(pair, mode):
    """With a defocus plane L = L_I + D (D from the Laplacian source's frames, not I*'s), in
    every mode; blurring the reference drops D, and None removes it."""
    desired, current = pair
    source = gaussian_blur(desired, 1.0)  # a Laplacian unlike I*'s: shows which image D comes from
    f = PhotometricFeature(desired, K_MICRO, mode=mode)
    f.set_defocus_plane(TILTED_PLANE, source)
    e = f.error(current)
    LtL, Lte = f.normal_equations(current, e)
    D = defocus_interaction(source, TILTED_PLANE, K_MICRO, 10).astype(np.float64)
    assert np.abs(D).max() > 0
    L_des = luminance_interaction(*image_gradient(desired), K_MICRO, 10).astype(np.float64) + D
    L_cur = luminance_interaction(*image_gradient(current.astype(np.float32)), K_MICRO, 10).astype(np.float64) + D
    L = {"desired": L_des, "current": L_cur, "mean": 0.5 * (L_des + L_cur)}[mode]
    np.testing.assert_allclose(f.interaction_matrix(current), L, rtol=1e-5, atol=1e-5 * np.abs(L).max())
    np.testing.assert_allclose(LtL, L.T @ L, rtol=1e-4, atol=1e-8 * np.abs(L.T @ L).max())
    np.testing.assert_allclose(Lte, L.T @ e.astype(np.float64), rtol=1e-4, atol=1e-5 * np.abs(L.T @ e).max())
    plain = PhotometricFeature(desired, K_MICRO, mode=mode)
    f.set_blur(2.0)
    plain.set_blur(2.0)
    np.testing.assert_array_equal(f.normal_equations(current, f.error(current))[0],
                                  plain.normal_equations(current, plain.error(current))[0])
    f.set_blur(0.0)
    f.set_defocus_plane(None)
    plain.set_blur(0.0)
    np.testing.assert_array_equal(f.normal_equations(current, e)[0], plain.normal_equations(current, e)[0])


def test_z_response_Lte_is_L_transpose_of_the_cropped_response_against_I_star_only(pair):
    """In the desired mode with the reference at I* itself: L_I^T of the response's feature
    pixels; None with a blurred reference, in the other modes or without a response."""
    desired, current = pair
    response = (current.astype(np.float32) - desired) * np.float32(1e5)
    f = PhotometricFeature(desired, K_MICRO)
    assert f.z_response_Lte is None
    f.set_z_response(response)
    L = luminance_interaction(*image_gradient(desired), K_MICRO, 10).astype(np.float64)
    expected = L.T @ crop(response, 10).ravel().astype(np.float64)
    np.testing.assert_allclose(f.z_response_Lte, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    f.set_blur(3.0)
    assert f.z_response_Lte is None
    f.set_blur(0.0)
    np.testing.assert_allclose(f.z_response_Lte, expected, rtol=1e-4, atol=1e-6 * np.abs(expected).max())
    current_mode = PhotometricFeature(desired, K_MICRO, mode="current")
    current_mode.set_z_response(response)
    assert current_mode.z_response_Lte is None


def test_saturated_pixels_carry_no_error(pair):
    desired, current = pair
    f = PhotometricFeature(desired, K_MICRO)
    img = np.array(current, np.uint8)
    img[50:60, 70:90] = 255
    e = f.error(img)
    sat = crop(img, 10).ravel() == 255
    assert sat.sum() >= 200
    assert np.all(e[sat] == 0)
    np.testing.assert_array_equal(e[~sat], (crop(img, 10).astype(np.float32) - crop(desired, 10)).ravel()[~sat])


def test_light_compensation_cancels_a_gain_change(pair):
    desired, _ = pair
    brighter = 1.3 * desired
    on = PhotometricFeature(desired, K_MICRO, light_compensation=True)
    off = PhotometricFeature(desired, K_MICRO, light_compensation=False)
    assert np.max(np.abs(on.error(brighter))) < 1e-3
    np.testing.assert_allclose(off.error(brighter), 0.3 * crop(desired, 10).ravel(), rtol=1e-5, atol=1e-4)


def test_mode_validation():
    img = np.zeros((100, 100), np.float32)
    with pytest.raises(ValueError):
        PhotometricFeature(img, K_MICRO, mode="median")
    for mode in ("current", "mean"):
        with pytest.raises(ValueError):
            PhotometricFeature(img, K_MICRO, mode=mode).interaction_matrix(None)


def test_set_blur_blurs_the_reference_and_widens_the_border(pair):
    desired, _ = pair
    f = PhotometricFeature(desired, K_MICRO)
    assert f.border == 10 and f.blur_px == 0.0
    f.set_blur(8.0)
    assert f.border == 16 and f.blur_px == 8.0
    assert f.size == (H - 32) * (W - 32) == f.L_desired.shape[0]
    np.testing.assert_array_equal(f.desired, gaussian_blur(desired, 8.0))
    e = f.error(desired)  # the sharp desired image no longer matches the blurred reference
    assert e.size == f.size and np.abs(e).max() > 1.0
    f.set_blur(8.5)  # within 10 %: no rebuild
    assert f.blur_px == 8.0
    f.set_blur(0.2)  # below 0.3 px counts as sharp
    assert f.blur_px == 0.0 and f.border == 10
    np.testing.assert_array_equal(f.error(desired), 0)


# ----------------------------------------------------------------------------------------
# FocusPeak
# ----------------------------------------------------------------------------------------
