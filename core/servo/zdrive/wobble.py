"""The focus wobble (beyond the paper): the tilt read from the blur the focus dither makes.

Offset from focus by the known dither, a tilt blurs one side of the view and sharpens the
other; :meth:`core.servo.features.PhotometricFeature.wobble_normal_equations` adds that
first-order term to L_I. Only with light compensation: a raw light step's (k - 1) I* in e
flips with the dither too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.servo.features import PhotometricFeature


@dataclass
class FocusWobble:
    photometric: PhotometricFeature
    enabled: bool

    def Bte(self, e: NDArray[np.float32]) -> NDArray[np.float64] | None:
        """B^T e for this iteration's error, or None where the wobble does not apply."""
        return self.photometric.wobble_Lte(e) if self.enabled else None

    def normal_equations(self, LtL, Lte, Bte, known_offset_m: float | None):
        """L^T L, L^T e with the wobble term, where the z offset from focus is known."""
        if known_offset_m is None or Bte is None:
            return LtL, Lte
        return self.photometric.wobble_normal_equations(LtL, Lte, Bte, -known_offset_m)
