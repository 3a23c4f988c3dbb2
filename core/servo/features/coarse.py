"""Coarse registration by zero-mean normalised cross-correlation (beyond the paper): the shift of
a heavily blurred frame against the reference, over their overlap."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
    zero-padded FFTs, so the whole search costs a few FFTs of twice the size. Not whitened
    phase correlation: that fails on blurred frames.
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
