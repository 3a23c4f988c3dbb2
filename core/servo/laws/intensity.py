"""The photometric 6-DoF baseline [10]: eq. 5 with J_s = -L_I T_f (eq. 4) on every axis."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from core.servo.laws.base import Array, ControlOutput, Gains, InteractionMode, LawInput
from core.servo.laws.levenberg_marquardt import (
    gated_rate,
    gauss_newton_estimate,
    observable_axes,
    rotation_gate,
)


class IntensityLaw:
    """Image intensity drives all six axes through the LM law, gated to the observable axes."""

    name: ClassVar[str] = "intensity"
    z_from_gradient: ClassVar[bool] = False
    interaction: ClassVar[InteractionMode | None] = None

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)

    def compute(self, inputs: LawInput) -> ControlOutput:
        gn, noise_var = self.gains, inputs.noise_var
        H, g = inputs.kinematics.normal_equations(inputs.LtL, inputs.Lte)
        remaining, std, H_inv = gauss_newton_estimate(H, g, noise_var)
        observable = observable_axes(H, noise_var, rotation_gate(gn.gate(), noise_var, inputs.misfit_var), H_inv)
        nu = gated_rate(H, g, gn.lam, gn.mu_at(inputs.iteration), observable)
        return ControlOutput(inputs.kinematics.saturated_stage_rates(nu, self.max_rate), remaining, std, observable)
