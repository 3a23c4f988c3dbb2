"""The stage command: the setpoint q + q_dot dt sent each iteration (eq. 5's rate integrated)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.hardware.stage import UnreachablePose
from core.servo.devices import Stage

Array = NDArray[np.float64]


class Setpoint:
    """Sends pose setpoints, accumulating steps below the stage's resolution.

    The next setpoint starts from the last unrounded one while the stage sits on its rounding
    (1 nm / 1 µrad), so sub-resolution steps add up instead of being rounded away; from the
    measured pose once anything else has moved the stage.
    """

    def __init__(self, stage: Stage):
        self.stage = stage
        self.last: Array | None = None

    def base(self, q: Array) -> Array:
        sp = self.last
        if sp is not None and np.all(np.abs(sp - q) <= np.asarray(self.stage.limits.resolution)):
            return sp
        return q

    def send(self, q: Array, q_dot: Array, dt_s: float) -> None:
        """Move to the setpoint after ``q`` (raises UnreachablePose without moving)."""
        setpoint = self.base(q) + q_dot * dt_s
        self.stage.move_to(setpoint)
        self.last = setpoint

    def shift_z(self, q: Array, dz_m: float) -> None:
        """A last move of z alone by ``dz_m``, if the stage can make it."""
        target = q.copy()
        target[2] += dz_m
        try:
            self.stage.move_to(target)
        except UnreachablePose:
            pass
