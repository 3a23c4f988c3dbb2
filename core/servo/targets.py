"""Which poses a trial can use: within the stage's reach, the die filling the view, and a desired
pose no more slanted than the law is known to reach."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.hardware.stage import UnreachablePose
from core.servo.calibration import Calibration
from core.servo.config import LawConfig
from core.servo.devices import Stage

Array = NDArray[np.float64]
MAX_TARGET_BLUR_PX = 4.0
"""Largest blur (px, eq. 15) a desired pose may leave at the view's corners with the centre in
focus (about 3.45° of ry or 4.6° of rx at 40 px/mm) when L_I models the target's defocus (the
defocus-aware hybrid): the largest at which every measured trial met the paper's bounds."""
MAX_TARGET_BLUR_PX_WITHOUT_DEFOCUS_TERM = 1.5
"""The same limit for laws whose L_I lacks the defocus term."""


class UnusablePose(UnreachablePose):
    """A pose a trial cannot use; its message is the reason alone."""

    def __init__(self, pose: Array, reason: str) -> None:
        super().__init__(pose, reason)
        self.args = (reason,)


def max_target_blur_px(law: LawConfig) -> float:
    """The corner blur (px) up to which ``law`` accepts a tilted target."""
    return MAX_TARGET_BLUR_PX if law.models_defocus else MAX_TARGET_BLUR_PX_WITHOUT_DEFOCUS_TERM


def pose_problem(stage: Stage, calibration: Calibration, law: LawConfig, pose: Array, role: str = "desired") -> str:
    """Why ``pose`` (m, rad) cannot be a trial's ``role`` ("desired" or "start") pose, or ""."""
    ok, why = stage.reachable(pose)
    if not ok:
        return f"{role} pose is outside the stage's reach: {why}"
    pivot = np.asarray(stage.pivot, float)
    if not calibration.sample_covers_view(pose, pivot):
        return f"at the {role} pose the die would not fill the microscope's field of view"
    blur = calibration.m_px_per_m * calibration.view_depth_spread_m(pose, pivot)
    limit = max_target_blur_px(law)
    if role == "desired" and blur > limit:
        return (
            f"the desired pose tilts the die so far that, with the view centre in focus, the "
            f"view's corners blur by {blur:.2f} px (at most {limit:g} px: beyond it this law is "
            "not known to reach so slanted a target within the paper's accuracy)"
        )
    return ""
