"""Tests for core.servo.features.defocus_model: G(sigma) and dG/dsigma of the Gaussian model (eqs. 13-14, 22-26)."""

from __future__ import annotations

import numpy as np
import pytest

from core.servo.features import (
    DERIVATIVE_NOISE_GAIN,
    DefocusModel,
    gradient_energy,
    spatial_dG_dsigma,
)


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
