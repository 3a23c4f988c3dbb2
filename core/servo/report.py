"""What a servo loop reports of itself, from observables only: what drove z and x, y, and the
error image I - I*."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.servo.loop import ServoLoop


def z_source(loop: ServoLoop) -> str:
    """What drove z in the last iteration: "G" (eq. 28), "focus peak" or "intensity"."""
    if not loop.law.z_from_gradient or loop.handover.handed_over:
        return "intensity"
    return loop.drive.source


def xy_source(loop: ServoLoop) -> str:
    """What drove x, y in the last iteration: "coarse registration" or "intensity" (eq. 5)."""
    return "coarse registration" if loop.xy_coarse else "intensity"


def error_image(loop: ServoLoop) -> NDArray[np.float32] | None:
    """I - I* of the last grabbed image (grey levels, full frame), light-compensated as the feature is."""
    if loop.last_image is None:
        return None
    return loop.photometric.compensated(loop.last_image) - loop.reference.image
