"""Tests for core.servo.features: the 7-tap gradient, L_I (eqs. 8-12), the defocus model (eqs. 13-26),
the gradient-energy feature (eqs. 16-21), the focus-side logic and the photometric feature."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.blur import gaussian_blur
from core.geometry import rotation_from_rotvec
from core.servo.config import TrialConfig
from core.servo.features import (
    DERIVATIVE_NOISE_GAIN,
    DefocusModel,
    DefocusPlane,
    GradientEnergyFeature,
    Intrinsics,
    LuminanceMoments,
    PhotometricFeature,
    coarse_match,
    crop,
    defocus_interaction,
    feature_gradient,
    gradient_energy,
    image_gradient,
    luminance_interaction,
    plane_depth_rates,
    spatial_dG_dsigma,
)
from core.servo.laws import Gains, HybridLaw
from core.servo.zdrive.peak import FocusPeak
from core.servo.zdrive.side import FocusSide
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


def test_gradient_energy_is_mean_squared_gradient_over_feature_pixels(smooth_random):
    gu, gv = image_gradient(smooth_random)
    g = crop(gu.astype(np.float64), 10) ** 2 + crop(gv.astype(np.float64), 10) ** 2
    assert gradient_energy(smooth_random) == pytest.approx(g.mean(), rel=1e-5)


# ----------------------------------------------------------------------------------------
# L_I (eqs. 8-12) against brightness constancy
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

TILTED_PLANE = DefocusPlane(normal_c=tuple(rotation_from_rotvec(np.array([0.01, -0.02, 0.0])) @ [0.0, 0.0, -1.0]),
                            offset_m=-0.1, focus_depth_m=0.1 - 20e-6, m_px_per_m=M_PX_PER_M)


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

@pytest.fixture(scope="module")
def model(smooth_random) -> DefocusModel:
    return DefocusModel(smooth_random)


@pytest.mark.parametrize("sigma", [0.3, 1.5, 3.0, 6.0, 20.0])
def test_dG_dsigma_matches_finite_differences(model, sigma):
    h = 1e-4 * sigma
    fd = (model.G(sigma + h) - model.G(sigma - h)) / (2 * h)
    assert model.dG_dsigma(sigma) == pytest.approx(fd, rel=1e-3)


@pytest.mark.parametrize("sigma", [1.5, 3.0, 6.0])
def test_model_matches_spatial_eqs_22_26(smooth_random, model, sigma):
    """The Fourier model against the literal image-domain eqs. 22-26.

    They differ only at the frame edge (mirror extension 7 px in vs BORDER_REFLECT at the
    edge, and a 3 px wider region): measured |rel| <= 0.94 % for G and <= 0.67 % for dG/dsigma
    on this image, so 2 % is an honest bound.
    """
    G_sp, dG_sp = spatial_dG_dsigma(smooth_random, sigma)
    assert model.G(sigma) == pytest.approx(G_sp, rel=2e-2)
    assert model.dG_dsigma(sigma) == pytest.approx(dG_sp, rel=2e-2)
    assert dG_sp < 0


def test_spatial_reference_derivative_matches_its_own_finite_differences(smooth_random):
    """Eqs. 24-26 (kernel derivative) against central differences of the blurred-image G."""
    sigma, h = 3.0, 1e-3
    fd = (spatial_dG_dsigma(smooth_random, sigma + h)[0] - spatial_dG_dsigma(smooth_random, sigma - h)[0]) / (2 * h)
    assert spatial_dG_dsigma(smooth_random, sigma)[1] == pytest.approx(fd, rel=1e-4)  # measured 1.3e-6


def test_model_G0_is_the_measured_energy(smooth_random, model):
    assert model.G(0.0) == model.G0
    assert model.G0 == pytest.approx(gradient_energy(smooth_random), rel=1e-2)  # measured 0.32 %


def test_G_decreases_with_sigma(model):
    sig = np.concatenate([[0.0], np.geomspace(0.05, 100.0, 60)])
    G = np.array([model.G(s) for s in sig])
    assert np.all(np.diff(G) < 0)
    assert all(model.dG_dsigma(s) < 0 for s in sig[1:])
    assert model.dG_dsigma(0.0) == 0.0  # G is even in sigma


@pytest.mark.parametrize("sigma", [0.2, 0.8, 2.0, 5.0, 13.0, 40.0])
def test_sigma_from_ratio_inverts_G(model, sigma):
    ratio = model.G(sigma) / model.G0
    assert model.sigma_from_ratio(ratio) == pytest.approx(sigma, rel=1e-3)  # measured <= 1.6e-4


def test_sigma_from_ratio_is_zero_at_or_above_focus(model):
    assert model.sigma_from_ratio(1.0) == 0.0
    assert model.sigma_from_ratio(1.2) == 0.0


def test_noise_variance_is_removed_from_the_spectrum(microscope):
    """A model built from a noisy image with the noise variance given describes the clean one.

    (The clamped spectral subtraction leaves a positive residual where the scene spectrum is
    weaker than the noise: 25 % of the floor here, 44 % on the low-contrast smooth-random
    image; relative to this microscope image's G it is 0.5 %.)
    """
    clean = microscope.render(np.zeros(6)).astype(np.float32)
    noisy = clean + np.random.default_rng(5).normal(0.0, 3.0, clean.shape).astype(np.float32)
    c, d, raw = DefocusModel(clean), DefocusModel(noisy, noise_var_grey2=9.0), DefocusModel(noisy)
    assert raw.G0 - c.G0 == pytest.approx(DERIVATIVE_NOISE_GAIN * 9.0, rel=0.25)
    assert abs(d.G0 / c.G0 - 1) < 0.01
    for sigma in (0.5, 1.0, 2.0):
        assert abs((d.G(sigma) / d.G0) / (c.G(sigma) / c.G0) - 1) < 0.01


# ----------------------------------------------------------------------------------------
# GradientEnergyFeature (eqs. 16-21, 28)
# ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def gradient_feature(microscope) -> GradientEnergyFeature:
    return GradientEnergyFeature(microscope.render(np.zeros(6)).astype(np.float32), M_PX_PER_M)


def test_L_G_is_m_dG_dsigma_with_side_sign(gradient_feature, microscope):
    img = microscope.render(np.array([0, 0, 60e-6, 0, 0, 0]))
    above, below = gradient_feature.measure(img, +1.0), gradient_feature.measure(img, -1.0)
    f = gradient_feature
    expected = M_PX_PER_M * f.G_desired / f.model.G0 * f.model.dG_dsigma(above.sigma_px)
    assert above.L_G == pytest.approx(expected, rel=1e-9)
    assert above.L_G < 0 < below.L_G  # side +1: G falls as z grows away from focus
    assert below.L_G == pytest.approx(-above.L_G)
    assert above.e_G == below.e_G < 0
    assert above.sigma_px > 0 and above.distance_m == pytest.approx(above.sigma_px / M_PX_PER_M)


@pytest.mark.parametrize("z", [40e-6, 90e-6])
def test_L_G_matches_finite_difference_of_G_over_stage_z(gradient_feature, microscope, z):
    """dG/dz of rendered (noise-free) images against L_G (side +1 above focus).

    Measured: -0.5 % at 40 µm (sigma 1.6 px), +1.8 % at 90 µm (3.6 px). The points avoid
    sigma = 2.5 and 5 px, where core.blur.gaussian_blur jumps (see test_microscope).
    """
    h = 2e-6
    G = lambda zz: gradient_feature.energy(microscope.render(np.array([0, 0, zz, 0, 0, 0])))
    fd = (G(z + h) - G(z - h)) / (2 * h)
    L_G = gradient_feature.measure(microscope.render(np.array([0, 0, z, 0, 0, 0])), +1.0).L_G
    assert fd < 0
    assert L_G == pytest.approx(fd, rel=0.1)


@pytest.mark.parametrize("d", [20e-6, 100e-6])
@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_z_step_points_to_focus_with_the_right_size(gradient_feature, microscope, d, side):
    """Image rendered at z = side*d (noise off): eq. 28's step goes towards focus.

    Its raw size -e_G / L_G is the Newton step of a saturating curve: 0.76-0.80 d at 20 µm
    but ~10 d at 100 µm (G has almost flattened), which is why the servo bounds it by the
    distance implied by sigma (eq. 15). That distance is within 5 % of d (measured <= 2.9 %)
    and the bounded step of the hybrid law is within a factor 2 of d.
    """
    img = microscope.render(np.array([0, 0, side * d, 0, 0, 0]))
    meas = gradient_feature.measure(img, side)
    raw_step = -meas.e_G / meas.L_G
    assert np.sign(raw_step) == -side
    assert meas.distance_m == pytest.approx(d, rel=0.05)
    if d <= 20e-6:
        assert 0.5 * d <= abs(raw_step) <= 2 * d
    gains = Gains()
    law = HybridLaw(gains, np.array([5e-3] * 3 + [0.17] * 3))
    step = law.z_rate(meas.e_G / meas.L_G, gains.lam_z * gains.dt_s * meas.distance_m) * gains.dt_s
    assert np.sign(step) == -side
    assert 0.5 * d <= abs(step) <= 2 * d


def test_energy_removes_the_expected_noise_floor(microscope):
    """With the photon-transfer curve supplied, G of a noisy image matches the noise-free G."""
    clean = microscope.render(np.zeros(6)).astype(np.float32)
    rng = np.random.default_rng(11)
    noisy = clean + rng.normal(0.0, 2.0, clean.shape).astype(np.float32)
    f = GradientEnergyFeature(clean, M_PX_PER_M, noise_variance=lambda grey: 4.0)
    f0 = GradientEnergyFeature(clean, M_PX_PER_M)
    assert abs(f.energy(noisy) - f0.energy(clean)) < 0.01 * f0.energy(clean)
    assert f0.energy(noisy) - f0.energy(clean) > 1.0  # the floor (~1.6 grey^2/px^2) is real
    meas = f.measure(noisy, 1.0)
    assert meas.G == f.energy(noisy) and meas.noise == f.noise(noisy) > 0
    assert f0.measure(noisy, 1.0).noise == f0.noise(noisy) == 0


def test_energy_of_a_clipped_frame_reads_as_the_unclipped_one_at_focus(microscope):
    """At light 2 about 40 % of the die clips at 255. Over the whole frame G then falls ~20 %
    short of the unclipped G, so at focus it never reached G*; taken over the pixels away
    from clipping and scaled by G* over the same pixels, it matches at focus and still falls
    with defocus (by its own curve: the unclipped, darker pixels lose their detail at another
    rate than the whole frame)."""
    light = microscope.light_level
    f = GradientEnergyFeature(microscope.render(np.zeros(6)).astype(np.float32), M_PX_PER_M,
                              light_compensation=True)
    frames = {}
    try:
        microscope.light_level = 2.0
        for z in (0.0, 10e-6, 20e-6):
            frames[z] = microscope.render(np.array([0, 0, z, 0, 0, 0]))
    finally:
        microscope.light_level = light
    at_focus = frames[0.0]
    assert np.mean(at_focus == 255) > 0.2
    scale = f._desired_mean / crop(at_focus, 10).mean()  # the light compensation over every pixel
    assert abs(scale**2 * gradient_energy(at_focus) / f.G_desired - 1) > 0.1
    assert f.energy(at_focus) == pytest.approx(f.G_desired, rel=0.02)
    assert f.energy(frames[0.0]) > f.energy(frames[10e-6]) > f.energy(frames[20e-6])


# ----------------------------------------------------------------------------------------
# FocusSide
# ----------------------------------------------------------------------------------------

def test_focus_side_prior():
    assert FocusSide(0.3).side == 1.0 and FocusSide(-2.0).side == -1.0 and FocusSide(0.0).side == 1.0
    assert not FocusSide().confirmed


def test_focus_side_flips_when_G_opposes_the_prediction():
    fs, noise = FocusSide(1.0), 1.0
    assert fs.update(100.0, 0.0, noise) is False  # first call only records the reference
    # we predicted G would rise by 10 (step towards focus), it fell by 10: wrong side
    assert fs.update(90.0, +10.0, noise) is True
    assert fs.side == -1.0 and fs.flips == 1 and not fs.confirmed
    # now a rise as predicted confirms
    assert fs.update(100.0, +8.0, noise) is False
    assert fs.side == -1.0 and fs.confirmed and fs.flips == 1


def test_focus_side_confirms_when_G_follows_the_prediction():
    fs = FocusSide(-1.0)
    fs.update(50.0, 0.0, 0.5)
    assert fs.update(45.0, -6.0, 0.5) is False
    assert fs.confirmed and fs.side == -1.0 and fs.flips == 0


def test_focus_side_ignores_sub_noise_changes_but_accumulates_them():
    fs, noise = FocusSide(1.0), 1.0
    threshold = 3.0 * np.sqrt(2.0) * noise
    fs.update(100.0, 0.0, noise)
    assert fs.update(100.0 - 0.9 * threshold, +5.0, noise) is False  # opposite, but within noise
    assert fs.side == 1.0 and not fs.confirmed
    # the change since the reference keeps accumulating: now 1.8 thresholds below it
    assert fs.update(100.0 - 1.8 * threshold, +5.0, noise) is True
    assert fs.side == -1.0


def test_focus_side_needs_a_prediction():
    fs = FocusSide(1.0)
    fs.update(100.0, 0.0, 1.0)
    assert fs.update(50.0, 0.0, 1.0) is False  # a large change but no z step was predicted
    assert fs.side == 1.0 and not fs.confirmed


@settings(derandomize=True, deadline=None, max_examples=50)
@given(distance=st.floats(1e-7, 5e-3), probe=st.floats(1e-6, 2e-4))
def test_step_limit(distance, probe):
    fs = FocusSide(1.0, probe_m=probe)
    lim = fs.step_limit(distance)
    assert lim == pytest.approx(min(max(probe, min(0.1 * distance, 2 * probe)), distance))
    assert lim <= distance and lim <= 2 * probe * (1 + 1e-12)
    assert lim >= min(probe, distance)
    fs.confirmed = True
    assert fs.step_limit(distance) == distance


# ----------------------------------------------------------------------------------------
# PhotometricFeature (eqs. 6-12)
# ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pair(microscope):
    desired = microscope.render(np.zeros(6)).astype(np.float32)
    current = microscope.render(np.array([3e-6, -2e-6, 10e-6, 0, 0, 0.002]))
    return desired, current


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

@pytest.fixture(scope="module")
def smooth_model(smooth_random) -> DefocusModel:
    return DefocusModel(smooth_random)


@pytest.mark.parametrize("m, dither_m", [(40e3, 3.2e-6), (80e3, 1.6e-6), (20e3, 3.2e-6), (10e3, 3.2e-6)])
def test_focus_peak_dither_is_in_blur_pixels_up_to_its_cap(smooth_model, m, dither_m):
    assert FocusPeak(smooth_model, m).dither_m == pytest.approx(dither_m)


def _dithered_samples(peak: FocusPeak, z0: float, n: int, noise: float, seed: int = 0, scale_slope: float = 0.0):
    """Samples as the servo takes them: alternating dither about a setpoint drifting onto z0,
    focus at z0, G scaled by 1 + ``scale_slope`` (z - z0) as the image scale does."""
    rng = np.random.default_rng(seed)
    G0 = 50.0
    for i in range(n):
        z = z0 + 0.5 * peak.dither_m * np.exp(-i / 5) + peak.dither_m * (1 if i % 2 else -1)
        G = G0 * peak.model.G(peak.m * abs(z - z0)) / peak.model.G0 * (1 + scale_slope * (z - z0))
        peak.add(z, G + noise * rng.standard_normal(), sigma_px=peak.m * abs(z - z0))


def test_focus_peak_finds_a_noiseless_peak_between_its_grid_points(smooth_model):
    peak = FocusPeak(smooth_model, M_PX_PER_M, window=20)
    z0 = 1.2345e-6  # 0.0494 px of blur: between points of the 0.0004 px grid
    _dithered_samples(peak, z0, 20, noise=0.0)
    est = peak.estimate(0.0)
    assert est is not None
    assert abs(est[0] - z0) <= 0.05 * 0.0004 / M_PX_PER_M  # a twentieth of the fine grid's step
    assert FocusPeak.with_std(peak.fit(), 0.0) == est


@pytest.mark.parametrize("m", [40e3, 10e3])
def test_focus_peak_with_the_scale_slope_places_focus_not_the_peak_of_G(smooth_model, m):
    """The image scale tilts G(z) by 1 + s (z - z0): G peaks s / (2 k m^2) off focus (k the
    peak's curvature in sigma^2). Told s, the fit finds focus; not told, it finds G's peak."""
    s = -20.0  # 1/m: -2/Z at Z = 0.1 m
    z0 = 0.3e-6
    k = -(smooth_model.G(0.05) / smooth_model.G0 - 1) / 0.05**2  # G(sigma) ~ G0 (1 - k sigma^2)
    peak_offset = s / (2 * k * m**2)
    found = {}
    for slope in (0.0, s):
        peak = FocusPeak(smooth_model, m, window=40, scale_slope_per_m=slope)
        _dithered_samples(peak, z0, 40, noise=0.0, scale_slope=s)
        found[slope] = peak.estimate(0.0)[0]
    assert abs(found[s] - z0) < 0.05 * abs(peak_offset)
    assert found[0.0] - z0 == pytest.approx(peak_offset, rel=0.2)


@pytest.mark.parametrize("seed", range(4))
def test_focus_peak_error_is_within_its_std_under_noise(smooth_model, seed):
    peak = FocusPeak(smooth_model, M_PX_PER_M, window=40)
    z0 = -0.7e-6
    _dithered_samples(peak, z0, 40, noise=0.02, seed=seed)
    est = peak.estimate(0.02)
    assert est is not None
    z, std = est
    assert 0 < std < peak.dither_m and abs(z - z0) <= 4 * std


def test_a_wider_dither_places_the_peak_more_surely(smooth_model):
    """The reason for a 0.128 px dither: the samples see a steeper part of the G peak."""
    stds = []
    for dither_px in (0.016, 0.128):
        peak = FocusPeak(smooth_model, M_PX_PER_M, window=40, dither_px=dither_px)
        _dithered_samples(peak, 0.0, 40, noise=0.02)
        stds.append(peak.estimate(0.02)[1])
    assert stds[1] < stds[0] / 4


def test_focus_peak_waits_for_samples_on_both_sides(smooth_model):
    peak = FocusPeak(smooth_model, M_PX_PER_M)
    assert peak.estimate(0.0) is None  # no samples
    for i in range(10):  # all above the peak: an extrapolation, not a fit
        z = 2e-6 + 0.2e-6 * i
        peak.add(z, 50.0 * smooth_model.G(M_PX_PER_M * z) / smooth_model.G0, M_PX_PER_M * z)
    assert peak.estimate(0.0) is None
    peak.add(1e-3, 1.0, sigma_px=40.0)  # far from focus: not kept
    assert len(peak._z) == 10


# ----------------------------------------------------------------------------------------
# Coarse registration
# ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def wide_scene() -> np.ndarray:
    """A smooth random scene twice the frame's size, to cut shifted frames from."""
    r = np.random.default_rng(7).standard_normal((2 * H, 2 * W)).astype(np.float32)
    return 128.0 + 400.0 * cv2.GaussianBlur(r, (0, 0), 6.0, borderType=cv2.BORDER_REFLECT)


@settings(max_examples=30, deadline=None)
@given(du=st.integers(-36, 36), dv=st.integers(-27, 27))
def test_coarse_match_finds_the_shift_between_two_views_of_one_scene(wide_scene, du, dv):
    """current(v, u) = reference(v + dv, u + du), both cut from one scene: the shift is found
    exactly, to 45 % of each side, and the correlation at it is the peak's."""
    h, w = H // 4, W // 4  # 60 x 80, as the servo's 8x-downsampled 62 x 82 frames; 45 %: 27, 36 px
    v0, u0 = H // 2, W // 2
    reference = wide_scene[v0 : v0 + h, u0 : u0 + w]
    current = wide_scene[v0 + dv : v0 + dv + h, u0 + du : u0 + du + w]
    match = coarse_match(current, reference, candidate=(du, dv))
    assert (match.du, match.dv) == (du, dv)
    assert match.candidate_score == pytest.approx(match.score) and match.score > 0.99


def test_coarse_match_scores_a_wrong_candidate_lower_and_refuses_mismatched_images(wide_scene):
    reference = wide_scene[:60, :80]
    current = wide_scene[10:70, 20:100]
    match = coarse_match(current, reference, candidate=(0, 0))
    assert (match.du, match.dv) == (20, 10) and match.candidate_score < match.score - 0.2
    assert coarse_match(current, reference, candidate=(500, 0)).candidate_score == -1.0  # beyond the search
    with pytest.raises(ValueError, match="one shape"):
        coarse_match(current, reference[:, :-1])
