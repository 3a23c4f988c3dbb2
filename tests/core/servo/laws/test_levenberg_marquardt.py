"""Tests for core.servo.laws.levenberg_marquardt: the LM step (eq. 5) and the observability gate."""

from __future__ import annotations

import numpy as np
import pytest

from core.servo.laws import Gains
from core.servo.laws.levenberg_marquardt import (
    gated_rate,
    levenberg_marquardt_rate,
    misfit_variance,
    observable_axes,
    rotation_gate,
)
from tests.core.servo.laws.problems import GATE, _random_problem


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("mu", [0.0, 1e-4, 0.01, 1.0])
def test_levenberg_marquardt_rate_is_eq_5(seed, mu):
    J, e = _random_problem(seed)
    H = J.T @ J
    lam = 7.0
    expected = -lam * np.linalg.inv(H + mu * np.diag(np.diag(H))) @ (J.T @ e)
    np.testing.assert_allclose(
        levenberg_marquardt_rate(H, J.T @ e, lam, mu), expected, rtol=1e-9, atol=1e-14
    )


def test_mu_to_zero_is_gauss_newton():
    """mu -> 0: q_dot -> -lambda J^+ e (eq. 3)."""
    J, e = _random_problem(3)
    gn = -2.0 * np.linalg.lstsq(J, e, rcond=None)[0]
    for mu, tol in ((1e-4, 1e-3), (1e-8, 1e-7), (0.0, 1e-10)):
        q = levenberg_marquardt_rate(J.T @ J, J.T @ e, 2.0, mu)
        assert np.linalg.norm(q - gn) <= tol * np.linalg.norm(gn)
    # damping pulls the step towards the gradient direction and shortens it
    assert np.linalg.norm(
        levenberg_marquardt_rate(J.T @ J, J.T @ e, 2.0, 10.0)
    ) < np.linalg.norm(gn)


# ----------------------------------------------------------------------------------------
# saturation
# ----------------------------------------------------------------------------------------


def test_observable_axes_keeps_all_when_well_conditioned():
    H = np.diag([1e14] * 3 + [1e10] * 3)
    assert observable_axes(H, 1.0, GATE).all()


def test_observable_axes_drops_a_weak_axis():
    H = np.diag([1e14, 1e14, 1e2, 1e10, 1e10, 1e10])  # z: std 0.1 m >> 50 µm
    np.testing.assert_array_equal(observable_axes(H, 1.0, GATE), [1, 1, 0, 1, 1, 1])
    # the gate scales with the noise: quieter images make z observable again
    assert observable_axes(H, 1e-10, GATE).all()


def test_observable_axes_keeps_an_axis_weak_only_through_coupling():
    """x and ry nearly collinear: both ill-determined jointly; dropping ry (worse ratio) frees x."""
    rng = np.random.default_rng(4)
    J = rng.standard_normal((500, 6)) * np.array([1e6] * 3 + [1e4] * 3)
    J[:, 4] = 2.5e4 * J[:, 0] / 1e6 + 10.0 * rng.standard_normal(
        500
    )  # ry ~ x, badly separable
    H = J.T @ J
    std_joint = np.sqrt(np.diag(np.linalg.inv(H)))
    assert std_joint[0] > GATE[0] and std_joint[4] > GATE[4]
    assert std_joint[4] / GATE[4] > std_joint[0] / GATE[0]
    keep = observable_axes(H, 1.0, GATE)
    np.testing.assert_array_equal(keep, [1, 1, 1, 1, 0, 1])


def test_gated_rate_solves_the_observable_sub_problem():
    J, e = _random_problem(5)
    H, g = J.T @ J, J.T @ e
    keep = np.array([1, 1, 0, 1, 0, 1], bool)
    q = gated_rate(H, g, 3.0, 0.01, keep)
    idx = np.flatnonzero(keep)
    np.testing.assert_allclose(
        q[idx], levenberg_marquardt_rate(H[np.ix_(idx, idx)], g[idx], 3.0, 0.01)
    )
    assert q[2] == 0 and q[4] == 0
    assert np.all(gated_rate(H, g, 3.0, 0.01, np.zeros(6, bool)) == 0)


# ----------------------------------------------------------------------------------------
# Gains
# ----------------------------------------------------------------------------------------


def test_misfit_variance_is_what_the_fit_leaves_unexplained():
    rng = np.random.default_rng(3)
    L = rng.normal(size=(20000, 6))
    x = rng.normal(size=6)
    LtL, exact = L.T @ L, L @ x
    assert misfit_variance(
        exact @ exact, exact.size, LtL, L.T @ exact
    ) == pytest.approx(0.0, abs=1e-9)
    noisy = exact + rng.normal(0.0, 2.0, exact.size)
    assert misfit_variance(
        noisy @ noisy, noisy.size, LtL, L.T @ noisy
    ) == pytest.approx(4.0, rel=0.05)


def test_rotation_gate_shrinks_only_the_rotations_and_only_beyond_the_noise():
    gate = Gains().gate()
    np.testing.assert_array_equal(rotation_gate(gate, 2.0, 1.0), gate)
    np.testing.assert_array_equal(rotation_gate(gate, 2.0, 2.0), gate)
    shrunk = rotation_gate(gate, 1.0, 4.0)
    np.testing.assert_allclose(shrunk[3:], 0.5 * gate[3:])
    np.testing.assert_array_equal(shrunk[:3], gate[:3])
