"""Tests for core.servo.laws.base: gains, saturation and the eye-to-hand chain (eq. 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.hardware.stage import HexapodGeometry
from core.servo.laws import Gains, Kinematics
from core.servo.laws.base import saturate
from tests.core.servo.laws.problems import MAX_RATE, SETTINGS, _random_kinematics, limits6, rate6


@SETTINGS
@given(rate=rate6, limit=limits6, scale=st.sampled_from([1e-3, 1.0, 100.0]))
def test_saturate_keeps_each_group_direction_within_limits(rate, limit, scale):
    rate = rate * scale
    out = saturate(rate, limit)
    assert np.all(np.abs(out) <= limit * (1 + 1e-12))
    for g in (slice(0, 3), slice(3, 6)):
        ratio = np.max(np.abs(rate[g]) / limit[g])
        if ratio <= 1.0:
            np.testing.assert_array_equal(out[g], rate[g])  # untouched group
        else:
            np.testing.assert_allclose(
                out[g], rate[g] / ratio, rtol=1e-12
            )  # same direction
            assert np.max(np.abs(out[g]) / limit[g]) == pytest.approx(
                1.0
            )  # on the limit
    assert saturate(rate, limit) is not rate


def test_saturate_groups_are_independent():
    out = saturate(np.array([1e-3, 0, 0, 10.0, 0, 0]), MAX_RATE)
    np.testing.assert_array_equal(
        out[:3], [1e-3, 0, 0]
    )  # a huge rotation does not freeze x
    assert out[3] == pytest.approx(MAX_RATE[3])


# ----------------------------------------------------------------------------------------
# observable axes and gating
# ----------------------------------------------------------------------------------------


@SETTINGS
@given(
    name=st.sampled_from(["lam", "lam_z", "mu", "mu_final", "dt_s"]),
    value=st.one_of(
        st.floats(max_value=-1e-12), st.sampled_from([math.nan, math.inf, -math.inf])
    ),
)
def test_gains_reject_negative_or_non_finite(name, value):
    with pytest.raises(ValueError):
        Gains(**{name: value})


def test_gains_reject_zero_period_and_accept_zero_gains():
    with pytest.raises(ValueError):
        Gains(dt_s=0.0)
    g = Gains(lam=0.0, lam_z=0.0, mu=0.0)
    assert g.mu_at(0) == 0.0 and g.mu_at(g.mu_switch_iteration) == g.mu_final


@SETTINGS
@given(
    name=st.sampled_from(["lam", "lam_z"]),
    lam_dt=st.floats(1.0 + 1e-9, 1e6),
    dt=st.floats(1e-3, 1.0),
)
def test_gains_reject_a_step_past_the_estimated_error(name, lam_dt, dt):
    """lam dt > 1 moves past the estimated error each step (measured: lam = 30/s at dt = 0.04 s
    leaves paper-6dof in a limit cycle; 25/s converges)."""
    within = dict(lam=0.5 / dt, lam_z=0.5 / dt, dt_s=dt)
    with pytest.raises(ValueError, match=f"gain {name} .* above 1/dt"):
        Gains(**{**within, name: lam_dt / dt})
    assert getattr(Gains(**{**within, name: 1.0 / dt}), name) == pytest.approx(1.0 / dt)


def test_mu_schedule_and_gate():
    g = Gains(mu=0.01, mu_final=1e-4, mu_switch_iteration=5)
    assert [g.mu_at(k) for k in (0, 4, 5, 100)] == [0.01, 0.01, 1e-4, 1e-4]
    np.testing.assert_array_equal(
        g.gate(), [g.gate_translation_m] * 3 + [g.gate_rotation_rad] * 3
    )


# ----------------------------------------------------------------------------------------
# Kinematics (eq. 4)
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_stage_rates_inverts_A(seed):
    kin = _random_kinematics(seed)
    nu = np.random.default_rng(10 + seed).standard_normal(6) * 1e-3
    np.testing.assert_allclose(
        kin.A @ kin.stage_rates(nu), kin.T_f @ nu, rtol=1e-10, atol=1e-16
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_kinematics_normal_equations(seed):
    kin = _random_kinematics(seed)
    rng = np.random.default_rng(20 + seed)
    L = rng.standard_normal((300, 6)) * np.array([1e3, 1e3, 1e1, 1e2, 1e2, 1e1])
    e = rng.standard_normal(300)
    J = -L @ kin.T_f
    H, g = kin.normal_equations(L.T @ L, L.T @ e)
    np.testing.assert_allclose(
        H, J.T @ J, rtol=1e-10, atol=1e-9 * np.abs(J.T @ J).max()
    )
    np.testing.assert_allclose(
        g, J.T @ e, rtol=1e-10, atol=1e-9 * np.abs(J.T @ e).max()
    )


@pytest.mark.parametrize(
    "q",
    [
        np.zeros(6),
        np.array([150e-6, -300e-6, 800e-6, 0.03, -0.05, 0.2]),
        np.array([-2e-3, 1e-3, -1.5e-3, -0.12, 0.08, -0.3]),
    ],
)
def test_eye_to_hand_chain_matches_finite_differences_of_the_die_pose(
    flat_microscope, q
):
    """Stage pose rates -> view-centred object twist, against FD of die_in_camera over q.

    nu = T_f^-1 A q_dot must be (velocity of the die point at the view centre, angular velocity),
    both in camera coordinates; A q_dot alone is the twist at the camera origin.
    """
    m = flat_microscope
    stage_geometry = HexapodGeometry()
    assert np.allclose(m.pivot_m, stage_geometry.pivot)
    pivot_c = (m.T_cF @ np.r_[stage_geometry.pivot + q[:3], 1.0])[:3]
    f = np.array([0.0, 0.0, m.config.optics.projection_distance_m])
    kin = Kinematics.at(
        m.T_cF[:3, :3], pivot_c, stage_geometry.pose_rate_jacobian(q), f
    )
    rng = np.random.default_rng(1)
    T0 = m.die_in_camera(q)
    for _ in range(3):
        q_dot = np.r_[rng.standard_normal(3) * 1e-3, rng.standard_normal(3) * 0.05]
        h = 1e-5
        dT = (m.die_in_camera(q + h * q_dot) - m.die_in_camera(q - h * q_dot)) / (2 * h)
        w = dT[:3, :3] @ T0[:3, :3].T
        w = np.array([w[2, 1], w[0, 2], w[1, 0]])
        vel = lambda X: (dT @ (np.linalg.inv(T0) @ np.r_[X, 1.0]))[
            :3
        ]  # die point now at X
        nu = np.linalg.solve(kin.T_f, kin.A @ q_dot)
        scale = np.abs(q_dot[:3]).max() + 0.1 * np.abs(q_dot[3:]).max()
        np.testing.assert_allclose(nu[:3], vel(f), atol=1e-6 * scale)
        np.testing.assert_allclose(nu[3:], w, atol=1e-8)
        np.testing.assert_allclose(
            (kin.A @ q_dot)[:3], vel(np.zeros(3)), atol=1e-6 * scale
        )
        np.testing.assert_allclose(kin.stage_rates(nu), q_dot, rtol=1e-9, atol=1e-15)


@SETTINGS
@given(seed=st.integers(0, 10_000), scale=st.sampled_from([1e-4, 1e-2, 1.0, 30.0]))
def test_saturated_stage_rates_realise_the_group_saturated_view_twist(seed, scale):
    """The stage moves along the saturated view-centred twist (a positive multiple of it) and
    within every speed limit, however far the pivot is from the view."""
    kin = _random_kinematics(seed)
    nu = (
        np.random.default_rng(seed).standard_normal(6)
        * scale
        * np.array([5e-3] * 3 + [0.17] * 3)
    )
    q_dot = kin.saturated_stage_rates(nu, MAX_RATE)
    assert np.all(np.abs(q_dot) <= MAX_RATE * (1 + 1e-9))
    realised = np.linalg.solve(kin.T_f, kin.A @ q_dot)
    wanted = saturate(nu, MAX_RATE)
    k = float(realised @ wanted) / float(wanted @ wanted)
    assert 0 < k <= 1 + 1e-9
    np.testing.assert_allclose(realised, k * wanted, rtol=1e-7, atol=1e-12 * scale)


def test_a_saturated_rotation_keeps_its_centre_on_the_view():
    """A huge rz estimate about a pivot 3.2 mm from the view: held to the rotation limit, the
    stage must not keep the whole lever-arm translation that the unsaturated rate needed."""
    J_n = HexapodGeometry().pose_rate_jacobian(np.zeros(6))
    kin = Kinematics.at(
        np.diag([1.0, -1.0, -1.0]),
        np.array([-3e-3, 1e-3, 0.1]),
        J_n,
        np.array([0.0, 0.0, 0.1]),
    )
    nu = np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.radians(77.0)])
    realised = np.linalg.solve(kin.T_f, kin.A @ kin.saturated_stage_rates(nu, MAX_RATE))
    np.testing.assert_allclose(
        realised[:3], 0.0, atol=1e-12
    )  # the view centre does not move
    assert realised[5] == pytest.approx(MAX_RATE[5])
    stage_side = np.linalg.solve(
        kin.T_f, kin.A @ saturate(kin.stage_rates(nu), MAX_RATE)
    )
    assert (
        np.hypot(*stage_side[:2]) > 2e-3
    )  # saturating the stage rates instead: > 2 mm/s at the view


# ----------------------------------------------------------------------------------------
# the laws
# ----------------------------------------------------------------------------------------
