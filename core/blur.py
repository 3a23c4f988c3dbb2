"""The Gaussian defocus kernel of eq. 14, applied to images at any blur level."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

DOWNSAMPLED_MIN_SIGMA_PX = 2.5
"""Large blurs run on an image area-downsampled by the power of two f that keeps sigma / f at
least this: the bilinear upsampling then moves no pixel by more than ~0.5 % of the image's
range as the scene shifts against the downsampling grid."""


def gaussian_blur(image: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    """Gaussian blur of standard deviation ``sigma_px`` (eq. 14), cheap at every scale.

    Below 0.7 px a 3-tap kernel of exactly that variance is used; sigmas of at least twice
    :data:`DOWNSAMPLED_MIN_SIGMA_PX` are blurred on an area-downsampled image and upsampled
    bilinearly (the result is band-limited).
    """
    return _gaussian_blur(image, sigma_px, {})


def gaussian_blurs(image: NDArray[np.float32], sigmas_px: list[float]) -> list[NDArray[np.float32]]:
    """:func:`gaussian_blur` of ``image`` at each sigma; sigmas on one pyramid level share its downsampling."""
    downsampled: dict[int, NDArray[np.float32]] = {}
    return [_gaussian_blur(image, s, downsampled) for s in sigmas_px]


def _gaussian_blur(
    image: NDArray[np.float32], sigma_px: float, downsampled: dict[int, NDArray[np.float32]]
) -> NDArray[np.float32]:
    if sigma_px <= 1e-4:
        return image
    if sigma_px < 0.7:
        a = 0.5 * sigma_px**2
        k = np.array([a, 1.0 - 2.0 * a, a], np.float32)
        return cv2.sepFilter2D(image, cv2.CV_32F, k, k, borderType=cv2.BORDER_REFLECT)
    f = 2 ** max(0, int(np.floor(np.log2(sigma_px / DOWNSAMPLED_MIN_SIGMA_PX))))
    if f == 1:
        return cv2.GaussianBlur(image, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    h, w = image.shape
    if f not in downsampled:
        downsampled[f] = cv2.resize(image, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    # Area downsampling adds (f^2 - 1)/12 and bilinear upsampling (2 f^2 + 1)/12 px^2 of variance.
    s_small = np.sqrt((sigma_px / f) ** 2 - 0.25)
    small = cv2.GaussianBlur(downsampled[f], (0, 0), s_small, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
