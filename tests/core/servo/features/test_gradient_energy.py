"""Tests for core.servo.features.gradient_energy: G, e_G and L_G (eqs. 16-21)."""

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
    gradient_energy,
    image_gradient,
)
from core.servo.laws import Gains, HybridLaw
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


def test_gradient_energy_is_mean_squared_gradient_over_feature_pixels(smooth_random):
    gu, gv = image_gradient(smooth_random)
    g = crop(gu.astype(np.float64), 10) ** 2 + crop(gv.astype(np.float64), 10) ** 2
    assert gradient_energy(smooth_random) == pytest.approx(g.mean(), rel=1e-5)


# ----------------------------------------------------------------------------------------
# L_I (eqs. 8-12) against brightness constancy
# ----------------------------------------------------------------------------------------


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


@pytest.mark.parametrize("z", [-60e-6, 40e-6])
def test_the_feature_built_from_an_image_gives_G_its_error_and_L_G(gradient_feature, microscope, z):
    """ViSP's split: GradientEnergy.build_from(image) knows e_G (eq. 18) and L_G (eq. 21); they
    are what measure() reports, L_G flips with the side, and it matches dG/dz (finite differences)."""
    from dataclasses import FrozenInstanceError

    from core.servo.features import GradientEnergy

    image = microscope.render(np.array([0, 0, z, 0, 0, 0]))
    current = GradientEnergy.build_from(image, gradient_feature)
    meas = gradient_feature.measure(image, 1.0)
    assert current.error(gradient_feature) == meas.e_G == current.G - gradient_feature.G_desired
    assert current.interaction(1.0) == meas.L_G == -current.interaction(-1.0)
    h = 2e-6
    G = lambda zz: GradientEnergy.build_from(microscope.render(np.array([0, 0, zz, 0, 0, 0])), gradient_feature).G
    side = 1.0 if z > 0 else -1.0
    assert current.interaction(side) == pytest.approx((G(z + h) - G(z - h)) / (2 * h), rel=0.1)
    with pytest.raises(FrozenInstanceError):
        current.G = 0.0  # type: ignore[misc]
