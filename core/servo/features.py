"""Visual features: image intensity (eqs. 6-12) and gradient energy with its defocus Jacobian (eqs. 13-26).

A feature knows its error and its interaction matrix and nothing of the control law.

Image gradient: ViSP's 7-tap antisymmetric derivative filter (``vpImageFilter::derivativeFilterX``),
gu(i, j) = (2047 (I[i, j+1] - I[i, j-1]) + 913 (I[i, j+2] - I[i, j-2]) + 112 (I[i, j+3] - I[i, j-3])) / 8418,
in grey levels per pixel, applied along one axis without smoothing; features use the pixels
at least ``border`` = 10 from every edge, row-major, as ``vpFeatureLuminance`` does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from core.blur import gaussian_blur

DERIVATIVE_TAPS = np.array([-112.0, -913.0, -2047.0, 0.0, 2047.0, 913.0, 112.0], np.float32) / 8418.0
"""Correlation kernel of the 7-tap derivative filter (unit gain on a linear ramp)."""
DERIVATIVE_NOISE_GAIN = float(2.0 * np.sum(DERIVATIVE_TAPS.astype(np.float64) ** 2))
"""E[g] added by white noise of unit variance: g = gu^2 + gv^2 (eq. 16)."""
_ONE = np.ones(1, np.float32)

InteractionMode = Literal["desired", "current", "mean"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (ViSP's px, py, u0, v0) and the constant depth Z (m) of eq. 8."""

    px: float
    py: float
    u0: float
    v0: float
    depth_m: float


def image_gradient(image: NDArray) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(gu, gv) in grey levels per pixel with ViSP's 7-tap filter; positive towards larger j / i."""
    gu = cv2.sepFilter2D(image, cv2.CV_32F, DERIVATIVE_TAPS, _ONE, borderType=cv2.BORDER_REFLECT)
    gv = cv2.sepFilter2D(image, cv2.CV_32F, _ONE, DERIVATIVE_TAPS, borderType=cv2.BORDER_REFLECT)
    return gu, gv


def crop(a: NDArray, border: int) -> NDArray:
    return a[border : a.shape[0] - border, border : a.shape[1] - border]


def feature_gradient(image: NDArray, border: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``image_gradient(image)`` cropped by ``border``, filtering only the pixels the crop needs."""
    r = len(DERIVATIVE_TAPS) // 2
    if border < r:
        gu, gv = image_gradient(image)
        return crop(gu, border), crop(gv, border)
    # At least r pixels in from the edge the filter never reaches the extrapolated border.
    gu, gv = image_gradient(crop(image, border - r))
    return crop(gu, r), crop(gv, r)


def gradient_energy(image: NDArray, border: int = 10) -> float:
    """G per pixel: the mean over feature pixels of g = ||grad I||^2 (eqs. 16-17, divided by N)."""
    gu, gv = feature_gradient(image, border)
    return (cv2.norm(gu, cv2.NORM_L2SQR) + cv2.norm(gv, cv2.NORM_L2SQR)) / gu.size


def luminance_interaction(
    gu: NDArray, gv: NDArray, k: Intrinsics, border: int = 10, cropped: bool = False
) -> NDArray[np.float32]:
    """L_I = -grad(I) L_x (eqs. 8-12) for every feature pixel, columns (vx, vy, vz, wx, wy, wz).

    Row order is ViSP's (i outer, j inner). The vz column is included for the intensity-only
    baseline; the hybrid law drops it. ``cropped``: ``gu``, ``gv`` are the feature pixels'
    gradients already (as :func:`feature_gradient` gives them), not full-frame ones.
    """
    if not cropped:
        gu, gv = crop(gu, border), crop(gv, border)
    h, w = gu.shape
    x = ((np.arange(border, border + w, dtype=np.float64) - k.u0) / k.px).astype(np.float32)[None, :]
    y = ((np.arange(border, border + h, dtype=np.float64) - k.v0) / k.py).astype(np.float32)[:, None]
    Ix = gu * np.float32(k.px)
    Iy = gv * np.float32(k.py)
    inv_z = np.float32(1.0 / k.depth_m)
    L = np.empty((6, h, w), np.float32)
    L[0] = Ix * inv_z
    L[1] = Iy * inv_z
    L[2] = -(x * Ix + y * Iy) * inv_z
    L[3] = -x * y * Ix - (1 + y * y) * Iy
    L[4] = (1 + x * x) * Ix + x * y * Iy
    L[5] = x * Iy - y * Ix
    return L.reshape(6, h * w).T


@dataclass(frozen=True)
class DefocusPlane:
    """A planar reference scene whose defocus the photometric feature models (eqs. 13-15):
    the plane n . P = c in the camera frame (unit normal n, offset c in m), the focal plane's
    depth (m) and m of eq. 15 (px of blur per m of defocus)."""

    normal_c: tuple[float, float, float]
    offset_m: float
    focus_depth_m: float
    m_px_per_m: float


def plane_depth_rates(
    plane: DefocusPlane, k: Intrinsics, border: int, shape: tuple[int, int]
) -> tuple[NDArray, NDArray]:
    """(Z - Z_focus, dZ/dt per twist) at each feature pixel of ``shape`` (full frame).

    Z = c / (n . x~) is the depth of the plane point seen at x~ = (x, y, 1). Under the camera
    twist (v, w) of eq. 8's convention (the camera moves, the scene is still) the plane moves
    by n' = -w x n, c' = -n . v, so at a fixed pixel Z' = -Z n.v / c + (Z^2 / c) (n x x~) . w.
    Returns the offsets (N, m) and the rates (N x 6, m per unit twist), rows as L_I's.
    """
    h, w = shape[0] - 2 * border, shape[1] - 2 * border
    x = (np.arange(border, border + w) - k.u0) / k.px
    y = (np.arange(border, border + h) - k.v0) / k.py
    X, Y = np.meshgrid(x, y)
    n, c = np.asarray(plane.normal_c, float), float(plane.offset_m)
    Z = c / (n[0] * X + n[1] * Y + n[2])
    rates = np.empty((h, w, 6))
    rates[..., :3] = (-Z / c)[..., None] * n
    Z2c = Z * Z / c
    rates[..., 3] = Z2c * (n[1] - n[2] * Y)
    rates[..., 4] = Z2c * (n[2] * X - n[0])
    rates[..., 5] = Z2c * (n[0] * Y - n[1] * X)
    return (Z - plane.focus_depth_m).ravel(), rates.reshape(-1, 6)


def defocus_laplacian(reference: NDArray, m_px_per_m: float, border: int) -> NDArray[np.float64]:
    """m^2 Laplacian(I) per feature pixel (grey per m^2 of defocus variance): by the heat equation
    dI / d(sigma^2 / 2) = Laplacian(I) of a Gaussian blur and eq. 15's sigma = m |Z - Z_f|,
    dI/dZ = m^2 (Z - Z_f) Laplacian(I) (the optics' own blur adds to sigma^2 in quadrature).

    The Laplacian is the 5-point stencil, in float64: the 7-tap derivative filter applied twice
    passes 2 % of it at w = 2 rad/px, and on the die's pixel-scale texture the image then
    changed 2.6x as fast with z as modelled, which the LM law's lam dt = 0.8 overshoots.
    """
    laplacian = cv2.Laplacian(np.asarray(reference, np.float64), cv2.CV_64F, ksize=1, borderType=cv2.BORDER_REFLECT)
    return m_px_per_m**2 * crop(laplacian, border).ravel()


def defocus_interaction(reference: NDArray, plane: DefocusPlane, k: Intrinsics, border: int) -> NDArray[np.float32]:
    """The intensity change the defocus of a planar scene adds to L_I (N x 6, our addition):
    m^2 (Z - Z_f) Laplacian(I) dZ/dt per pixel (:func:`defocus_laplacian`, :func:`plane_depth_rates`).
    Zero where the reference is in focus (a level target): there defocus changes I only at
    second order and G (eq. 16) measures it instead."""
    offset, rates = plane_depth_rates(plane, k, border, reference.shape)
    a = defocus_laplacian(reference, plane.m_px_per_m, border) * offset
    return (a[:, None] * rates).astype(np.float32)


def gram(L: NDArray[np.float32], block_rows: int = 4096) -> NDArray[np.float64]:
    """L^T L in float64, accumulated over row blocks small enough to stay in cache."""
    out = np.zeros((L.shape[1], L.shape[1]))
    for start in range(0, L.shape[0], block_rows):
        b = L[start : start + block_rows].astype(np.float64)
        out += b.T @ b
    return out


def _eq12_polynomials(k: Intrinsics) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eq. 12 as polynomials: column c of L_I is gu P[c](x, y) + gv Q[c](x, y).

    P[c, q, p] is the coefficient of y^q x^p; the intrinsics' px, py, 1/Z are folded in.
    """
    P, Q = np.zeros((6, 3, 3)), np.zeros((6, 3, 3))
    inv_z = 1.0 / k.depth_m
    P[0, 0, 0] = Q[1, 0, 0] = inv_z
    P[2, 0, 1], Q[2, 1, 0] = -inv_z, -inv_z
    P[3, 1, 1], Q[3, 0, 0], Q[3, 2, 0] = -1.0, -1.0, -1.0
    P[4, 0, 0], P[4, 0, 2], Q[4, 1, 1] = 1.0, 1.0, 1.0
    P[5, 1, 0], Q[5, 0, 1] = -1.0, 1.0
    return P * k.px, Q * k.py


def _monomials(k: Intrinsics, border: int, shape: tuple[int, int], degree: int) -> tuple[NDArray, NDArray]:
    """(y^q per feature row, x^p per feature column) for q, p <= ``degree``, in float64."""
    h, w = shape
    y = (np.arange(border, border + h) - k.v0) / k.py
    x = (np.arange(border, border + w) - k.u0) / k.px
    return np.vander(y, degree + 1, increasing=True), np.vander(x, degree + 1, increasing=True)


def _moments(f: NDArray[np.float32], Y: NDArray, X: NDArray) -> NDArray[np.float64]:
    """M[q, p] = sum over pixels of y^q x^p f (x per column, y per row)."""
    return Y.T @ (f @ X.astype(f.dtype, copy=False))


def _gradient_product_moments(
    gu: NDArray[np.float32], gv: NDArray[np.float32], Y: NDArray, X: NDArray, block_rows: int = 32
) -> NDArray[np.float64]:
    """The moments of gu^2, gu gv and gv^2 (3 x q x p), in float64.

    A few rows at a time, in buffers reused across blocks: they stay in cache, and large
    temporaries would be page-faulted in afresh on every rebuild.
    """
    h, w = gu.shape
    M = np.zeros((3, Y.shape[1], X.shape[1]))
    uv, f = np.empty((2, block_rows, w)), np.empty((3, block_rows, w))
    for r in range(0, h, block_rows):
        n = min(block_rows, h - r)
        u, v, fn = uv[0, :n], uv[1, :n], f[:, :n]
        u[...], v[...] = gu[r : r + n], gv[r : r + n]
        np.multiply(u, u, out=fn[0])
        np.multiply(u, v, out=fn[1])
        np.multiply(v, v, out=fn[2])
        M += np.matmul(Y[r : r + n].T, np.matmul(fn, X))
    return M


class LuminanceMoments:
    """L^T L and L^T e of eq. 12's L_I from the gradient alone, without forming the N x 6 L_I.

    Every column of L_I is gu P(x, y) + gv Q(x, y) with x constant along image columns and
    y along rows, so both products reduce to moments sum(y^q x^p f) of a few images f, one
    matrix product each. ``gu``, ``gv``: the feature pixels' gradient (grey levels per pixel).
    """

    def __init__(self, gu: NDArray[np.float32], gv: NDArray[np.float32], k: Intrinsics, border: int):
        self.gu, self.gv = np.ascontiguousarray(gu), np.ascontiguousarray(gv)
        P, Q = _eq12_polynomials(k)
        self._P, self._Q = P.reshape(6, 9), Q.reshape(6, 9)
        self._Y, self._X = _monomials(k, border, self.gu.shape, 2)
        M = _gradient_product_moments(self.gu, self.gv, *_monomials(k, border, self.gu.shape, 4))
        # Products of two degree-2 polynomials: (q, p) x (q', p') -> moment (q + q', p + p').
        q, p = np.divmod(np.arange(9), 3)
        uu, uv, vv = M[:, q[:, None] + q[None, :], p[:, None] + p[None, :]]
        P, Q = self._P, self._Q
        cross = P @ uv @ Q.T
        self.LtL = P @ uu @ P.T + cross + cross.T + Q @ vv @ Q.T
        """L^T L (6 x 6, float64)."""

    def Lte(self, e: NDArray[np.float32]) -> NDArray[np.float64]:
        """L^T e for an error ``e`` over the feature pixels (row-major)."""
        e = e.reshape(self.gu.shape)
        Mu = _moments(cv2.multiply(e, self.gu), self._Y, self._X)
        Mv = _moments(cv2.multiply(e, self.gv), self._Y, self._X)
        return self._P @ Mu.ravel() + self._Q @ Mv.ravel()


def _saturated(image: NDArray) -> bool:
    """Any pixel at (or above) the 8-bit full scale?"""
    return float(cv2.minMaxLoc(image)[1]) >= 255.0


COARSE_FACTOR = 8
"""Downsampling of the coarse registration (:meth:`PhotometricFeature.coarse_registration`): its
resolution in px."""


@dataclass(frozen=True)
class CoarseMatch:
    """The peak of :func:`coarse_match` and the correlation at a candidate shift (px)."""

    du: float
    dv: float
    score: float
    """Zero-mean normalised cross-correlation at the peak, -1..1."""
    candidate_score: float
    """The same at the candidate shift (rounded to the grid; -1 outside the searched range)."""


def coarse_match(
    current: NDArray, reference: NDArray, candidate: tuple[float, float] = (0.0, 0.0), max_fraction: float = 0.45
) -> CoarseMatch:
    """The integer shift with current(v, u) ~ reference(v + dv, u + du) at the peak of the
    zero-mean normalised cross-correlation over the two images' overlap, for shifts up to
    ``max_fraction`` of each side, and the correlation at ``candidate`` (du, dv).

    The overlap's window sums (of each image, its square and the cross term) come from
    zero-padded FFTs, so the whole search costs a few FFTs of twice the size. Whitened phase
    correlation, tried first, failed on blurred frames (the README's basin).
    """
    c = np.asarray(current, np.float64)
    r = np.asarray(reference, np.float64)
    if c.shape != r.shape or c.ndim != 2:
        raise ValueError("coarse registration needs two 2-D images of one shape")
    h, w = c.shape
    size = (2 * h, 2 * w)
    spectrum = lambda a: np.fft.rfft2(a, size)  # noqa: E731
    ones = spectrum(np.ones_like(c))
    Fc, Fr = spectrum(c), spectrum(r)

    def window_sum(A, B):  # sum over x of a(x) b(x + s), for every shift s
        return np.fft.irfft2(np.conj(A) * B, size)

    n = np.maximum(np.rint(window_sum(ones, ones)), 1.0)
    s_c, s_r = window_sum(Fc, ones), window_sum(ones, Fr)
    var_c = window_sum(spectrum(c * c), ones) - s_c**2 / n
    var_r = window_sum(ones, spectrum(r * r)) - s_r**2 / n
    ncc = (window_sum(Fc, Fr) - s_c * s_r / n) / np.sqrt(np.maximum(var_c * var_r, 1e-12))
    dv = np.fft.fftfreq(size[0], 1.0 / size[0])[:, None]
    du = np.fft.fftfreq(size[1], 1.0 / size[1])[None, :]
    ncc = np.where((np.abs(dv) <= max_fraction * h) & (np.abs(du) <= max_fraction * w), ncc, -np.inf)
    i, j = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
    cu, cv = int(round(candidate[0])), int(round(candidate[1]))
    at_candidate = float(ncc[cv % size[0], cu % size[1]]) if abs(cu) < w and abs(cv) < h else -np.inf
    return CoarseMatch(float(du[0, j]), float(dv[i, 0]), float(ncc[i, j]), max(at_candidate, -1.0))


class PhotometricFeature:
    """Image intensity feature s = I (eq. 6): error e_I = I - I* and interaction matrix L_I (eq. 12).

    ``mode`` picks the image whose gradient builds L_I: the desired one (computed once, as in
    ViSP's LM example), the current one, or their mean (ViSP's MEAN). ``light_compensation``
    rescales the current image by mean(I*)/mean(I) before the error, cancelling a global
    light-level change (our addition; the paper's law has none).
    """

    def __init__(
        self,
        desired: NDArray,
        intrinsics: Intrinsics,
        border: int = 10,
        mode: InteractionMode = "desired",
        light_compensation: bool = False,
    ):
        if mode not in ("desired", "current", "mean"):
            raise ValueError(f"interaction mode must be desired, current or mean, not {mode!r}")
        self.intrinsics, self.base_border, self.mode = intrinsics, border, mode
        self.border = border
        self.light_compensation = light_compensation
        self.sharp_desired = np.asarray(desired, np.float32)
        self.blur_px, self.smoothing_px, self.sigma_px = -1.0, 0.0, 0.0
        self.reference_version = 0
        """Counts rebuilds of the reference: errors at different scales are not comparable."""
        self.defocus_plane: DefocusPlane | None = None
        self._laplacian_source: NDArray[np.float32] | None = None
        self._z_response: NDArray[np.float32] | None = None
        self._z_response_Lte: tuple[int, NDArray[np.float64]] | None = None
        self._coarse_reference: tuple[int, NDArray[np.float32]] | None = None
        self._wobble_source: NDArray[np.float32] | None = None
        self._wobble_m = 0.0
        self._wobble: tuple | None = None
        """(B^T, L^T B, B^T B, L^T A, B^T A): see :meth:`_wobble_terms`."""
        self.set_blur(0.0)

    def set_z_response(self, response: NDArray | None) -> None:
        """The image's measured change per metre of stage z at the reference (full frame, grey
        per m), or None. See :attr:`z_response_Lte`."""
        self._z_response = None if response is None else np.asarray(response, np.float32)
        self._z_response_Lte = None

    @property
    def z_response_Lte(self) -> NDArray[np.float64] | None:
        """L^T of the measured z response, in the desired mode against I* itself (else None).

        The hybrid law takes the known z offset's share out of L^T e before its 5-axis solve
        (:meth:`core.servo.control.HybridLaw.compute`). L_I's vz column predicts that share only
        roughly: on the die's pixel-scale texture the rendered image moved 1.0-2.5x as much per
        axis, so the rest of the focus dither leaked into x, y and the tilts, alternating with it
        (±0.02° in rx at home, ±0.07° in ry 3 mm off, measured), which is what the refinement
        phase had to average out."""
        if self._z_response is None or self.mode != "desired" or self.blur_px != 0.0:
            return None
        if self._z_response_Lte is None or self._z_response_Lte[0] != self.reference_version:
            r = np.ascontiguousarray(crop(self._z_response, self.border)).ravel()
            self._z_response_Lte = (self.reference_version, self._moments.Lte(r))
        return self._z_response_Lte[1]

    def set_defocus_plane(self, plane: DefocusPlane | None, laplacian_source: NDArray | None = None) -> None:
        """Model the reference's own defocus in L_I (:func:`defocus_interaction`), or not (None).

        For a tilted target, whose I* is blurred unevenly, L_I of eq. 12 alone sees z and the
        tilt only through the image scale and keystone, which a microscope barely shows; the
        change of each pixel's blur is far larger. Applies while the reference is I* itself
        (no added blur or smoothing). ``laplacian_source``: other frames of the reference
        scene for the Laplacian. Its centre tap correlates I*'s own noise with e = I - I*, which
        biased the law's fixed point (0.2 µm in z, 0.028° in rx at a 1.5° rx target); frames
        with independent noise do not.
        """
        self.defocus_plane = plane
        self._laplacian_source = None if laplacian_source is None else np.asarray(laplacian_source, np.float32)
        self.blur_px = -1.0  # force the rebuild
        self.set_blur(self.sigma_px, self.smoothing_px)

    def set_blur(self, sigma_px: float, smoothing_px: float = 0.0) -> None:
        """Compare against I* * f_sigma (eq. 13) instead of I*: the defocus-aware reference.

        With the desired image blurred as much as the current one is, e_I measures the
        misalignment alone and L_I is built from gradients of the same scale, which widens the
        basin while the die is far from focus. ``smoothing_px`` blurs both images further, for
        a coarse-to-fine start when the die starts sharp but far off. Rebuilt only when the
        blur moves by > 10 %.
        """
        sigma_px = 0.0 if sigma_px < 0.3 else float(sigma_px)
        smoothing_px = 0.0 if smoothing_px < 0.3 else float(smoothing_px)
        total = float(np.hypot(sigma_px, smoothing_px))
        if (
            self.blur_px >= 0
            and smoothing_px == self.smoothing_px
            and abs(total - self.blur_px) <= max(0.1 * self.blur_px, 0.15)
        ):
            return
        self.blur_px, self.smoothing_px, self.sigma_px = total, smoothing_px, sigma_px
        self.reference_version += 1
        # Within ~2 sigma of the frame edge the blurred reference lacks the scene outside the
        # view that defocus blurs into the current image: leave that band out of the feature.
        # (The smoothing treats both images alike, edges included.)
        h, w = self.sharp_desired.shape
        self.border = min(max(self.base_border, int(np.ceil(2.0 * sigma_px))), min(h, w) // 2 - 16)
        self.desired = gaussian_blur(self.sharp_desired, total)
        self._desired_roi = np.ascontiguousarray(crop(self.desired, self.border)).ravel()
        self._desired_mean = float(self._desired_roi.mean())
        self._moments = LuminanceMoments(*feature_gradient(self.desired, self.border), self.intrinsics, self.border)
        self._L_desired: NDArray[np.float32] | None = None
        self._defocus_L: NDArray[np.float32] | None = None
        self._LtL = self._moments.LtL
        if self.defocus_plane is not None and total == 0.0:
            source = self.desired if self._laplacian_source is None else self._laplacian_source
            self._defocus_L = defocus_interaction(source, self.defocus_plane, self.intrinsics, self.border)
            self._LtL = gram(self.L_desired)

    @property
    def L_desired(self) -> NDArray[np.float32]:
        """L_I (N x 6) of the reference, built on first use (the desired mode needs only its
        moments), with the defocus term when one is modelled."""
        if self._L_desired is None:
            m = self._moments
            self._L_desired = luminance_interaction(m.gu, m.gv, self.intrinsics, self.border, cropped=True)
            if self._defocus_L is not None:
                self._L_desired += self._defocus_L
        return self._L_desired

    @property
    def size(self) -> int:
        return self._desired_roi.size

    def _gain(self, roi: NDArray) -> tuple[float, bool]:
        """(light gain of the current feature pixels over the reference's, any pixel saturated?)

        The gain is the ratio of mean grey levels over pixels that are not clipped at 255
        (clipped pixels would bias it); 1 without light compensation.
        """
        saturated = _saturated(roi)
        if not self.light_compensation:
            return 1.0, saturated
        if not saturated:
            return cv2.mean(roi)[0] / max(self._desired_mean, 1e-6), False
        lit = (roi < 255).astype(np.uint8)
        if not lit.any():
            return 1.0, True
        return cv2.mean(roi, lit)[0] / max(cv2.mean(crop(self.desired, self.border), lit)[0], 1e-6), True

    def light_gain(self, image: NDArray) -> float:
        """The light gain the error divides the current ``image`` by (1 without light compensation)."""
        return self._gain(crop(np.asarray(image), self.border))[0]

    def compensated(self, image: NDArray) -> NDArray[np.float32]:
        """The current image as float, smoothed as the reference is, light-compensated when enabled."""
        img = np.asarray(image, np.float32)
        if self.smoothing_px > 0:
            img = gaussian_blur(img, self.smoothing_px)
        if not self.light_compensation:
            return img
        gain, _ = self._gain(crop(img, self.border))
        return img * np.float32(1.0 / max(gain, 1e-6))

    def error(self, image: NDArray) -> NDArray[np.float32]:
        """e_I = I - I* over the feature pixels (eq. 6), grey levels.

        Pixels saturated in the current image (255) carry no photometric information and get
        e = 0, so a brighter light does not bias the pose through clipped highlights.
        """
        b = self.border
        current = image  # uint8 and unsmoothed: e = I / gain - I* straight from the 8-bit pixels
        if self.smoothing_px > 0 or image.dtype != np.uint8:
            current = np.asarray(image, np.float32)
            if self.smoothing_px > 0:
                current = gaussian_blur(current, self.smoothing_px)
        roi = crop(current, b)
        gain, _ = self._gain(roi)
        desired = self._desired_roi.reshape(roi.shape)
        e = cv2.addWeighted(roi, 1.0 / max(gain, 1e-6), desired, -1.0, 0.0, dtype=cv2.CV_32F).ravel()
        if image.dtype == np.uint8 and _saturated(raw := crop(image, b)):
            e[raw.ravel() == 255] = 0.0
        return e

    def coarse_registration(self, image: NDArray, candidate_m: tuple[float, float]) -> tuple[NDArray, float, float]:
        """(offset, score, candidate score): the die's camera-frame (x, y) offset from the
        reference (m, at the focal plane) by :func:`coarse_match` on both images
        area-downsampled by :data:`COARSE_FACTOR` (the current one smoothed as the reference
        is: 8 px resolution, the whole view's reach), the correlation there, and at the offset
        ``candidate_m`` (m)."""
        f = 1.0 / COARSE_FACTOR
        if self._coarse_reference is None or self._coarse_reference[0] != self.reference_version:
            small = cv2.resize(self.desired, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            self._coarse_reference = (self.reference_version, small)
        current = cv2.resize(np.asarray(image, np.float32), None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        if self.smoothing_px > 0:
            current = gaussian_blur(current, self.smoothing_px * f)
        cell_m = COARSE_FACTOR * self.intrinsics.depth_m / self.intrinsics.px
        # An offset +x of the die shows as current(u) = reference(u - x / pixel): du = -x / cell.
        match = coarse_match(current, self._coarse_reference[1], (-candidate_m[0] / cell_m, -candidate_m[1] / cell_m))
        return np.array([-match.du * cell_m, -match.dv * cell_m]), match.score, match.candidate_score

    def set_wobble_source(self, frames_mean: NDArray | None, m_px_per_m: float = 0.0) -> None:
        """Frames of the (level, in-focus) reference scene for the focus-wobble term (our
        addition, :meth:`wobble_normal_equations`) and m of eq. 15, or None. Like
        :meth:`set_defocus_plane`'s, they are grabbed apart from I*, so that I*'s own noise does
        not enter the Laplacian."""
        self._wobble_source = None if frames_mean is None else np.asarray(frames_mean, np.float32)
        self._wobble_m = float(m_px_per_m)
        self._wobble = None
        if self.blur_px == 0.0:
            self._wobble_terms()  # now, at teaching, not as a ~0.1 s pause mid-trial

    def _wobble_terms(self) -> tuple | None:
        """(B^T, L^T B, B^T B, L^T A, B^T A) for the reference as it is (sharp, desired mode), else
        None. A = m^2 Laplacian(I) (:func:`defocus_laplacian`) and B = A dZ/dt (N x 6), the
        defocus term of L_I (:func:`defocus_interaction`) per metre of a level die's offset."""
        if (
            self._wobble_source is None
            or self.mode != "desired"
            or self.blur_px != 0.0
            or self.defocus_plane is not None
        ):
            return None
        if self._wobble is None:  # at blur 0 the reference is always I* itself: built once
            k = self.intrinsics
            level = DefocusPlane((0.0, 0.0, 1.0), k.depth_m, k.depth_m, self._wobble_m)
            _, rates = plane_depth_rates(level, k, self.border, self._wobble_source.shape)
            A = defocus_laplacian(self._wobble_source, self._wobble_m, self.border)
            B = (A[:, None] * rates).astype(np.float32)
            L = np.asarray(self.L_desired, np.float64)
            B64 = B.astype(np.float64)
            # B transposed: B^T e as six contiguous dot products, half the time of e @ B.
            self._wobble = (np.ascontiguousarray(B.T), L.T @ B64, gram(B), L.T @ A, B64.T @ A)
        return self._wobble

    def wobble_Lte(self, e: NDArray[np.float32]) -> NDArray[np.float64] | None:
        """B^T e for the focus-wobble term (:meth:`wobble_normal_equations`), or None where the
        reference is blurred, smoothed or tilted (or no source frames were given)."""
        terms = self._wobble_terms()
        return None if terms is None else (terms[0] @ e).astype(np.float64)

    def wobble_normal_equations(
        self, LtL: NDArray, Lte: NDArray, Bte: NDArray, offset_m: float
    ) -> tuple[NDArray, NDArray]:
        """L^T L and L^T e of L = L_I + offset B, the level die ``offset_m`` from focus (m, along
        the optical axis; eqs. 13-15's blur, beyond the paper).

        At focus a tilt changes the blur only at second order, and at a far perspective centre
        the image barely shows it (keystone ~ tilt x h / Z). But offset from focus by the
        dither, a tilt theta blurs one side of the view and sharpens the other: the blur
        variance m^2 (offset + theta x)^2 has the cross term 2 m^2 offset theta x, first order
        in theta and flipping with the dither, which B carries. On renders at Z = 0.6 m and
        ±3.2 µm, the least-squares tilt from L_I alone was 0.003-0.055° for a true 0.02°, and
        with B 0.020-0.023° (ry within 0.0014° of 0).

        The offset's own blur, (offset^2 / 2) A by the heat equation, is taken out of e, since
        B^T of it flips with the dither too. (With the renderer's uniform-blur shortcut still
        on, rx had rocked by ±0.005° in step with the dither: paper-6dof seeds 0-29, median
        |rx| 0.0052° against 0.0012° without B; ``Optics.per_pixel_small_blur`` ended that.)"""
        terms = self._wobble_terms()
        assert terms is not None, "the wobble term needs the reference's source frames (set_wobble_source)"
        _, cross, BtB, LtA, BtA = terms
        d = offset_m
        LtL = LtL + d * (cross + cross.T) + d**2 * BtB
        return LtL, Lte + d * Bte - 0.5 * d**2 * (LtA + d * BtA)

    def interaction_matrix(self, image: NDArray | None = None) -> NDArray[np.float32]:
        """L_I (N x 6) for the configured mode; ``image`` is needed for current / mean."""
        if self.mode == "desired":
            return self.L_desired
        if image is None:
            raise ValueError(f"interaction mode {self.mode!r} needs the current image")
        L = luminance_interaction(
            *feature_gradient(self.compensated(image), self.border), self.intrinsics, self.border, cropped=True
        )
        if self._defocus_L is not None:
            L += self._defocus_L  # the reference's defocus, for want of the current image's
        return L if self.mode == "current" else 0.5 * (L + self.L_desired)

    def normal_equations(self, image: NDArray, e: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
        """(L^T L, L^T e) in float64, 6x6 and 6: all the control law needs of L_I."""
        if self.mode == "desired":
            Lte = self._moments.Lte(e)
            if self._defocus_L is not None:
                Lte = Lte + (e @ self._defocus_L).astype(np.float64)
            return self._LtL, Lte
        L = self.interaction_matrix(image)
        return gram(L), (e @ L).astype(np.float64)


def _frequency_grid(h: int, w: int) -> tuple[NDArray, NDArray]:
    wy = 2 * np.pi * np.fft.fftfreq(h)[:, None]
    wx = 2 * np.pi * np.fft.rfftfreq(w)[None, :]
    return wx, wy


def _derivative_response_sq(omega: NDArray) -> NDArray:
    """|D(omega)|^2 of the 7-tap derivative filter."""
    t = DERIVATIVE_TAPS.astype(np.float64)
    return (2.0 * (t[4] * np.sin(omega) + t[5] * np.sin(2 * omega) + t[6] * np.sin(3 * omega))) ** 2


class DefocusModel:
    """The Gaussian defocus model of the desired image: G(sigma) and dG/dsigma (eqs. 13-26).

    I(sigma) = I* * f_sigma (eqs. 13, 23) with the Gaussian kernel f of eq. 14. The derivative
    of eq. 22 uses d f/d sigma (eq. 24) through eqs. 25-26; both are evaluated exactly in the
    Fourier domain, where f's transfer function is exp(-sigma^2 |w|^2 / 2) and the kernel
    derivative of eq. 24 becomes -sigma |w|^2 exp(-sigma^2 |w|^2 / 2). The power spectrum of
    the mirror-extended desired image is binned by |w|^2, so each evaluation is a short sum.
    ``noise_var_grey2`` (the per-pixel noise variance of I*) is removed from the spectrum so the
    model describes the scene, not the sensor noise. All values are per feature pixel.
    """

    N_BINS = 4096

    def __init__(self, desired: NDArray, border: int = 10, noise_var_grey2: float = 0.0):
        img = crop(np.asarray(desired, np.float64), border - 3)
        ext = np.block([[img, img[:, ::-1]], [img[::-1, :], img[::-1, ::-1]]])
        h, w = ext.shape
        spec = np.abs(np.fft.rfft2(ext - ext.mean())) ** 2
        spec = np.maximum(spec - noise_var_grey2 * h * w, 0.0)
        wx, wy = _frequency_grid(h, w)
        weight = np.full(spec.shape, 2.0)
        weight[:, 0] = 1.0
        if w % 2 == 0:
            weight[:, -1] = 1.0
        power = spec * weight * (_derivative_response_sq(wx) + _derivative_response_sq(wy)) / (h * w) ** 2
        w2 = (wx**2 + wy**2).ravel()
        # Log-spaced bins: heavy blur keeps only the lowest frequencies, which need fine bins.
        edges = np.geomspace(max(w2[w2 > 0].min(), 1e-12) * 0.999, w2.max() * 1.001, self.N_BINS)
        idx = np.clip(np.searchsorted(edges, w2), 0, self.N_BINS - 1)
        p = power.ravel()
        self._power = np.bincount(idx, weights=p, minlength=self.N_BINS)
        sums = np.bincount(idx, weights=p * w2, minlength=self.N_BINS)
        self._w2 = np.where(self._power > 0, sums / np.maximum(self._power, 1e-300), edges)
        self.G0 = float(self._power.sum())
        sig = np.concatenate([[0.0], np.geomspace(1e-3, 400.0, 800)])
        self._sigma_table = sig
        self._ratio_table = np.array([self.G(s) for s in sig]) / self.G0

    def G(self, sigma_px: float) -> float:
        """Model G per pixel at blur ``sigma_px`` (eqs. 13, 17)."""
        return float(self._power @ np.exp(-(sigma_px**2) * self._w2))

    def dG_dsigma(self, sigma_px: float) -> float:
        """dG/dsigma per pixel (eqs. 22-26), grey^2 px^-2 per px of sigma."""
        return float(self._power @ (-2.0 * sigma_px * self._w2 * np.exp(-(sigma_px**2) * self._w2)))

    def sigma_from_ratio(self, ratio: float) -> float:
        """The blur sigma (px) at which G(sigma) / G(0) equals ``ratio``; 0 for ratio >= 1."""
        if ratio >= 1.0:
            return 0.0
        # The table decreases with sigma: interpolate on the reversed order.
        return float(np.interp(-ratio, -self._ratio_table, self._sigma_table))


def spatial_dG_dsigma(desired: NDArray, sigma_px: float, border: int = 10) -> tuple[float, float]:
    """Reference evaluation of eqs. 22-26 in the image domain: (G, dG/dsigma) per pixel.

    Convolves I* with the sampled kernel of eq. 14 and with its derivative of eq. 24, then
    applies eq. 22. Slow; used to check :class:`DefocusModel`.
    """
    r = int(np.ceil(5 * sigma_px)) + 1
    u = np.arange(-r, r + 1, dtype=np.float64)
    uu, vv = np.meshgrid(u, u)
    rho2 = uu**2 + vv**2
    f = np.exp(-rho2 / (2 * sigma_px**2)) / (2 * np.pi * sigma_px**2)
    df = (rho2 - 2 * sigma_px**2) * sigma_px**-5 * np.exp(-rho2 / (2 * sigma_px**2)) / (2 * np.pi)
    img = np.asarray(desired, np.float64)
    blurred = cv2.filter2D(img, cv2.CV_64F, f, borderType=cv2.BORDER_REFLECT)
    dblur = cv2.filter2D(img, cv2.CV_64F, df, borderType=cv2.BORDER_REFLECT)
    taps = DERIVATIVE_TAPS.astype(np.float64)
    one = np.ones(1)
    gx = crop(cv2.sepFilter2D(blurred, cv2.CV_64F, taps, one), border)
    gy = crop(cv2.sepFilter2D(blurred, cv2.CV_64F, one, taps), border)
    dgx = crop(cv2.sepFilter2D(dblur, cv2.CV_64F, taps, one), border)
    dgy = crop(cv2.sepFilter2D(dblur, cv2.CV_64F, one, taps), border)
    n = gx.size
    return float(np.sum(gx**2 + gy**2) / n), float(np.sum(2 * (gx * dgx + gy * dgy)) / n)


@dataclass
class GradientEnergyMeasurement:
    """One evaluation of the gradient feature: e_G (eq. 18), L_G (eq. 21) and the sigma behind it."""

    G: float
    e_G: float
    sigma_px: float
    L_G: float
    """dG/dZ in grey^2 px^-2 per metre of stage z, per pixel (eqs. 20-21), sign from the focus side."""
    distance_m: float
    """|Z - Z*| implied by sigma (eq. 15): a bound on a sensible z step."""
    noise: float
    """Std of G from sensor noise (:meth:`GradientEnergyFeature.noise`)."""


class GradientEnergyFeature:
    """Gradient energy G (eqs. 16-17), its error e_G (eq. 18) and scalar Jacobian L_G (eqs. 20-26).

    L_G = m dG/dsigma (eq. 21) is evaluated at the sigma where the defocus model reproduces the
    measured e_G, so e_G / L_G stays finite close to focus. The measured G has the expected
    white-noise contribution removed (``noise_variance``: per-pixel variance in grey^2 as a
    function of the mean grey level, i.e. the camera's photon-transfer curve), so e_G does not
    shift when the light level changes the shot noise.
    """

    def __init__(
        self,
        desired: NDArray,
        m_px_per_m: float,
        border: int = 10,
        noise_variance: Callable[[float], float] | None = None,
        desired_frames: int = 1,
        light_compensation: bool = False,
    ):
        self.m, self.border = m_px_per_m, border
        self.noise_variance = noise_variance
        self.light_compensation = light_compensation
        desired = np.asarray(desired, np.float32)
        self._desired = desired
        self._desired_mean = float(crop(desired, border).mean())
        self.desired_noise_variance = self._noise_var(self._mean_grey(desired)) / max(desired_frames, 1)
        """Per-pixel noise variance of I* itself (grey^2): a frame's at I*'s mean grey over its frames."""
        self._desired_noise_floor = DERIVATIVE_NOISE_GAIN * self.desired_noise_variance
        self.model = DefocusModel(desired, border, self.desired_noise_variance)
        self.G_desired = gradient_energy(desired, border) - self._desired_noise_floor
        self._desired_g: NDArray[np.float32] | None = None

    def _mean_grey(self, image: NDArray) -> float:
        return float(cv2.mean(crop(image, self.border))[0])

    def _noise_var(self, mean_grey: float) -> float:
        """Per-pixel sensor noise variance (grey^2) at a mean grey level."""
        if self.noise_variance is None:
            return 0.0
        return float(self.noise_variance(mean_grey))

    def energy(self, image: NDArray) -> float:
        """G per pixel of ``image`` less the expected noise contribution.

        Light compensation scales the image by s = mean(I*)/mean(I), i.e. G by s^2.
        """
        return self._energy(image, self._mean_grey(image))

    def _energy(self, image: NDArray, mean_grey: float) -> float:
        if image.dtype == np.uint8 and _saturated(roi := crop(image, self.border)):
            return self._unsaturated_energy(image, roi)
        return self._compensated_energy(gradient_energy(image, self.border), mean_grey, self._desired_mean)

    def _compensated_energy(self, g_mean: float, mean_grey: float, desired_mean_grey: float) -> float:
        """A mean of g over some pixels less its expected noise, light-scaled to I*'s level
        (s = desired mean / mean, G by s^2) when light compensation is on."""
        scale = desired_mean_grey / max(mean_grey, 1e-6) if self.light_compensation else 1.0
        return scale**2 * (g_mean - DERIVATIVE_NOISE_GAIN * self._noise_var(mean_grey))

    def _unsaturated_energy(self, image: NDArray[np.uint8], roi: NDArray[np.uint8]) -> float:
        """G of a frame with pixels clipped at 255, in the units of an unclipped one.

        Clipping flattens the gradient inside bright regions and sharpens it at their edges,
        and the clipped share follows the light, so G over the whole frame would move with the
        light and fall short of G* at focus (at light 2, 42 % of the die clips and G stayed
        under G* by 24 %: the focus peak was never sampled). G and G* are taken over the
        pixels at least 3 px (the filter's reach) from a clipped one, and G is reported as
        G* times their ratio.
        """
        r = len(DERIVATIVE_TAPS) // 2
        clipped = (roi >= 255).astype(np.uint8)
        usable = cv2.dilate(clipped, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) == 0
        if not usable.any():
            return 0.0
        if self._desired_g is None:
            gu, gv = feature_gradient(self._desired, self.border)
            self._desired_g = gu * gu + gv * gv
        gu, gv = feature_gradient(image, self.border)
        g = gu * gu + gv * gv
        mask = usable.astype(np.uint8)
        G = self._compensated_energy(
            cv2.mean(g, mask)[0], cv2.mean(roi, mask)[0], cv2.mean(crop(self._desired, self.border), mask)[0]
        )
        G_star = cv2.mean(self._desired_g, mask)[0] - self._desired_noise_floor
        return self.G_desired * G / max(G_star, 1e-12)

    def measure(self, image: NDArray, side: float) -> GradientEnergyMeasurement:
        """e_G and L_G for ``image``; ``side`` = +1 above focus (sigma grows with z), -1 below.

        sigma is found where the model's relative drop G(sigma)/G(0) matches G/G*, which
        cancels the model's small absolute bias (image border, mirror extension); L_G is
        scaled by G*/G(0) to the measured units.
        """
        mean_grey = self._mean_grey(image)
        G = self._energy(image, mean_grey)
        e_G = G - self.G_desired
        scale = self.G_desired / self.model.G0
        sigma = self.model.sigma_from_ratio(G / self.G_desired)
        L_G = side * self.m * scale * self.model.dG_dsigma(sigma)
        return GradientEnergyMeasurement(G, e_G, sigma, L_G, sigma / self.m, self._noise_std(image.shape, mean_grey))

    def noise(self, image: NDArray) -> float:
        """Approximate std of one G-per-pixel measurement caused by sensor noise.

        Two terms: the cross term 2 sum(grad I . grad n) / N and the fluctuation of the
        noise floor sum(|grad n|^2) / N, with an effective N/4 for the filter's correlation.
        """
        return self._noise_std(image.shape, self._mean_grey(image))

    def _noise_std(self, shape: tuple[int, ...], mean_grey: float) -> float:
        n_eff = (shape[0] - 2 * self.border) * (shape[1] - 2 * self.border) / 4.0
        g = max(self.G_desired, 0.0)
        floor = DERIVATIVE_NOISE_GAIN * self._noise_var(mean_grey)
        return float(np.sqrt((4.0 * g * floor / 2.0 + 2.0 * floor**2) / n_eff))
