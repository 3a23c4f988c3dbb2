"""Tests for core.servo.zdrive.peak: the focus-peak fit."""

from __future__ import annotations

import pytest

from core.servo.zdrive.peak import FocusPeak
from tests.core.servo.scenes import M_PX_PER_M, _dithered_samples


@pytest.mark.parametrize("m, dither_m", [(40e3, 3.2e-6), (80e3, 1.6e-6), (20e3, 3.2e-6), (10e3, 3.2e-6)])
def test_focus_peak_dither_is_in_blur_pixels_up_to_its_cap(smooth_model, m, dither_m):
    assert FocusPeak(smooth_model, m).dither_m == pytest.approx(dither_m)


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
