"""Tests for core.servo.features.luminance: L_I (eqs. 8-12), its moments and LuminanceFeature."""

from __future__ import annotations

import numpy as np
import pytest

from core.servo.features import (
    Intrinsics,
    LuminanceMoments,
    crop,
    feature_gradient,
    image_gradient,
    luminance_interaction,
)
from tests.core.servo.scenes import K_MICRO, K_WIDE, H, W, _Lx, _scene, _smooth_random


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
