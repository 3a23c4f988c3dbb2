"""Tests for core.servo.laws.hybrid: eq. 5 on five axes and eq. 28 on z."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.servo.laws import (
    Gains,
    HybridLaw,
    IntensityLaw,
    LawInput,
)
from core.servo.laws.hybrid import INTENSITY_AXES
from core.servo.laws.levenberg_marquardt import (
    observable_axes,
)
from tests.core.servo.laws.problems import MAX_RATE, _law_inputs, hybrid


def test_hybrid_law_ignores_the_vz_column_and_takes_z_from_G():
    kin, LtL, Lte = _law_inputs(1)
    gains = Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf)
    law = HybridLaw(gains, MAX_RATE)
    out = hybrid(law, kin, LtL, Lte, 30e-6, 1e-3, 0, 1.0)
    # perturbing everything L_I says about the vz column changes nothing
    LtL2, Lte2 = LtL.copy(), Lte.copy()
    LtL2[2, :] *= 3.0
    LtL2[:, 2] *= 3.0
    Lte2[2] += 1e6
    out2 = hybrid(law, kin, LtL2, Lte2, 30e-6, 1e-3, 0, 1.0)
    np.testing.assert_allclose(out2.q_dot, out.q_dot, rtol=1e-9, atol=1e-15)
    # z gets eq. 28 on top of the intensity part's (chain-induced) z
    ax = list(INTENSITY_AXES)
    H, g = kin.normal_equations(LtL, Lte)
    nu = np.zeros(6)
    nu[ax] = -gains.lam * np.linalg.solve(
        H[np.ix_(ax, ax)] + gains.mu * np.diag(np.diag(H)[ax]), g[ax]
    )
    base = kin.saturated_stage_rates(nu, MAX_RATE)
    assert out.q_dot[2] == pytest.approx(base[2] - gains.lam_z * 30e-6, rel=1e-9)
    np.testing.assert_allclose(np.delete(out.q_dot, 2), np.delete(base, 2), rtol=1e-9)


def test_hybrid_law_takes_a_known_z_offset_out_of_its_five_axes():
    """An error made by a twist r (view-centred axes) with r_z = -(stage z - focus): told that
    offset, the 5-axis estimate is r's own; not told, the image scaling leaks into x, y, tilts."""
    kin, LtL, _ = _law_inputs(3)
    H, _ = kin.normal_equations(LtL, np.zeros(6))
    r = np.array([2e-6, -1e-6, -3e-6, 1e-5, -2e-5, 5e-6])
    Lte = -np.linalg.solve(
        kin.T_f.T, H @ r
    )  # so that kin.normal_equations gives g = H r
    law = HybridLaw(
        Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE
    )
    ax = list(INTENSITY_AXES)
    told = hybrid(law, kin, LtL, Lte, 0.0, 1e-3, 0, 1.0, z_known_m=-r[2])
    np.testing.assert_allclose(told.remaining[ax], r[ax], rtol=1e-6, atol=1e-15)
    blind = hybrid(law, kin, LtL, Lte, 0.0, 1e-3, 0, 1.0)
    assert np.max(np.abs(blind.remaining[ax] - r[ax]) / np.abs(r[ax])) > 1e-3


def test_hybrid_law_takes_out_a_measured_z_response_instead_of_the_model_s():
    """An error e = e_5 + z_known * response, where the image's measured z response is not
    L_I's vz column: told the response's L^T, the 5-axis estimate is e_5's own; with the
    model's column instead the difference leaks into x, y and the tilts."""
    kin, LtL, _ = _law_inputs(4)
    H, _ = kin.normal_equations(LtL, np.zeros(6))
    r5 = np.array([2e-6, -1e-6, 0.0, 1e-5, -2e-5, 5e-6])
    Lte_r5 = -np.linalg.solve(kin.T_f.T, H @ r5)  # kin.normal_equations gives g = H r5
    response_Lte = (
        np.random.default_rng(4).standard_normal(6) * np.abs(Lte_r5).max() * 1e5
    )
    z_known = 3.2e-6
    law = HybridLaw(
        Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE
    )
    ax = list(INTENSITY_AXES)
    Lte = Lte_r5 + z_known * response_Lte
    told = hybrid(
        law,
        kin,
        LtL,
        Lte,
        0.0,
        1e-3,
        0,
        1.0,
        z_known_m=z_known,
        z_response_Lte=response_Lte,
    )
    np.testing.assert_allclose(told.remaining[ax], r5[ax], rtol=1e-6, atol=1e-15)
    model = hybrid(law, kin, LtL, Lte, 0.0, 1e-3, 0, 1.0, z_known_m=z_known)
    assert np.max(np.abs(model.remaining[ax] - r5[ax]) / np.abs(r5[ax])) > 1e-2


def test_hybrid_law_drives_x_y_from_a_coarse_offset_and_keeps_the_rest():
    """Given a coarse registration's (x, y) offset, the twist's x, y are -lam times it, its
    rotations and the stage's z rate are the law's own, and the offset is the reported estimate."""
    kin, LtL, Lte = _law_inputs(5)
    law = HybridLaw(
        Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE
    )
    offset = np.array([3e-6, -2e-6])  # small: no saturation
    own = hybrid(law, kin, LtL, Lte, 1e-6, 1e-3, 0, 1.0)
    told = hybrid(law, kin, LtL, Lte, 1e-6, 1e-3, 0, 1.0, xy_coarse_m=offset)
    np.testing.assert_array_equal(told.remaining[:2], offset)
    nu_own = np.linalg.solve(
        kin.T_f, kin.A @ (own.q_dot - law.z_rate(1e-6, 1e-3) * np.eye(6)[2])
    )
    nu_told = np.linalg.solve(
        kin.T_f, kin.A @ (told.q_dot - law.z_rate(1e-6, 1e-3) * np.eye(6)[2])
    )
    np.testing.assert_allclose(nu_told[:2], -law.gains.lam * offset, rtol=1e-9)
    np.testing.assert_allclose(nu_told[2:], nu_own[2:], rtol=1e-9, atol=1e-18)


def test_laws_report_the_axes_they_drove():
    """``driven`` is the observability gate's verdict (eq. 5 runs on those axes only); the
    hybrid's z is G's and always driven."""
    kin, LtL, Lte = _law_inputs(2)
    assert (
        IntensityLaw(
            Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE
        )
        .compute(LawInput(kin, LtL, Lte, 0, 1.0))
        .driven.all()
    )
    tight = Gains(
        gate_translation_m=math.inf, gate_rotation_rad=1e-9
    )  # no rotation passes
    out = IntensityLaw(tight, MAX_RATE).compute(LawInput(kin, LtL, Lte, 0, 1.0))
    np.testing.assert_array_equal(out.driven, [1, 1, 1, 0, 0, 0])
    out = hybrid(HybridLaw(tight, MAX_RATE), kin, LtL, Lte, 30e-6, 1e-3, 0, 1.0)
    np.testing.assert_array_equal(out.driven, [1, 1, 1, 0, 0, 0])
    H, _ = kin.normal_equations(LtL, Lte)
    ax = list(INTENSITY_AXES)
    np.testing.assert_array_equal(
        out.driven[ax], observable_axes(H[np.ix_(ax, ax)], 1.0, tight.gate()[ax])
    )


@pytest.mark.parametrize(
    "offset, limit, expected",
    [
        (10e-6, 1.0, -20.0 * 10e-6),  # -lam_z dZ
        (-10e-6, 1.0, 20.0 * 10e-6),
        (1e-3, 4e-6, -4e-6 / 0.04),  # one step never exceeds the step limit
        (-1.0, 1.0, 5e-3),  # nor the stage speed
        (math.nan, 1.0, 0.0),
        (math.inf, 1.0, 0.0),
    ],
)
def test_hybrid_z_rate(offset, limit, expected):
    law = HybridLaw(Gains(lam_z=20.0, dt_s=0.04), MAX_RATE)
    assert law.z_rate(offset, limit) == pytest.approx(expected)
