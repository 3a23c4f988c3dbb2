"""The Gaussian defocus model of eqs. 13-14: G(sigma) and dG/dsigma (eqs. 22-26) of the desired
image, in the frequency domain."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from core.servo.features.gradient import DERIVATIVE_TAPS, crop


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
