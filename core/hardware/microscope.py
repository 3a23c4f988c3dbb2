"""Simulated optical microscope: projection, Gaussian defocus, illumination and sensor noise.

The microscope is fixed above the stage (eye-to-hand, paper eq. 4) and looks straight down.
Frames: F is the stage base frame (z up, origin at the top-plate centre at home); the camera
frame c has x_c = x_F, y_c = -y_F, z_c = -z_F (optical axis downwards) and its projection
centre ``projection_distance_m`` above the focal plane. Pixel (i, j) (row, column) maps to
normalised coordinates x = (j - u0)/px, y = (i - v0)/py as in ViSP.

Defocus follows the paper's linear model (eqs. 13-15): each pixel is blurred by a Gaussian
PSF (eq. 14) of standard deviation sigma = m |Z - Z_focus| (pixels) taken from the depth Z of
the die point that pixel sees, so a tilted die blurs unevenly; an in-focus optical blur
``sigma_optics_px`` (diffraction and pixel aperture) adds in quadrature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from core.blur import DOWNSAMPLED_MIN_SIGMA_PX, gaussian_blurs
from core.camera_model import PinholeCamera
from core.geometry import homogeneous, invert, platform_transform
from core.hardware.psf import DiskRenderer
from core.hardware.sample import Die

WARP_FLAGS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos4": cv2.INTER_LANCZOS4}
"""The OpenCV warp of each :attr:`Optics.texture_interpolation` but the spline."""
TEXTURE_READINGS = (*WARP_FLAGS, "spline")


@dataclass(frozen=True)
class Optics:
    """Projection and defocus parameters (SI units; sigma in pixels)."""

    width_px: int = 659
    height_px: int = 494
    """Image size: the paper's 659 x 494 px (Sec. IV-A)."""
    pixel_m: float = 5e-6
    """Object-space pixel size at the focal plane (the FOV is 3.3 mm x 2.5 mm); assumption."""
    projection_distance_m: float = 0.1
    """Projection centre to focal plane: the effective working distance of the perspective model
    (eq. 8's depth Z); assumption."""
    defocus_px_per_m: float = 40e3
    """m of eq. 15: blur sigma grows by 0.04 px per µm of defocus; assumption (the paper gives no value)."""
    focus_offset_m: float = 0.0
    """Focal plane height above the die's top face at stage home (metres, along z_F)."""
    sigma_optics_px: float = 0.6
    """In-focus optical blur (px, diffraction and pixel aperture), added in quadrature to eq. 15's; assumption."""
    per_pixel_small_blur: bool = False
    """Blur every pixel by its own variance below 0.7 px whenever the blur varies, however
    slightly (:meth:`SimulatedMicroscope._small_blur`), instead of one mean blur where that
    changes no pixel by more than :data:`UNEVEN_BLUR_TOLERANCE_GREY`: slower, but over 300k
    pixels a sub-grey blur gradient still tells a tilt, which the focus wobble reads
    (``TrialConfig.focus_wobble``)."""
    background_albedo: float = 0.12
    """Reflectance of what surrounds the die (the anodised top plate); assumption."""
    psf: str = "gaussian"
    """Defocus PSF the frames are rendered with: "gaussian" (eq. 14, the controller's model) or
    "disk" (the geometric blur disk of radius 2 m |dz|, :mod:`core.hardware.psf`)."""
    spherical_aberration_m: float = 0.0
    """Longitudinal spherical aberration (m) of the "disk" PSF: blur above and below focus differ."""
    texture_interpolation: str = "linear"
    """How :meth:`SimulatedMicroscope.sharp_albedo` reads the prefiltered texture at each pixel's
    die point: "linear", OpenCV's bilinear warp, whose low-pass depends on the sub-pixel phase
    (variance t (1 - t) texel^2 at fraction t); "cubic" or "lanczos4", OpenCV's bicubic (4 x 4
    texels) or Lanczos (8 x 8) warp, which depend on it less; or "spline", a cubic B-spline
    through the texels (:func:`scipy.ndimage.map_coordinates`), a continuous image that barely
    does (exploratory, benchmarks/subpixel_focus.py; a frame in focus some 30 times slower). All
    pass through the texels. The mip path of large blurs stays linear."""

    def __post_init__(self) -> None:
        if self.psf not in ("gaussian", "disk"):
            raise ValueError(f"psf must be 'gaussian' or 'disk', not {self.psf!r}")
        if self.texture_interpolation not in TEXTURE_READINGS:
            raise ValueError(
                f"texture_interpolation must be one of {', '.join(map(repr, TEXTURE_READINGS))}, "
                f"not {self.texture_interpolation!r}"
            )

    @property
    def px(self) -> float:
        """Focal length in pixels (ViSP's px = py)."""
        return self.projection_distance_m / self.pixel_m

    @property
    def principal_point(self) -> tuple[float, float]:
        """(u0, v0) in pixels, ViSP's examples' convention W/2, H/2."""
        return self.width_px / 2.0, self.height_px / 2.0


@dataclass(frozen=True)
class Sensor:
    """Basler acA1600-60gm-like sensor (e2v EV76C570, EMVA 1288 data sheet order of magnitude)."""

    full_well_e: float = 10_500.0
    """Full well (electrons): order of magnitude of the Basler acA1600-60gm's EMVA 1288 data sheet."""
    read_noise_e: float = 11.0
    """Read noise (electrons rms): order of magnitude of the same data sheet."""
    exposure_fill: float = 0.8
    """Fraction of the full well reached by albedo 1 at light level 1; assumption."""
    noise_scale: float = 1.0
    """1 = the data-sheet noise, 0 = noiseless images."""

    @property
    def grey_per_e(self) -> float:
        return 255.0 / self.full_well_e


@dataclass(frozen=True)
class MicroscopeConfig:
    optics: Optics = field(default_factory=Optics)
    sensor: Sensor = field(default_factory=Sensor)
    light_level: float = 1.0
    ambient: float = 0.0
    """Stray light as a fraction of full scale, added before the noise."""
    seed: int = 0


def photon_noise_std(grey, grey_per_e: float, read_noise_e: float, scale: float = 1.0):
    """Temporal noise std (grey levels) at a mean grey level by photon transfer (EMVA 1288: shot
    noise plus read noise), with the 8-bit quantisation's 1/12 grey^2; ``scale`` 0 is noiseless."""
    temporal = scale**2 * (np.maximum(grey, 0) * grey_per_e + (read_noise_e * grey_per_e) ** 2)
    return np.sqrt(temporal + 1.0 / 12.0)


NOISE_BANK_SIZE = 1 << 23
_SECOND_DIFFERENCE = np.array([1.0, -2.0, 1.0], np.float32)
UNEVEN_BLUR_TOLERANCE_GREY = 0.25
"""A tilted die is blurred per pixel unless that changes no pixel by more than this (grey
levels): half the 8-bit rounding step, a tenth of the sensor noise at mid grey."""


MIP_MIN_SIGMA_PX = 4 * DOWNSAMPLED_MIN_SIGMA_PX
"""From this blur (px) on, frames are rendered from the texture's mip levels (see
:meth:`SimulatedMicroscope.scene_blurs`)."""
MIP_LEVELS = 8
"""Mip levels kept: texels up to 256 of the original; at 2 texels per px the grids reach a
downsampling of 512 (sigma < 2560 px), and larger blurs keep that grid."""


def blur_margin_px(sigma_px: float) -> int:
    """Scene pixels needed beyond the view's edge to blur it by ``sigma_px``: the Gaussian's
    4 sigma support, and 1 px for the 3-tap small-blur kernels."""
    return int(math.ceil(4.0 * sigma_px)) + 1 if sigma_px > 1e-4 else 0


def _noise_bank(seed: int) -> NDArray[np.float32]:
    return np.random.Generator(np.random.SFC64(seed)).standard_normal(NOISE_BANK_SIZE, dtype=np.float32)


def mip_levels(
    texture: NDArray[np.float32], texels_per_px: float, background: float, levels: int = MIP_LEVELS
) -> list[NDArray[np.float32] | None] | None:
    """Area-averaged copies of the texture, texel 2^k of the original at index k (k >= 1;
    the texture padded with background to a multiple of 2^levels so every level halves
    exactly), or None where the pixel is not 2, 4, 8 ... texels."""
    if texels_per_px < 2 or not math.log2(texels_per_px).is_integer():
        return None
    step = 2**levels
    h, w = texture.shape
    padded = np.full((-(-h // step) * step, -(-w // step) * step), background, np.float32)
    padded[:h, :w] = texture
    mips: list[NDArray[np.float32] | None] = [None]
    level = padded
    for _ in range(levels):
        level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
        mips.append(level)
    return mips


SPLINE_PAD_TEXELS = 8
"""Background texels around the texture before its B-spline coefficients are computed: the
cubic's reach and its prefilter's decay, so the die's edge meets the background as it does
under the linear warp."""


def spline_coefficients(texture: NDArray[np.float32], background: float) -> NDArray[np.float32]:
    """Cubic B-spline coefficients of ``texture`` padded by :data:`SPLINE_PAD_TEXELS` of
    ``background`` (texel (r, c) is coefficient (r + pad, c + pad))."""
    padded = np.pad(texture, SPLINE_PAD_TEXELS, constant_values=background)
    return ndimage.spline_filter(padded, order=3, output=np.float32, mode="mirror")


def spline_albedo(
    coefficients: NDArray[np.float32], texture_from_grid: NDArray[np.float64], size: tuple[int, int]
) -> NDArray[np.float32]:
    """The texture's cubic B-spline (:func:`spline_coefficients`) at each pixel's texture point,
    ``texture_from_grid`` the homography from the grid's (u, v) to texture (column, row), on a
    grid of ``size`` = (w, h)."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w]
    p = texture_from_grid @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    rows, cols = (p[i] / p[2] + SPLINE_PAD_TEXELS for i in (1, 0))
    out = ndimage.map_coordinates(coefficients, [rows, cols], order=3, prefilter=False, mode="nearest")
    return out.reshape(h, w).astype(np.float32)


def prefiltered_texture(die: Die, o: Optics) -> NDArray[np.float32]:
    sigma_tex = o.sigma_optics_px * o.pixel_m / die.texel_m
    return cv2.GaussianBlur(
        np.ascontiguousarray(die.albedo, np.float32), (0, 0), sigma_tex, borderType=cv2.BORDER_REFLECT
    )


class SimulatedMicroscope:
    """Renders the die carried by the stage: pose in, 8-bit grey image out.

    :class:`StageCamera` makes it a :class:`core.servo.devices.Camera`; its ``light_level`` is
    the scene's light. It knows nothing of control. ``pivot_m`` is the stage's pivot
    (m, in F), by default the top face of the paper's 0.5 mm die.
    """

    def __init__(self, die: Die, config: MicroscopeConfig = MicroscopeConfig(), pivot_m=(0.0, 0.0, 0.5e-3)):
        self.config = config
        self.die = die
        self.light_level = config.light_level
        self.ambient = config.ambient
        self.noise_scale = config.sensor.noise_scale
        self.pivot_m = np.asarray(pivot_m, float)
        o = config.optics
        self.width, self.height = o.width_px, o.height_px
        self._texture = prefiltered_texture(die, o)
        self._texels_per_px = o.pixel_m / die.texel_m
        self._mips = mip_levels(self._texture, self._texels_per_px, o.background_albedo)
        self._spline = (
            spline_coefficients(self._texture, o.background_albedo) if o.texture_interpolation == "spline" else None
        )
        lap = cv2.Laplacian(self._texture, cv2.CV_32F, ksize=1, borderType=cv2.BORDER_REFLECT)
        self._max_laplacian = float(np.max(np.abs(lap))) * self._texels_per_px**2
        """Largest |Laplacian| of the sharp albedo in pixel units (albedo per px^2)."""
        px, py = die.pitch_m
        rows, cols = die.shape
        # Die-plane metres -> texture (column, row), texel centres at integers (Die's convention).
        self._texture_from_die = np.array(
            [[1 / px, 0.0, cols / 2 - 0.5], [0.0, -1 / py, rows / 2 - 0.5], [0.0, 0.0, 1.0]]
        )
        self._bank = _noise_bank(config.seed)
        self.reseed(config.seed)
        # Camera pose in F: above the focal plane, optical axis down.
        focus_z = die.spec.thickness_m + o.focus_offset_m
        self.T_Fc = homogeneous(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, focus_z + o.projection_distance_m]))
        self.T_cF = invert(self.T_Fc)
        self.focus_depth_m = o.projection_distance_m
        """Z_focus: depth (m, along the optical axis) of the focal plane; the focus knob."""
        self.T_PD = homogeneous(np.eye(3), np.array([0.0, 0.0, die.spec.thickness_m]))
        u0, v0 = o.principal_point
        self.camera_model = PinholeCamera(o.px, o.px, u0, v0, o.width_px, o.height_px)
        self.K = self.camera_model.K
        grid_u, grid_v = np.meshgrid(np.linspace(0, o.width_px - 1, 17), np.linspace(0, o.height_px - 1, 13))
        self._grid = np.stack([grid_u.ravel(), grid_v.ravel()], axis=1)
        self._disk = DiskRenderer(self, o.defocus_px_per_m, o.spherical_aberration_m) if o.psf == "disk" else None

    # -- geometry ------------------------------------------------------------------------
    def die_in_camera(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """T_cD: die top-face frame in the camera frame for stage pose ``q`` (m, rad)."""
        return self.T_cF @ platform_transform(np.asarray(q, float), self.pivot_m) @ self.T_PD

    def image_from_die(self, T_cD: NDArray[np.float64]) -> NDArray[np.float64]:
        """Homography from die-plane metres (a, b) to pixels (u, v)."""
        return self.camera_model.homography(T_cD)

    def depth(self, T_cD: NDArray[np.float64], uv: NDArray[np.float64]) -> NDArray[np.float64]:
        """Depth Z (m, along the optical axis) of the die point seen at pixels ``uv`` (N x 2)."""
        return self.camera_model.plane_depth(T_cD, uv)

    def defocus_sigma(self, T_cD: NDArray[np.float64], uv: NDArray[np.float64]) -> NDArray[np.float64]:
        """Defocus blur sigma = m |Z - Z_focus| (eq. 15) in pixels at pixels ``uv``."""
        o = self.config.optics
        return o.defocus_px_per_m * np.abs(self.depth(T_cD, uv) - self.focus_depth_m)

    def focus_at(self, q: NDArray[np.float64]) -> None:
        """Turn the focus onto the die point on the optical axis at stage pose ``q``, as the
        paper does before recording the desired image (Sec. IV-B)."""
        self.focus_depth_m = self.view_centre_depth(q)

    def view_centre_depth(self, q: NDArray[np.float64]) -> float:
        """Depth (m) of the die point seen at the principal point at stage pose ``q``."""
        return self.camera_model.centre_depth(self.die_in_camera(q))

    def view_depth_spread_m(self, q: NDArray[np.float64]) -> float:
        """Largest |Z - Z_centre| (m) over the view's corners at stage pose ``q``: 0 for a level
        die, theta h for one tilted by theta (h the view's half extent across the tilt axis).
        Times m it is the corners' blur (eq. 15) with the focus at the view centre."""
        return self.camera_model.depth_spread_m(self.die_in_camera(q))

    def die_covers_view(self, q: NDArray[np.float64]) -> bool:
        """True when every image corner sees the die's top face."""
        s = self.die.spec
        return self.camera_model.rectangle_covers_view(self.die_in_camera(q), s.width_m, s.height_m)

    # -- image formation -----------------------------------------------------------------
    def sharp_albedo(self, T_cD: NDArray[np.float64], margin_px: int = 0) -> NDArray[np.float32]:
        """In-focus reflectance seen by each pixel (perspective warp of the texture), with
        ``margin_px`` more pixels of the scene on every side of the view."""
        o = self.config.optics
        shift = np.array([[1.0, 0.0, -margin_px], [0.0, 1.0, -margin_px], [0.0, 0.0, 1.0]])
        size = (o.width_px + 2 * margin_px, o.height_px + 2 * margin_px)
        if self._spline is not None:
            return spline_albedo(self._spline, self._texture_from_view(T_cD) @ shift, size)
        return cv2.warpPerspective(
            self._texture,
            self._texture_from_view(T_cD) @ shift,
            size,
            flags=WARP_FLAGS[o.texture_interpolation] | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=o.background_albedo,
        )

    def _texture_from_view(self, T_cD: NDArray[np.float64]) -> NDArray[np.float64]:
        """Homography from view pixels (u, v) to texture (column, row) for die pose ``T_cD``."""
        return self._texture_from_die @ np.linalg.inv(self.image_from_die(T_cD))

    def defocused_albedo(self, T_cD: NDArray[np.float64]) -> NDArray[np.float32]:
        """Sharp albedo blurred per pixel by sigma(Z) (eqs. 13-15), by variance interpolation.

        The scene is blurred beyond the view's edge and cropped (:meth:`scene_blurs`), as a lens
        blurs the light from outside the field into the edge pixels: mirroring the view at its
        edge instead biases the image scale a blurred frame seems to have.
        """
        if self._disk is not None:  # the geometric PSF instead of eq. 14's Gaussian
            return self._disk.defocused_albedo(T_cD)
        # The grid, not just the corners: the focal plane may cross the view of a tilted die.
        s_grid = self.defocus_sigma(T_cD, self._grid)
        lo, hi = float(s_grid.min()), float(s_grid.max())
        if self.config.optics.per_pixel_small_blur and lo < hi < 0.7:
            return self._small_blur(T_cD, (s_grid.reshape(13, 17) ** 2).astype(np.float32))
        if hi**2 - lo**2 < 1e-3 * max(1.0, hi**2) or self._uneven_blur_grey(lo, hi) < UNEVEN_BLUR_TOLERANCE_GREY:
            return self.scene_blurs(T_cD, [0.5 * (lo + hi)])[0]
        var_grid = s_grid.reshape(13, 17).astype(np.float32) ** 2
        if hi < 0.7:
            # Small blur is linear in the variance v: I * f = I + (v / 2) Laplacian(I) + O(v^2).
            sharp = self.sharp_albedo(T_cD, 1)
            lap = cv2.Laplacian(sharp, cv2.CV_32F, ksize=1)[1:-1, 1:-1]
            return cv2.add(sharp[1:-1, 1:-1], cv2.multiply(self._pixel_map(0.5 * var_grid), lap))
        var_map = self._pixel_map(var_grid)
        levels = self._sigma_levels(lo, hi)
        stack = self.scene_blurs(T_cD, levels)
        out = stack[0]
        for k in range(1, len(levels)):
            v0, v1 = levels[k - 1] ** 2, levels[k] ** 2
            w = cv2.min(cv2.max(cv2.multiply(cv2.subtract(var_map, v0), 1.0 / (v1 - v0)), 0.0), 1.0)
            out = cv2.add(out, cv2.multiply(w, cv2.subtract(stack[k], stack[k - 1])))
        return out

    def scene_blurs(self, T_cD: NDArray[np.float64], sigmas_px: list[float]) -> list[NDArray[np.float32]]:
        """The view of the die at pose ``T_cD`` blurred by each Gaussian sigma (eq. 14, px).

        Below :data:`MIP_MIN_SIGMA_PX` the scene is warped :func:`blur_margin_px` beyond the
        view's edge at full resolution, blurred (:func:`core.blur.gaussian_blurs`) and
        cropped. From there on it is warped on a grid a quarter of the blur's downsampling
        factor f fine, from the texture's mip level of that pitch, area-downsampled to f,
        blurred there and upsampled onto the view: much cheaper at large defocus, and closer
        to the exact Gaussian than the full-resolution path (which averages no texels).
        """
        mip = [self._mips is not None and s >= MIP_MIN_SIGMA_PX for s in sigmas_px]
        direct = [s for s, use_mip in zip(sigmas_px, mip) if not use_mip]
        if direct:
            margin = blur_margin_px(max(direct))
            view = (slice(margin, margin + self.height), slice(margin, margin + self.width))
            blurred = iter(gaussian_blurs(self.sharp_albedo(T_cD, margin), direct))
        large = [s for s, use_mip in zip(sigmas_px, mip) if use_mip]
        if large:  # one grid for them all, at the downsampling the smallest of them allows
            assert self._mips is not None  # large is empty without mips
            f = 2 ** int(math.floor(math.log2(min(large) / DOWNSAMPLED_MIN_SIGMA_PX)))
            f = min(f, int(4 * 2 ** (len(self._mips) - 1) / self._texels_per_px))  # the coarsest mip's pitch
            coarse, grid_margin = self.mip_grid(T_cD, f, blur_margin_px(max(large)))
        return [
            self._mip_blur(coarse, f, grid_margin, s) if use_mip else next(blurred)[view]
            for s, use_mip in zip(sigmas_px, mip)
        ]

    def mip_grid(self, T_cD: NDArray[np.float64], f: int, reach_px: int) -> tuple[NDArray[np.float32], int]:
        """The scene on a grid of pitch f px reaching ``reach_px`` beyond the view (rounded
        up to whole cells: the margin returned), area-averaged from a grid 4x finer warped
        from the texture's mip level of that pitch."""
        assert self._mips is not None  # called only where the texture has mips
        pitch = f // 4
        margin = -(-(reach_px + 2 * f) // f) * f
        gw, gh = (4 * -(-(n + 2 * margin) // f) for n in (self.width, self.height))
        # grid pixel j's centre sits at view coordinate pitch j + (pitch - 1) / 2 - margin
        grid_to_view = np.array(
            [[pitch, 0.0, (pitch - 1) / 2 - margin], [0.0, pitch, (pitch - 1) / 2 - margin], [0.0, 0.0, 1.0]]
        )
        k = int(round(math.log2(pitch * self._texels_per_px)))
        s = 2.0**k  # mip texel i's centre sits at full texel (i + 0.5) s - 0.5
        level_from_texture = np.array([[1 / s, 0.0, 0.5 / s - 0.5], [0.0, 1 / s, 0.5 / s - 0.5], [0.0, 0.0, 1.0]])
        fine = cv2.warpPerspective(
            self._mips[k],
            level_from_texture @ self._texture_from_view(T_cD) @ grid_to_view,
            (gw, gh),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=self.config.optics.background_albedo,
        )
        return cv2.resize(fine, (gw // 4, gh // 4), interpolation=cv2.INTER_AREA), margin

    def _mip_blur(self, coarse: NDArray[np.float32], f: int, margin: int, sigma_px: float) -> NDArray[np.float32]:
        """The view blurred by ``sigma_px`` from a :meth:`mip_grid` grid of pitch ``f``."""
        # The area steps and the bilinear upsampling add f^2 / 4 px^2 of variance, as in gaussian_blur.
        coarse = cv2.GaussianBlur(coarse, (0, 0), math.sqrt((sigma_px / f) ** 2 - 0.25), borderType=cv2.BORDER_REFLECT)
        return self.grid_to_view(coarse, f, margin)

    def grid_to_view(self, coarse: NDArray[np.float32], f: int, margin: int) -> NDArray[np.float32]:
        """The view upsampled bilinearly from a :meth:`mip_grid` grid of pitch ``f``."""
        # coarse pixel c's centre sits at view coordinate f c + (f - 1) / 2 - margin
        c = (margin - (f - 1) / 2) / f
        return cv2.warpAffine(
            coarse,
            np.array([[1 / f, 0.0, c], [0.0, 1 / f, c]]),
            (self.width, self.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )

    def mip_downsampling_limit(self) -> int:
        """The largest grid pitch f :meth:`mip_grid` serves (the coarsest mip's), 0 without mips."""
        return 0 if self._mips is None else int(4 * 2 ** (len(self._mips) - 1) / self._texels_per_px)

    def _small_blur(self, T_cD: NDArray[np.float64], var_grid: NDArray[np.float32]) -> NDArray[np.float32]:
        """The view blurred per pixel by variance v < 0.49 px^2 (from the 13 x 17 grid): the
        3-tap kernel (a, 1 - 2a, a), a = v / 2, of :func:`core.blur.gaussian_blur` in x and y,
        I + a (Dxx + Dyy) I + a^2 Dxx Dyy I with a per pixel, so a uniform v gives that blur."""
        sharp = self.sharp_albedo(T_cD, 1)
        inner = (slice(1, -1), slice(1, -1))
        lap = cv2.Laplacian(sharp, cv2.CV_32F, ksize=1)[inner]  # Dxx + Dyy
        dxxyy = cv2.sepFilter2D(sharp, cv2.CV_32F, _SECOND_DIFFERENCE, _SECOND_DIFFERENCE)[inner]
        out = self._pixel_map(0.5 * var_grid)  # a, then in place: sharp + a (lap + a dxxyy)
        a = out.copy()
        out *= dxxyy
        out += lap
        out *= a
        out += sharp[inner]
        return out

    def _uneven_blur_grey(self, lo: float, hi: float) -> float:
        """Bound on the grey-level change that blurring per pixel (sigma from ``lo`` to ``hi``)
        makes over one mean blur: below 0.7 px, I * f = I + (v / 2) Laplacian(I), so a pixel
        moves by at most (hi^2 - lo^2) / 4 x max|Laplacian| in albedo, times the full scale."""
        if hi >= 0.7:
            return math.inf
        full_scale = self._electrons_per_albedo() * self.config.sensor.grey_per_e
        return 0.25 * (hi**2 - lo**2) * self._max_laplacian * full_scale

    def _electrons_per_albedo(self) -> float:
        """Signal electrons of albedo 1 at the current light level."""
        s = self.config.sensor
        return self.light_level * s.exposure_fill * s.full_well_e

    def _pixel_map(self, grid: NDArray[np.float32]) -> NDArray[np.float32]:
        """Bilinear upsampling of a 13 x 17 grid of per-pixel values to the full frame."""
        return cv2.resize(grid, (self.width, self.height), interpolation=cv2.INTER_LINEAR)

    @staticmethod
    def _sigma_levels(lo: float, hi: float) -> list[float]:
        levels = [lo]
        while levels[-1] < hi:
            s = levels[-1]
            levels.append(min(hi, s + max(0.35, 0.2 * s)))
        return levels

    def expose(self, albedo: NDArray[np.float32]) -> NDArray[np.uint8]:
        """Light, shot + read noise and 8-bit quantisation of a reflectance image."""
        sensor = self.config.sensor
        gain = self._electrons_per_albedo()
        ambient_e = self.ambient * sensor.full_well_e
        grey = float(sensor.grey_per_e)
        if self.noise_scale > 0:
            n = albedo.size
            start = int(self._rng.integers(0, NOISE_BANK_SIZE - n))
            sign = 1.0 if self._rng.random() < 0.5 else -1.0
            # Electron noise std sqrt(electrons + read^2), drawn straight in grey levels.
            std = cv2.sqrt(cv2.addWeighted(albedo, gain, albedo, 0.0, ambient_e + sensor.read_noise_e**2))
            noise = cv2.multiply(
                std, self._bank[start : start + n].reshape(albedo.shape), scale=self.noise_scale * sign * grey
            )
        else:
            noise = np.zeros_like(albedo)
        # Signal plus noise in grey levels, rounded and saturated to 8 bits in one pass.
        return cv2.addWeighted(albedo, gain * grey, noise, 1.0, ambient_e * grey, dtype=cv2.CV_8U)

    def render(self, q: NDArray[np.float64]) -> NDArray[np.uint8]:
        """One call: stage pose (m, rad) in, 659x494 uint8 image out."""
        return self.expose(self.defocused_albedo(self.die_in_camera(q)))

    def render_frames(self, q: NDArray[np.float64], n: int) -> list[NDArray[np.uint8]]:
        """``n`` frames at one stage pose, as ``n`` calls of :meth:`render` give them (the same
        noise draws in the same order), the scene defocused once."""
        albedo = self.defocused_albedo(self.die_in_camera(q))
        return [self.expose(albedo) for _ in range(n)]

    def noise_std_grey(self, grey: NDArray) -> NDArray:
        """Expected noise std (grey levels) at a mean grey level: photon transfer plus 8-bit quantisation."""
        s = self.config.sensor
        return photon_noise_std(grey, s.grey_per_e, s.read_noise_e, self.noise_scale)

    def reseed(self, seed: int) -> None:
        """Restart the per-frame noise draws (which part of the noise bank, which sign) from ``seed``."""
        self._rng = np.random.Generator(np.random.PCG64(seed))


class StageCamera:
    """Adapter: a :class:`core.servo.devices.Camera` whose image follows a stage's reported pose."""

    def __init__(self, microscope: SimulatedMicroscope, stage):
        self.microscope, self.stage = microscope, stage
        self.width, self.height = microscope.width, microscope.height

    def grab(self) -> NDArray[np.uint8]:
        return self.microscope.render(self.stage.pose())

    def grab_frames(self, n: int) -> list[NDArray[np.uint8]]:
        """``n`` frames in a row, as ``n`` grabs give them (the scene defocused once)."""
        return self.microscope.render_frames(self.stage.pose(), n)
