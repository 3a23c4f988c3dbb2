"""Tests for core.servo.features.gradient: ViSP's derivative filter (eq. 9)."""

from __future__ import annotations

import numpy as np
import pytest

from core.servo.features import (
    crop,
    feature_gradient,
    image_gradient,
)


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
