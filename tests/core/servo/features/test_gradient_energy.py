"""Tests for core.servo.features.gradient_energy: G, e_G and L_G (eqs. 16-21)."""

from __future__ import annotations

import numpy as np
import pytest

from core.servo.features import (
    GradientEnergyFeature,
    crop,
    gradient_energy,
    image_gradient,
)
from core.servo.laws import Gains, HybridLaw
from tests.core.servo.scenes import M_PX_PER_M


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
