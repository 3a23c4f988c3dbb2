"""Acquisition under heavy blur (beyond the paper): coarse-to-fine smoothing and a coarse
registration that takes over x, y where the linearised L_I cannot read a large shift."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.servo.calibration import Calibration
from core.servo.features import PhotometricFeature

Array = NDArray[np.float64]

COARSE_MIN_BLUR_PX = 32.0
"""Reference blur (px) from which the coarse registration may drive x, y: four times its 8 px
resolution."""
COARSE_MIN_GAIN = 0.15
"""How much better (in normalised cross-correlation) the coarse offset must match than the
law's own estimate to override it: enough to keep out a wrong peak near a die's edge."""


@dataclass
class CoarseRegistration:
    """While the reference is blurred by at least :data:`COARSE_MIN_BLUR_PX`, the shift found
    by normalised cross-correlation drives x, y where it is more than half the blur (the
    linear law's reach) from the law's own estimate and correlates better there by
    :data:`COARSE_MIN_GAIN`. Once it is within half the blur of no offset, it is done."""

    photometric: PhotometricFeature
    enabled: bool
    done: bool = False

    def offset(self, image: NDArray[np.uint8], law_xy_m: Array) -> Array | None:
        """The (x, y) offset (m, view-centred twist axes) that should drive x, y, else None."""
        p = self.photometric
        if self.done or not self.enabled or p.blur_px < COARSE_MIN_BLUR_PX:
            return None
        offset, score, law_score = p.coarse_registration(image, (float(law_xy_m[0]), float(law_xy_m[1])))
        reach_m = 0.5 * p.blur_px * p.intrinsics.depth_m / p.intrinsics.px
        if np.hypot(*offset) <= reach_m:
            self.done = True
            return None
        if np.hypot(*(offset - law_xy_m)) <= reach_m or score - law_score < COARSE_MIN_GAIN:
            return None
        return offset


@dataclass
class CoarseToFine:
    """Extra blur of both images at the start, halved once the estimated remaining image
    motion is well inside it (twice in a row), down to none: a sharp start far off converges."""

    smoothing_px: float
    calibration: Calibration
    _settled: int = 0

    def update(self, remaining: Array) -> None:
        if self.smoothing_px <= 0:
            return
        c = self.calibration
        motion_px = max(
            float(np.hypot(remaining[0], remaining[1])) / c.object_pixel_m,
            abs(float(remaining[5])) * 0.5 * float(np.hypot(c.camera.width_px, c.camera.height_px)),
        )
        self._settled = self._settled + 1 if motion_px < 0.25 * self.smoothing_px else 0
        if self._settled >= 2:
            self.smoothing_px = 0.0 if self.smoothing_px < 1.0 else 0.5 * self.smoothing_px
            self._settled = 0
