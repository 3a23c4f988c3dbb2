"""Tests for core.hardware.microscope (projection, defocus eq. 15, exposure and noise) and core.blur."""

from __future__ import annotations

import numpy as np
import pytest

from core.blur import gaussian_blur
from core.servo.config import TrialConfig
from core.servo.features import image_gradient
from core.trial import build_microscope
from tests.conftest import SMALL_H, SMALL_W, small_microscope

M = 40e3  # Optics.defocus_px_per_m
GREY_AT_UNIT_ALBEDO = 0.8 * 255.0  # exposure_fill * full scale, light level 1
CENTRE = np.array([[SMALL_W / 2, SMALL_H / 2]])


@pytest.fixture(scope="module")
def textured():
    """Noise-free 320x240 microscope over the default procedural die."""
    return build_microscope(TrialConfig.build(noise=0.0, width_px=SMALL_W, height_px=SMALL_H))


def _pose(x=0.0, y=0.0, z=0.0, rx=0.0, ry=0.0, rz=0.0):
    return np.array([x, y, z, rx, ry, rz], float)


# ----------------------------------------------------------------------------------------
# rendering and exposure
# ----------------------------------------------------------------------------------------


def test_render_is_uint8_of_the_configured_size(textured):
    img = textured.render(_pose(z=100e-6))
    assert img.dtype == np.uint8 and img.shape == (SMALL_H, SMALL_W)
    assert img.std() > 5  # the die's texture is visible


def test_render_is_deterministic_for_a_seed(flat_die):
    a, b, c = (small_microscope(flat_die, noise=1.0, seed=s) for s in (3, 3, 4))
    q = _pose(z=20e-6)
    first = a.render(q)
    np.testing.assert_array_equal(first, b.render(q))
    assert np.any(first != c.render(q))
    assert np.any(a.render(q) != first)  # successive frames get fresh noise


def test_render_frames_are_the_frames_render_gives():
    """n frames at one pose: the same images, noise draws and order as n render() calls."""
    m = build_microscope(TrialConfig.build(noise=1.0, width_px=SMALL_W, height_px=SMALL_H, seed=5))
    q = _pose(z=30e-6, ry=np.deg2rad(2.0))
    frames = m.render_frames(q, 3)
    m.reseed(5)
    for frame in frames:
        np.testing.assert_array_equal(frame, m.render(q))
    assert np.any(frames[0] != frames[1])


@pytest.fixture(scope="module")
def sensor_microscope(flat_die):
    """One 320x240 microscope over the uniform die; tests set light_level / noise_scale."""
    return small_microscope(flat_die, noise=1.0, seed=1)


def _expose(m, light, noise, seed=1):
    m.light_level, m.noise_scale = light, noise
    m._rng = np.random.Generator(np.random.PCG64(seed))
    return m


@pytest.mark.parametrize("light", [1.0, 0.8, 0.6])
def test_noise_free_uniform_die_has_the_expected_grey(sensor_microscope, light):
    m = _expose(sensor_microscope, light, 0.0)
    img = m.render(_pose(z=300e-6, rz=0.01))
    expected = int(np.floor(0.5 * light * GREY_AT_UNIT_ALBEDO + 0.5))
    assert np.all(img == expected)


def test_noise_free_grey_follows_albedo():
    from tests.conftest import uniform_die

    img = small_microscope(uniform_die(0.4), noise=0.0, width=64, height=64).render(_pose())
    assert np.all(img == 82)  # 0.4 * 204 = 81.6


@pytest.mark.parametrize("light", [0.5, 1.0, 1.5])
def test_noise_mean_and_variance_follow_the_sensor_model(sensor_microscope, light):
    """Shot + read noise in grey^2: grey * g + (read_e * g)^2, plus 1/12 for 8-bit rounding."""
    m = _expose(sensor_microscope, light, 1.0)
    s = m.config.sensor
    frames = np.stack([m.render(_pose()) for _ in range(3)]).astype(np.float64)
    grey = 0.5 * light * GREY_AT_UNIT_ALBEDO
    expected_var = grey * s.grey_per_e + (s.read_noise_e * s.grey_per_e) ** 2 + 1.0 / 12.0
    assert frames.mean() == pytest.approx(grey, abs=0.05)
    assert frames.var() == pytest.approx(expected_var, rel=0.02)  # measured <= 0.13 %
    assert float(m.noise_std_grey(np.float64(grey))) ** 2 == pytest.approx(expected_var, rel=1e-9)


def test_noise_scale_scales_the_temporal_noise(sensor_microscope):
    m = _expose(sensor_microscope, 1.0, 2.0)
    s = m.config.sensor
    grey = 0.5 * GREY_AT_UNIT_ALBEDO
    var = m.render(_pose()).astype(np.float64).var()
    assert var == pytest.approx(4 * (grey * s.grey_per_e + (s.read_noise_e * s.grey_per_e) ** 2) + 1 / 12, rel=0.03)


def test_high_light_clips_at_255(sensor_microscope):
    m = _expose(sensor_microscope, 3.0, 1.0)
    img = m.render(_pose())
    assert np.all(img == 255)  # 306 grey requested: clipped, not wrapped


# ----------------------------------------------------------------------------------------
# defocus geometry (eq. 15)
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("z", [-2e-3, -300e-6, 0.0, 150e-6, 2.5e-3])
def test_defocus_sigma_is_m_times_distance_to_focus(flat_microscope, z):
    T = flat_microscope.die_in_camera(_pose(z=z))
    assert flat_microscope.depth(T, CENTRE)[0] == pytest.approx(0.1 - z, abs=1e-12)
    assert flat_microscope.defocus_sigma(T, CENTRE)[0] == pytest.approx(M * abs(z), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(
    "q0",
    [
        _pose(z=200e-6),
        _pose(z=-200e-6),
        _pose(x=100e-6, y=-50e-6, z=300e-6, rx=0.02, ry=-0.01, rz=0.03),
    ],
)
def test_dsigma_dz_is_m_at_the_view_centre(flat_microscope, q0):
    h = 1e-6
    sig = lambda dz: flat_microscope.defocus_sigma(flat_microscope.die_in_camera(q0 + _pose(z=dz)), CENTRE)[0]
    fd = (sig(h) - sig(-h)) / (2 * h)
    assert fd == pytest.approx(M * np.sign(q0[2]), rel=1e-6)


def test_tilted_die_blurs_unevenly(flat_microscope):
    """rx tilts the die about the pivot (on the focal plane): sigma ~ m |y_F tan(rx)| by row."""
    rx = np.deg2rad(2.0)
    T = flat_microscope.die_in_camera(_pose(rx=rx))
    rows = np.array([0.0, 60.0, 120.0, 180.0, 239.0])
    uv = np.column_stack([np.full(5, SMALL_W / 2), rows])
    sigma = flat_microscope.defocus_sigma(T, uv)
    expected = M * np.abs((rows - SMALL_H / 2) * 5e-6 * np.tan(rx))
    np.testing.assert_allclose(sigma, expected, rtol=0.02, atol=1e-3)
    assert sigma[0] > 0.8 and sigma[2] < 1e-3
    # no variation along a row for a pure rx tilt
    left_right = flat_microscope.defocus_sigma(T, np.array([[0.0, 10.0], [SMALL_W - 1.0, 10.0]]))
    assert left_right[0] == pytest.approx(left_right[1], rel=1e-6)


@pytest.mark.parametrize("z_um", [100.0, 1000.0, 2800.0])
def test_a_blurred_frame_sees_the_scene_beyond_its_edge(textured, z_um):
    """The view equals the centre of a view 50 px larger on every side of the same scene, edge
    pixels included, at 4, 40 and 112 px of blur: the lens blurs light from outside the field
    into the edge (mirroring the view at its edge was up to 0.29 in albedo off at 40 px), and
    the downsampled large blurs barely depend on where the scene falls on their grid."""
    from core.servo.config import TrialConfig
    from core.trial import build_microscope

    big = build_microscope(TrialConfig.build(noise=0.0, width_px=SMALL_W + 100, height_px=SMALL_H + 100))
    q = _pose(z=z_um * 1e-6, rz=0.01)
    view = textured.defocused_albedo(textured.die_in_camera(q))
    centre = big.defocused_albedo(big.die_in_camera(q))[50:-50, 50:-50]
    assert np.abs(view - centre).max() < 0.005


@pytest.mark.parametrize("z_um", [300.0, 1000.0, 2800.0])
def test_large_blurs_from_the_mip_levels_match_the_exact_gaussian(textured, z_um):
    """From 10 px of blur frames come from the texture's mip levels (a quarter-pitch grid,
    area-averaged, blurred, upsampled): within 0.008 in albedo of the exact Gaussian of the
    full-resolution scene at 12, 40 and 112 px."""
    import cv2

    from core.hardware.microscope import MIP_MIN_SIGMA_PX

    q = _pose(z=z_um * 1e-6, rz=0.01)
    T = textured.die_in_camera(q)
    sigma = float(textured.defocus_sigma(T, CENTRE)[0])
    assert sigma >= MIP_MIN_SIGMA_PX and textured._mips is not None
    margin = int(4 * sigma) + 2
    exact = cv2.GaussianBlur(textured.sharp_albedo(T, margin), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    exact = exact[margin : margin + SMALL_H, margin : margin + SMALL_W]
    assert np.abs(textured.defocused_albedo(T) - exact).max() < 0.008


def test_a_blur_past_the_coarsest_mip_level_keeps_its_grid():
    """3000 px of blur (a 1.2 px/µm defocus gain, 2.5 mm off focus) is rendered on the coarsest
    mip grid: a smooth frame, no error."""
    from core.servo.config import TrialConfig
    from core.trial import build_microscope

    m = build_microscope(TrialConfig.build(noise=0.0, width_px=SMALL_W, height_px=SMALL_H, defocus_px_per_m=1.2e6))
    img = m.defocused_albedo(m.die_in_camera(_pose(z=2.5e-3)))
    assert img.shape == (SMALL_H, SMALL_W) and np.all(np.isfinite(img))
    assert np.ptp(img) < 0.01


def test_a_texture_off_the_power_of_two_pitch_is_blurred_at_full_resolution(flat_die):
    """The mip levels need 2, 4, 8 ... texels per pixel; otherwise every blur takes the
    full-resolution path (the uniform die stays uniform at 20 px of blur, its edge 1.2 mm, 12
    sigma, beyond the view's)."""
    m = small_microscope(flat_die)
    assert m._mips is None
    img = m.defocused_albedo(m.die_in_camera(_pose(z=0.5e-3)))
    np.testing.assert_allclose(img, 0.5, atol=1e-5)


def _per_pixel_small_blur(m, q):
    """The per-pixel small-blur render (I + v/2 Laplacian I, v from the 13 x 17 sigma grid),
    the Laplacian taken on the scene one pixel beyond the view."""
    import cv2

    T = m.die_in_camera(q)
    sharp = m.sharp_albedo(T, 1)
    var_grid = (m.defocus_sigma(T, m._grid).reshape(13, 17) ** 2).astype(np.float32)
    lap = cv2.Laplacian(sharp, cv2.CV_32F, ksize=1)[1:-1, 1:-1]
    return sharp[1:-1, 1:-1] + m._pixel_map(0.5 * var_grid) * lap


@pytest.mark.parametrize("z_um, rx_deg", [(3.2, 0.003), (3.2, 0.01), (1.0, 0.02), (-3.2, 0.005), (3.2, 0.03)])
def test_a_barely_tilted_die_is_blurred_uniformly_within_the_tolerance(textured, z_um, rx_deg):
    """Where the uneven part of the blur changes no pixel by more than 0.25 grey, one mean blur
    is used; the bound holds against the per-pixel render."""
    from core.hardware.microscope import UNEVEN_BLUR_TOLERANCE_GREY

    q = _pose(z=z_um * 1e-6, rx=np.deg2rad(rx_deg))
    T = textured.die_in_camera(q)
    s = textured.defocus_sigma(T, textured._grid)
    bound = textured._uneven_blur_grey(float(s.min()), float(s.max()))
    diff = np.abs(textured.defocused_albedo(T) - _per_pixel_small_blur(textured, q)).max() * GREY_AT_UNIT_ALBEDO
    if bound < UNEVEN_BLUR_TOLERANCE_GREY:
        assert diff <= bound + 1e-3
    else:
        assert diff < 1e-4  # the per-pixel path itself


def test_a_tilted_die_near_focus_is_blurred_per_pixel(textured):
    q = _pose(z=3.2e-6, rx=np.deg2rad(0.1))
    T = textured.die_in_camera(q)
    s = textured.defocus_sigma(T, textured._grid)
    assert textured._uneven_blur_grey(float(s.min()), float(s.max())) > 0.25
    np.testing.assert_allclose(textured.defocused_albedo(T), _per_pixel_small_blur(textured, q), atol=1e-6)


@pytest.fixture(scope="module")
def exact_small_blur():
    """As ``textured``, blurring every pixel by its own variance below 0.7 px."""
    return build_microscope(TrialConfig.build(noise=0.0, width_px=SMALL_W, height_px=SMALL_H, focus_wobble=True))


def _three_tap_per_pixel(m, q):
    """The per-pixel small blur written out: the 3-tap kernel (a, 1 - 2a, a) in x and y with
    a = v/2 per pixel (v from the 13 x 17 sigma grid), on the scene one pixel beyond the view."""
    T = m.die_in_camera(q)
    sharp = m.sharp_albedo(T, 1).astype(np.float64)
    a = m._pixel_map(0.5 * (m.defocus_sigma(T, m._grid).reshape(13, 17) ** 2).astype(np.float32)).astype(np.float64)
    h, w = a.shape
    out = np.zeros((h, w))
    for di, ki in ((-1, a), (0, 1 - 2 * a), (1, a)):
        for dj, kj in ((-1, a), (0, 1 - 2 * a), (1, a)):
            out += ki * kj * sharp[1 + di : 1 + di + h, 1 + dj : 1 + dj + w]
    return out


@pytest.mark.parametrize("z_um, rx_deg", [(3.2, 0.003), (1.0, 0.02), (-3.2, 0.005), (3.2, 0.1)])
def test_per_pixel_small_blur_blurs_every_pixel_however_slight_the_tilt(exact_small_blur, z_um, rx_deg):
    """With ``Optics.per_pixel_small_blur`` a barely tilted die near focus gets each pixel's
    own blur (where the default would use one mean blur below 0.25 grey of difference)."""
    q = _pose(z=z_um * 1e-6, rx=np.deg2rad(rx_deg))
    np.testing.assert_allclose(
        exact_small_blur.defocused_albedo(exact_small_blur.die_in_camera(q)),
        _three_tap_per_pixel(exact_small_blur, q),
        atol=2e-6,
    )


def test_per_pixel_small_blur_meets_the_uniform_blur_for_a_level_die(exact_small_blur, textured):
    """At one variance everywhere the per-pixel path is the uniform 3-tap blur, so nothing
    jumps as a tilt goes to zero; a level die renders as without the option."""
    q = _pose(z=3.2e-6)
    T = exact_small_blur.die_in_camera(q)
    s = exact_small_blur.defocus_sigma(T, exact_small_blur._grid)
    assert s.max() == s.min() < 0.7
    uniform = exact_small_blur.defocused_albedo(T)
    np.testing.assert_allclose(
        exact_small_blur._small_blur(T, np.full((13, 17), s[0] ** 2, np.float32)), uniform, atol=2e-6
    )
    np.testing.assert_array_equal(uniform, textured.defocused_albedo(textured.die_in_camera(q)))


def test_tilted_die_image_is_sharp_on_the_tilt_axis_only(textured):
    """Band gradient energy of a 5-degree rx tilt against the flat die (noise off)."""

    def band_energy(img):
        gu, gv = image_gradient(img.astype(np.float32))
        g = (gu.astype(np.float64) ** 2 + gv**2)[:, 10:-10]
        return np.array([g[10:40].mean(), g[105:135].mean(), g[-40:-10].mean()])

    flat = band_energy(textured.render(_pose()))
    tilted = band_energy(textured.render(_pose(rx=np.deg2rad(5.0))))
    ratio = tilted / flat
    assert ratio[1] > 0.9  # on the tilt axis: sigma < 0.2 px
    assert ratio[0] < 0.6 and ratio[2] < 0.6  # 100 px away: sigma ~ 1.5-2 px


# ----------------------------------------------------------------------------------------
# the field of view
# ----------------------------------------------------------------------------------------


def test_die_covers_view(textured):
    """10 mm x 5 mm die, 1.6 mm x 1.2 mm view (320x240 at 5 µm)."""
    assert textured.die_covers_view(_pose())
    assert textured.die_covers_view(_pose(x=4.0e-3))
    assert textured.die_covers_view(_pose(y=-1.5e-3, rz=np.deg2rad(20)))
    assert not textured.die_covers_view(_pose(x=4.5e-3))
    assert not textured.die_covers_view(_pose(x=6e-3))
    assert not textured.die_covers_view(_pose(y=-6e-3))
    assert not textured.die_covers_view(_pose(y=2.0e-3))


@pytest.mark.parametrize("rx_deg, ry_deg", [(0.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.7, 0.7)])
def test_view_depth_spread_is_the_tilt_across_the_view(textured, rx_deg, ry_deg):
    """A die tilted by rx spreads its depth over the view's half height h_v by about h_v rx
    (ry: half width), relative to the depth at the view centre, where focus_at focuses."""
    o = textured.config.optics
    hu, hv = 0.5 * (o.width_px - 1) * o.pixel_m, 0.5 * (o.height_px - 1) * o.pixel_m
    q = _pose(x=0.3e-3, rx=np.deg2rad(rx_deg), ry=np.deg2rad(ry_deg))
    expected = hv * abs(np.tan(np.deg2rad(rx_deg))) + hu * abs(np.tan(np.deg2rad(ry_deg)))
    assert textured.view_depth_spread_m(q) == pytest.approx(expected, rel=0.01, abs=1e-12)
    focus = textured.focus_depth_m
    try:
        textured.focus_at(q)
        assert textured.defocus_sigma(textured.die_in_camera(q), CENTRE) == pytest.approx(0.0, abs=1e-9)
    finally:
        textured.focus_depth_m = focus


# ----------------------------------------------------------------------------------------
# core.blur.gaussian_blur: eq. 14 at every scale
# ----------------------------------------------------------------------------------------


def _delta_moments(sigma, n_phases=16, size=256):
    """(mass, mean centroid shift, position-averaged variance about the true position)."""
    mass, shift, var = [], [], []
    jj = np.arange(size)
    for off in range(n_phases):
        img = np.zeros((size, size), np.float32)
        c = size // 2 - 8 + off
        img[c, c] = 1.0
        b = gaussian_blur(img, sigma).astype(np.float64)
        px = b.sum(axis=0)
        mass.append(px.sum())
        px = px / px.sum()
        shift.append(px @ jj - c)
        var.append(px @ (jj - c) ** 2)
    return np.mean(mass), np.mean(shift), np.mean(var)


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.0, 2.6, 3.3, 5.0, 12.0])
def test_gaussian_blur_has_the_requested_variance(sigma):
    """Blur a delta: mass 1, no bias, second moment sigma^2 (2 % in variance, 1 % in sigma).

    The point-spread function of the downsampling branch (sigma > 2.5) depends on where the
    delta falls in the block grid, so the moments are averaged over 16 positions: that is the
    kernel an image sees. The exact branches measure within 0.04 %.
    """
    mass, shift, var = _delta_moments(sigma)
    assert mass == pytest.approx(1.0, abs=1e-4)
    assert abs(shift) < 0.01
    assert var == pytest.approx(sigma**2, rel=0.02)


def test_gaussian_blur_is_continuous_in_sigma():
    """No jump where the implementation switches method (2.5 px) or downsampling factor (5 px)."""
    for s in (0.7, 2.5, 5.0, 10.0):
        lo = _delta_moments(s * (1 - 1e-4))[2]
        hi = _delta_moments(s * (1 + 1e-4))[2]
        assert hi == pytest.approx(lo, rel=5e-3), f"jump at sigma = {s}: variance {lo:.3f} -> {hi:.3f}"


def test_gaussian_blur_identity_below_threshold():
    img = np.random.default_rng(0).random((32, 32)).astype(np.float32)
    assert gaussian_blur(img, 0.0) is img
    out = gaussian_blur(img, 0.5)
    assert out.shape == img.shape and out.dtype == np.float32
    assert out.mean() == pytest.approx(img.mean(), rel=1e-3)


def test_stage_camera_follows_the_stage_pose():
    """StageCamera is the Camera protocol over the simulator: its image is the render at the stage's pose."""
    from core.hardware.microscope import StageCamera
    from core.hardware.sample import procedural_die
    from core.hardware.stage import SimulatedHexapod
    from tests.conftest import small_microscope

    microscope = small_microscope(procedural_die())
    stage = SimulatedHexapod()
    stage.move_to(np.array([20e-6, 0.0, 10e-6, 0.0, 0.0, 0.0]))
    camera = StageCamera(microscope, stage)
    assert (camera.width, camera.height) == (microscope.width, microscope.height)
    grabbed = camera.grab()
    assert np.array_equal(grabbed, microscope.render(stage.pose()))
    assert not np.array_equal(grabbed, microscope.render(np.zeros(6)))


# ----------------------------------------------------------------------------------------
# the texture's reading: OpenCV's warps or a cubic B-spline (Optics.texture_interpolation)
# ----------------------------------------------------------------------------------------

OTHER_READINGS = ("cubic", "lanczos4", "spline")


@pytest.fixture(scope="module")
def read_by(textured):
    """``textured`` with the texture read by each of :data:`OTHER_READINGS` (name -> microscope)."""
    from dataclasses import replace

    from core.hardware.microscope import SimulatedMicroscope

    def microscope(reading):
        optics = replace(textured.config.optics, texture_interpolation=reading)
        return SimulatedMicroscope(textured.die, replace(textured.config, optics=optics), pivot_m=textured.pivot_m)

    return {reading: microscope(reading) for reading in OTHER_READINGS}


def G_swing(m):
    """Peak to peak of G over its mean, a frame in focus over half a pixel of stage x (one texel)."""
    from core.servo.features import gradient_energy

    shifts = np.arange(0.0, 0.5 + 1e-9, 0.05) * m.config.optics.pixel_m
    G = [gradient_energy(m.defocused_albedo(m.die_in_camera(_pose(x=x)))) for x in shifts]
    return np.ptp(G) / np.mean(G)


def test_texture_interpolation_is_one_of_the_readings():
    from core.hardware.microscope import Optics

    assert Optics().texture_interpolation == "linear"
    for reading in OTHER_READINGS:
        assert Optics(texture_interpolation=reading).texture_interpolation == reading
    with pytest.raises(ValueError, match="texture_interpolation must be one of 'linear', 'cubic'"):
        Optics(texture_interpolation="nearest")


@pytest.mark.parametrize("reading", OTHER_READINGS)
def test_every_reading_meets_the_linear_warp_on_the_texels(textured, read_by, reading):
    """A quarter pixel off the home pose in x and y every pixel centre falls on a texel centre
    (2 texels a pixel), where every reading gives the texel itself, margin included; half a
    texel from them (at home) the bilinear warp averages two texels and the others do not."""
    m = read_by[reading]
    quarter = 0.25 * textured.config.optics.pixel_m
    on_texels = textured.die_in_camera(_pose(x=quarter, y=quarter))
    linear, other = textured.sharp_albedo(on_texels, 3), m.sharp_albedo(on_texels, 3)
    assert other.shape == linear.shape == (SMALL_H + 6, SMALL_W + 6)
    assert np.abs(other - linear).max() < 1e-4
    between = textured.die_in_camera(_pose())
    assert np.abs(m.sharp_albedo(between) - textured.sharp_albedo(between)).max() > 0.01


def test_the_spline_takes_the_sub_pixel_phase_out_of_G(textured, read_by):
    """G's swing over one texel: the bilinear warp's low-pass follows the phase, the spline's
    continuous image barely does."""
    linear = G_swing(textured)
    assert linear > 0.01
    assert G_swing(read_by["spline"]) < 0.1 * linear


def test_the_wider_warps_swing_less_than_the_bilinear(textured, read_by):
    """OpenCV's bicubic and Lanczos-4 warps leave less of the phase in G than its bilinear
    one, the 8 x 8 Lanczos kernel less than the 4 x 4 cubic."""
    linear, cubic, lanczos = G_swing(textured), G_swing(read_by["cubic"]), G_swing(read_by["lanczos4"])
    assert cubic < 0.5 * linear
    assert lanczos < 0.5 * cubic
