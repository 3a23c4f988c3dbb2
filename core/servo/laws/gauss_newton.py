"""ViSP's vpServo photometric law: q_dot = -lam J^+ e (eq. 3) with L_I of the current image.

J = -L_I T_f (eqs. 4, 12) is rebuilt from the current image's gradient at every iteration
(vpServo's ``CURRENT`` interaction), with no damping and no gate; the pseudo-inverse drops
singular values of J below 1e-6 of the largest, as vpMatrix::pseudoInverse does. It is
computed from H = J^T J, whose eigenvalues are J's squared singular values:
J^+ e = H^+ J^T e with eigenvalues below 1e-12 of the largest dropped.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from core.servo.laws.base import Array, ControlOutput, Gains, InteractionMode, LawInput

SINGULAR_VALUE_THRESHOLD = 1e-6
"""Singular values of J below this fraction of the largest are dropped (ViSP's default)."""


def pseudo_inverse_of_gram(H: Array, threshold: float = SINGULAR_VALUE_THRESHOLD) -> Array:
    """H^+ for H = J^T J, dropping the directions where J's singular value is below
    ``threshold`` times the largest (eigenvalues of H below threshold^2 times the largest)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    keep = w > threshold**2 * max(float(w.max()), 0.0)
    return (V[:, keep] / w[keep]) @ V[:, keep].T


class GaussNewtonLaw:
    """Eq. 3 on all six axes with the current image's interaction matrix."""

    name: ClassVar[str] = "gauss-newton"
    z_from_gradient: ClassVar[bool] = False
    interaction: ClassVar[InteractionMode | None] = "current"

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)

    def compute(self, inputs: LawInput) -> ControlOutput:
        kin = inputs.kinematics
        H, g = kin.normal_equations(inputs.LtL, inputs.Lte)
        H_pinv = pseudo_inverse_of_gram(H)
        remaining = H_pinv @ g
        std = np.sqrt(np.maximum(np.diag(H_pinv) * inputs.noise_var, 0.0))
        q_dot = kin.saturated_stage_rates(-self.gains.lam * remaining, self.max_rate)
        return ControlOutput(q_dot, remaining, std, np.ones(6, bool))
