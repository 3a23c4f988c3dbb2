"""The image gradient as ViSP computes it (``vpImageFilter::derivativeFilterX/Y``): a 7-tap
antisymmetric derivative filter along one axis, no smoothing, in grey levels per pixel;
features use the pixels at least ``border`` = 10 from every edge, row-major (eq. 9)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

DERIVATIVE_TAPS = np.array([-112.0, -913.0, -2047.0, 0.0, 2047.0, 913.0, 112.0], np.float32) / 8418.0
"""Correlation kernel of the 7-tap derivative filter (unit gain on a linear ramp)."""


DERIVATIVE_NOISE_GAIN = float(2.0 * np.sum(DERIVATIVE_TAPS.astype(np.float64) ** 2))
"""E[g] added by white noise of unit variance: g = gu^2 + gv^2 (eq. 16)."""


_ONE = np.ones(1, np.float32)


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


def saturated(image: NDArray) -> bool:
    """Any pixel at (or above) the 8-bit full scale?"""
    return float(cv2.minMaxLoc(image)[1]) >= 255.0
