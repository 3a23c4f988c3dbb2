"""Tests for core.servo.laws.intensity: the 6-DoF photometric baseline."""

from __future__ import annotations

import math

import numpy as np

from core.servo.laws import Gains, IntensityLaw, LawInput
from tests.core.servo.laws.problems import MAX_RATE, _law_inputs


def test_intensity_law_is_saturated_eq_5_through_the_chain():
    kin, LtL, Lte = _law_inputs(0)
    gains = Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf)
    out = IntensityLaw(gains, MAX_RATE).compute(LawInput(kin, LtL, Lte, 0, 1.0))
    H, g = kin.normal_equations(LtL, Lte)
    nu = -gains.lam * np.linalg.solve(H + gains.mu * np.diag(np.diag(H)), g)
    np.testing.assert_allclose(
        out.q_dot, kin.saturated_stage_rates(nu, MAX_RATE), rtol=1e-8
    )
    np.testing.assert_allclose(out.remaining, np.linalg.solve(H, g), rtol=1e-6)
    np.testing.assert_allclose(
        out.remaining_std, np.sqrt(np.diag(np.linalg.inv(H))), rtol=1e-6
    )
