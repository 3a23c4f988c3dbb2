"""Tests for core.servo.laws.gauss_newton: ViSP's vpServo law, -lam J^+ e with the current L_I."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.servo.laws import LAWS, Gains, Kinematics, LawInput
from core.servo.laws.gauss_newton import GaussNewtonLaw, pseudo_inverse_of_gram
from core.studies.scenarios import offsets_from_um_deg, scenario_config
from core.trial import ServoRunner
from tests.core.servo.laws.problems import MAX_RATE


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gram_pseudo_inverse_is_j_plus(seed):
    """H^+ J^T e = J^+ e for a full-rank J (eq. 3), as numpy's SVD pseudo-inverse gives it."""
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((300, 6)) * np.array([1.0, 2.0, 0.5, 30.0, 10.0, 3.0])
    e = rng.standard_normal(300)
    np.testing.assert_allclose(pseudo_inverse_of_gram(J.T @ J) @ (J.T @ e), np.linalg.pinv(J) @ e, rtol=1e-8)


def test_directions_below_the_singular_value_threshold_are_dropped():
    """A column 1e-8 of the others' scale is below ViSP's 1e-6 threshold: J^+ ignores it,
    as numpy's pinv with rcond=1e-6 does; at 1e-4 of the scale it is kept."""
    rng = np.random.default_rng(3)
    J = rng.standard_normal((200, 6))
    e = rng.standard_normal(200)
    for scale, kept in ((1e-8, False), (1e-4, True)):
        Js = J.copy()
        Js[:, 4] = J[:, 0] + scale * J[:, 4]  # nearly collinear with column 0
        x = pseudo_inverse_of_gram(Js.T @ Js) @ (Js.T @ e)
        np.testing.assert_allclose(x, np.linalg.pinv(Js, rcond=1e-6) @ e, rtol=1e-5, atol=1e-9)
        assert (np.abs(x[4]) > 10.0) == kept


def test_the_law_is_minus_lambda_j_plus_e_through_the_chain():
    rng = np.random.default_rng(4)
    L = rng.standard_normal((500, 6)) * np.array([1e3, 1e3, 1e2, 1e2, 1e2, 10.0])
    e = rng.standard_normal(500)
    R = np.eye(3)
    kin = Kinematics.at(R, np.array([0.0, 0.0, 0.1]), np.eye(6), np.array([0.0, 0.0, 0.1]))
    law = GaussNewtonLaw(Gains(), MAX_RATE)
    out = law.compute(LawInput(kin, L.T @ L, L.T @ e, 0, 1.0))
    J = -L @ kin.T_f
    nu = -law.gains.lam * np.linalg.pinv(J) @ e
    np.testing.assert_allclose(out.q_dot, kin.saturated_stage_rates(nu, MAX_RATE), rtol=1e-7)
    assert out.driven.all() and law.interaction == "current" and not law.z_from_gradient


def test_it_is_registered_and_a_trial_builds_l_from_the_current_image():
    assert LAWS["gauss-newton"] is GaussNewtonLaw
    cfg = scenario_config("paper-6dof", method="gauss-newton", noise=0.0, max_iterations=2,
                          start_offset=offsets_from_um_deg((20, -10, 0, 0, 0, 0.2)))
    runner = ServoRunner(cfg, one_core=True)
    assert runner.loop.photometric.mode == "current"
    list(runner.run())
    assert math.isfinite(runner.records[-1].eI_per_pixel)


def test_it_converges_from_a_small_offset_in_focus():
    """Near the goal, in focus, the undamped law converges (from 20 µm, 10 µm, 0.2°)."""
    cfg = scenario_config("paper-6dof", method="gauss-newton", max_iterations=120,
                          start_offset=offsets_from_um_deg((20, -10, 0, 0, 0, 0.2)))
    runner = ServoRunner(cfg)
    list(runner.run())
    err = runner.summary()["final_error"]
    assert runner.converged, runner.stop_reason
    assert max(abs(err[k]) for k in ("x_um", "y_um", "z_um")) < 0.1
    assert max(abs(err[k]) for k in ("rx_deg", "ry_deg", "rz_deg")) < 0.01
