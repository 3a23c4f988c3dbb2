"""Tests for core.servo.features.luminance_reference: the desired luminance feature as the loop holds it."""

from __future__ import annotations

import numpy as np
import pytest

from core.blur import gaussian_blur
from core.servo.features import (
    PhotometricFeature,
    crop,
    defocus_interaction,
    image_gradient,
    luminance_interaction,
)
from tests.core.servo.scenes import K_MICRO, TILTED_PLANE, H, W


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
