"""Tests for core.servo.control: the LM law (eq. 5), saturation, axis gating, the eye-to-hand chain (eq. 4)
and the hybrid z law (eq. 28)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.geometry import rotation_from_angles
from core.hardware.stage import HexapodGeometry, StageLimits
from core.servo.control import (
    INTENSITY_AXES,
    Gains,
    HybridLaw,
    IntensityLaw,
    Kinematics,
    gated_rate,
    levenberg_marquardt_rate,
    misfit_variance,
    observable_axes,
    rotation_gate,
    saturate,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=40)
MAX_RATE = np.array(StageLimits().max_speed)


def _random_problem(seed, n=200):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((n, 6)) * np.array([1.0, 2.0, 0.5, 30.0, 10.0, 3.0])
    e = rng.standard_normal(n)
    return J, e


# ----------------------------------------------------------------------------------------
# eq. 5
# ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("mu", [0.0, 1e-4, 0.01, 1.0])
def test_levenberg_marquardt_rate_is_eq_5(seed, mu):
    J, e = _random_problem(seed)
    H = J.T @ J
    lam = 7.0
    expected = -lam * np.linalg.inv(H + mu * np.diag(np.diag(H))) @ (J.T @ e)
    np.testing.assert_allclose(levenberg_marquardt_rate(H, J.T @ e, lam, mu), expected, rtol=1e-9, atol=1e-14)


def test_mu_to_zero_is_gauss_newton():
    """mu -> 0: q_dot -> -lambda J^+ e (eq. 3)."""
    J, e = _random_problem(3)
    gn = -2.0 * np.linalg.lstsq(J, e, rcond=None)[0]
    for mu, tol in ((1e-4, 1e-3), (1e-8, 1e-7), (0.0, 1e-10)):
        q = levenberg_marquardt_rate(J.T @ J, J.T @ e, 2.0, mu)
        assert np.linalg.norm(q - gn) <= tol * np.linalg.norm(gn)
    # damping pulls the step towards the gradient direction and shortens it
    assert np.linalg.norm(levenberg_marquardt_rate(J.T @ J, J.T @ e, 2.0, 10.0)) < np.linalg.norm(gn)


# ----------------------------------------------------------------------------------------
# saturation
# ----------------------------------------------------------------------------------------

rate6 = st.tuples(*[st.floats(-1.0, 1.0)] * 6).map(np.array)
limits6 = st.tuples(*[st.floats(1e-3, 1.0)] * 6).map(np.array)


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
            np.testing.assert_allclose(out[g], rate[g] / ratio, rtol=1e-12)  # same direction
            assert np.max(np.abs(out[g]) / limit[g]) == pytest.approx(1.0)  # on the limit
    assert saturate(rate, limit) is not rate


def test_saturate_groups_are_independent():
    out = saturate(np.array([1e-3, 0, 0, 10.0, 0, 0]), MAX_RATE)
    np.testing.assert_array_equal(out[:3], [1e-3, 0, 0])  # a huge rotation does not freeze x
    assert out[3] == pytest.approx(MAX_RATE[3])


# ----------------------------------------------------------------------------------------
# observable axes and gating
# ----------------------------------------------------------------------------------------

GATE = np.array([50e-6] * 3 + [1e-3] * 3)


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
    J[:, 4] = 2.5e4 * J[:, 0] / 1e6 + 10.0 * rng.standard_normal(500)  # ry ~ x, badly separable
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
    np.testing.assert_allclose(q[idx], levenberg_marquardt_rate(H[np.ix_(idx, idx)], g[idx], 3.0, 0.01))
    assert q[2] == 0 and q[4] == 0
    assert np.all(gated_rate(H, g, 3.0, 0.01, np.zeros(6, bool)) == 0)


# ----------------------------------------------------------------------------------------
# Gains
# ----------------------------------------------------------------------------------------

@SETTINGS
@given(name=st.sampled_from(["lam", "lam_z", "mu", "mu_final", "dt_s"]),
       value=st.one_of(st.floats(max_value=-1e-12), st.sampled_from([math.nan, math.inf, -math.inf])))
def test_gains_reject_negative_or_non_finite(name, value):
    with pytest.raises(ValueError):
        Gains(**{name: value})


def test_gains_reject_zero_period_and_accept_zero_gains():
    with pytest.raises(ValueError):
        Gains(dt_s=0.0)
    g = Gains(lam=0.0, lam_z=0.0, mu=0.0)
    assert g.mu_at(0) == 0.0 and g.mu_at(g.mu_switch_iteration) == g.mu_final


@SETTINGS
@given(name=st.sampled_from(["lam", "lam_z"]), lam_dt=st.floats(1.0 + 1e-9, 1e6), dt=st.floats(1e-3, 1.0))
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
    np.testing.assert_array_equal(g.gate(), [g.gate_translation_m] * 3 + [g.gate_rotation_rad] * 3)


# ----------------------------------------------------------------------------------------
# Kinematics (eq. 4)
# ----------------------------------------------------------------------------------------

def _random_kinematics(seed):
    rng = np.random.default_rng(seed)
    q = np.r_[rng.uniform(-1e-3, 1e-3, 3), rng.uniform(-0.1, 0.1, 3)]
    J_n = HexapodGeometry().pose_rate_jacobian(q)
    R_cF = np.diag([1.0, -1.0, -1.0]) @ rotation_from_angles(rng.uniform(-0.05, 0.05, 3))
    return Kinematics.at(R_cF, rng.uniform(-0.01, 0.1, 3), J_n, np.array([0.0, 0.0, 0.1]))


@pytest.mark.parametrize("seed", [0, 1])
def test_stage_rates_inverts_A(seed):
    kin = _random_kinematics(seed)
    nu = np.random.default_rng(10 + seed).standard_normal(6) * 1e-3
    np.testing.assert_allclose(kin.A @ kin.stage_rates(nu), kin.T_f @ nu, rtol=1e-10, atol=1e-16)


@pytest.mark.parametrize("seed", [0, 1])
def test_kinematics_normal_equations(seed):
    kin = _random_kinematics(seed)
    rng = np.random.default_rng(20 + seed)
    L = rng.standard_normal((300, 6)) * np.array([1e3, 1e3, 1e1, 1e2, 1e2, 1e1])
    e = rng.standard_normal(300)
    J = -L @ kin.T_f
    H, g = kin.normal_equations(L.T @ L, L.T @ e)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-9 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(g, J.T @ e, rtol=1e-10, atol=1e-9 * np.abs(J.T @ e).max())


@pytest.mark.parametrize("q", [
    np.zeros(6),
    np.array([150e-6, -300e-6, 800e-6, 0.03, -0.05, 0.2]),
    np.array([-2e-3, 1e-3, -1.5e-3, -0.12, 0.08, -0.3]),
])
def test_eye_to_hand_chain_matches_finite_differences_of_the_die_pose(flat_microscope, q):
    """Stage pose rates -> view-centred object twist, against FD of die_in_camera over q.

    nu = T_f^-1 A q_dot must be (velocity of the die point at the view centre, angular velocity),
    both in camera coordinates; A q_dot alone is the twist at the camera origin.
    """
    m = flat_microscope
    stage_geometry = HexapodGeometry()
    assert np.allclose(m.pivot_m, stage_geometry.pivot)
    pivot_c = (m.T_cF @ np.r_[stage_geometry.pivot + q[:3], 1.0])[:3]
    f = np.array([0.0, 0.0, m.config.optics.projection_distance_m])
    kin = Kinematics.at(m.T_cF[:3, :3], pivot_c, stage_geometry.pose_rate_jacobian(q), f)
    rng = np.random.default_rng(1)
    T0 = m.die_in_camera(q)
    for _ in range(3):
        q_dot = np.r_[rng.standard_normal(3) * 1e-3, rng.standard_normal(3) * 0.05]
        h = 1e-5
        dT = (m.die_in_camera(q + h * q_dot) - m.die_in_camera(q - h * q_dot)) / (2 * h)
        w = dT[:3, :3] @ T0[:3, :3].T
        w = np.array([w[2, 1], w[0, 2], w[1, 0]])
        vel = lambda X: (dT @ (np.linalg.inv(T0) @ np.r_[X, 1.0]))[:3]  # die point now at X
        nu = np.linalg.solve(kin.T_f, kin.A @ q_dot)
        scale = np.abs(q_dot[:3]).max() + 0.1 * np.abs(q_dot[3:]).max()
        np.testing.assert_allclose(nu[:3], vel(f), atol=1e-6 * scale)
        np.testing.assert_allclose(nu[3:], w, atol=1e-8)
        np.testing.assert_allclose((kin.A @ q_dot)[:3], vel(np.zeros(3)), atol=1e-6 * scale)
        np.testing.assert_allclose(kin.stage_rates(nu), q_dot, rtol=1e-9, atol=1e-15)


@SETTINGS
@given(seed=st.integers(0, 10_000), scale=st.sampled_from([1e-4, 1e-2, 1.0, 30.0]))
def test_saturated_stage_rates_realise_the_group_saturated_view_twist(seed, scale):
    """The stage moves along the saturated view-centred twist (a positive multiple of it) and
    within every speed limit, however far the pivot is from the view."""
    kin = _random_kinematics(seed)
    nu = np.random.default_rng(seed).standard_normal(6) * scale * np.array([5e-3] * 3 + [0.17] * 3)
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
    kin = Kinematics.at(np.diag([1.0, -1.0, -1.0]), np.array([-3e-3, 1e-3, 0.1]), J_n, np.array([0.0, 0.0, 0.1]))
    nu = np.array([0.0, 0.0, 0.0, 0.0, 0.0, math.radians(77.0)])
    realised = np.linalg.solve(kin.T_f, kin.A @ kin.saturated_stage_rates(nu, MAX_RATE))
    np.testing.assert_allclose(realised[:3], 0.0, atol=1e-12)  # the view centre does not move
    assert realised[5] == pytest.approx(MAX_RATE[5])
    stage_side = np.linalg.solve(kin.T_f, kin.A @ saturate(kin.stage_rates(nu), MAX_RATE))
    assert np.hypot(*stage_side[:2]) > 2e-3  # saturating the stage rates instead: > 2 mm/s at the view


# ----------------------------------------------------------------------------------------
# the laws
# ----------------------------------------------------------------------------------------

def _law_inputs(seed):
    kin = _random_kinematics(seed)
    rng = np.random.default_rng(30 + seed)
    L = rng.standard_normal((2000, 6)) * np.array([1e4, 1e4, 1e2, 1e3, 1e3, 1e2])
    e = rng.standard_normal(2000)
    return kin, L.T @ L, L.T @ e


def test_intensity_law_is_saturated_eq_5_through_the_chain():
    kin, LtL, Lte = _law_inputs(0)
    gains = Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf)
    out = IntensityLaw(gains, MAX_RATE).compute(kin, LtL, Lte, 0, 1.0)
    H, g = kin.normal_equations(LtL, Lte)
    nu = -gains.lam * np.linalg.solve(H + gains.mu * np.diag(np.diag(H)), g)
    np.testing.assert_allclose(out.q_dot, kin.saturated_stage_rates(nu, MAX_RATE), rtol=1e-8)
    np.testing.assert_allclose(out.remaining, np.linalg.solve(H, g), rtol=1e-6)
    np.testing.assert_allclose(out.remaining_std, np.sqrt(np.diag(np.linalg.inv(H))), rtol=1e-6)


def test_hybrid_law_ignores_the_vz_column_and_takes_z_from_G():
    kin, LtL, Lte = _law_inputs(1)
    gains = Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf)
    law = HybridLaw(gains, MAX_RATE)
    out = law.compute(kin, LtL, Lte, 30e-6, 1e-3, 0, 1.0)
    # perturbing everything L_I says about the vz column changes nothing
    LtL2, Lte2 = LtL.copy(), Lte.copy()
    LtL2[2, :] *= 3.0
    LtL2[:, 2] *= 3.0
    Lte2[2] += 1e6
    out2 = law.compute(kin, LtL2, Lte2, 30e-6, 1e-3, 0, 1.0)
    np.testing.assert_allclose(out2.q_dot, out.q_dot, rtol=1e-9, atol=1e-15)
    # z gets eq. 28 on top of the intensity part's (chain-induced) z
    ax = list(INTENSITY_AXES)
    H, g = kin.normal_equations(LtL, Lte)
    nu = np.zeros(6)
    nu[ax] = -gains.lam * np.linalg.solve(H[np.ix_(ax, ax)] + gains.mu * np.diag(np.diag(H)[ax]), g[ax])
    base = kin.saturated_stage_rates(nu, MAX_RATE)
    assert out.q_dot[2] == pytest.approx(base[2] - gains.lam_z * 30e-6, rel=1e-9)
    np.testing.assert_allclose(np.delete(out.q_dot, 2), np.delete(base, 2), rtol=1e-9)


def test_hybrid_law_takes_a_known_z_offset_out_of_its_five_axes():
    """An error made by a twist r (view-centred axes) with r_z = -(stage z - focus): told that
    offset, the 5-axis estimate is r's own; not told, the image scaling leaks into x, y, tilts."""
    kin, LtL, _ = _law_inputs(3)
    H, _ = kin.normal_equations(LtL, np.zeros(6))
    r = np.array([2e-6, -1e-6, -3e-6, 1e-5, -2e-5, 5e-6])
    Lte = -np.linalg.solve(kin.T_f.T, H @ r)  # so that kin.normal_equations gives g = H r
    law = HybridLaw(Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE)
    ax = list(INTENSITY_AXES)
    told = law.compute(kin, LtL, Lte, 0.0, 1e-3, 0, 1.0, z_known_m=-r[2])
    np.testing.assert_allclose(told.remaining[ax], r[ax], rtol=1e-6, atol=1e-15)
    blind = law.compute(kin, LtL, Lte, 0.0, 1e-3, 0, 1.0)
    assert np.max(np.abs(blind.remaining[ax] - r[ax]) / np.abs(r[ax])) > 1e-3


def test_hybrid_law_takes_out_a_measured_z_response_instead_of_the_model_s():
    """An error e = e_5 + z_known * response, where the image's measured z response is not
    L_I's vz column: told the response's L^T, the 5-axis estimate is e_5's own; with the
    model's column instead the difference leaks into x, y and the tilts."""
    kin, LtL, _ = _law_inputs(4)
    H, _ = kin.normal_equations(LtL, np.zeros(6))
    r5 = np.array([2e-6, -1e-6, 0.0, 1e-5, -2e-5, 5e-6])
    Lte_r5 = -np.linalg.solve(kin.T_f.T, H @ r5)  # kin.normal_equations gives g = H r5
    response_Lte = np.random.default_rng(4).standard_normal(6) * np.abs(Lte_r5).max() * 1e5
    z_known = 3.2e-6
    law = HybridLaw(Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE)
    ax = list(INTENSITY_AXES)
    Lte = Lte_r5 + z_known * response_Lte
    told = law.compute(kin, LtL, Lte, 0.0, 1e-3, 0, 1.0, z_known_m=z_known, z_response_Lte=response_Lte)
    np.testing.assert_allclose(told.remaining[ax], r5[ax], rtol=1e-6, atol=1e-15)
    model = law.compute(kin, LtL, Lte, 0.0, 1e-3, 0, 1.0, z_known_m=z_known)
    assert np.max(np.abs(model.remaining[ax] - r5[ax]) / np.abs(r5[ax])) > 1e-2


def test_hybrid_law_drives_x_y_from_a_coarse_offset_and_keeps_the_rest():
    """Given a coarse registration's (x, y) offset, the twist's x, y are -lam times it, its
    rotations and the stage's z rate are the law's own, and the offset is the reported estimate."""
    kin, LtL, Lte = _law_inputs(5)
    law = HybridLaw(Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE)
    offset = np.array([3e-6, -2e-6])  # small: no saturation
    own = law.compute(kin, LtL, Lte, 1e-6, 1e-3, 0, 1.0)
    told = law.compute(kin, LtL, Lte, 1e-6, 1e-3, 0, 1.0, xy_coarse_m=offset)
    np.testing.assert_array_equal(told.remaining[:2], offset)
    nu_own = np.linalg.solve(kin.T_f, kin.A @ (own.q_dot - law.z_rate(1e-6, 1e-3) * np.eye(6)[2]))
    nu_told = np.linalg.solve(kin.T_f, kin.A @ (told.q_dot - law.z_rate(1e-6, 1e-3) * np.eye(6)[2]))
    np.testing.assert_allclose(nu_told[:2], -law.gains.lam * offset, rtol=1e-9)
    np.testing.assert_allclose(nu_told[2:], nu_own[2:], rtol=1e-9, atol=1e-18)


def test_laws_report_the_axes_they_drove():
    """``driven`` is the observability gate's verdict (eq. 5 runs on those axes only); the
    hybrid's z is G's and always driven."""
    kin, LtL, Lte = _law_inputs(2)
    assert IntensityLaw(Gains(gate_translation_m=math.inf, gate_rotation_rad=math.inf), MAX_RATE).compute(
        kin, LtL, Lte, 0, 1.0).driven.all()
    tight = Gains(gate_translation_m=math.inf, gate_rotation_rad=1e-9)  # no rotation passes
    out = IntensityLaw(tight, MAX_RATE).compute(kin, LtL, Lte, 0, 1.0)
    np.testing.assert_array_equal(out.driven, [1, 1, 1, 0, 0, 0])
    out = HybridLaw(tight, MAX_RATE).compute(kin, LtL, Lte, 30e-6, 1e-3, 0, 1.0)
    np.testing.assert_array_equal(out.driven, [1, 1, 1, 0, 0, 0])
    H, _ = kin.normal_equations(LtL, Lte)
    ax = list(INTENSITY_AXES)
    np.testing.assert_array_equal(out.driven[ax], observable_axes(H[np.ix_(ax, ax)], 1.0, tight.gate()[ax]))


@pytest.mark.parametrize("offset, limit, expected", [
    (10e-6, 1.0, -20.0 * 10e-6),  # -lam_z dZ
    (-10e-6, 1.0, 20.0 * 10e-6),
    (1e-3, 4e-6, -4e-6 / 0.04),  # one step never exceeds the step limit
    (-1.0, 1.0, 5e-3),  # nor the stage speed
    (math.nan, 1.0, 0.0),
    (math.inf, 1.0, 0.0),
])
def test_hybrid_z_rate(offset, limit, expected):
    law = HybridLaw(Gains(lam_z=20.0, dt_s=0.04), MAX_RATE)
    assert law.z_rate(offset, limit) == pytest.approx(expected)


def test_misfit_variance_is_what_the_fit_leaves_unexplained():
    rng = np.random.default_rng(3)
    L = rng.normal(size=(20000, 6))
    x = rng.normal(size=6)
    LtL, exact = L.T @ L, L @ x
    assert misfit_variance(exact @ exact, exact.size, LtL, L.T @ exact) == pytest.approx(0.0, abs=1e-9)
    noisy = exact + rng.normal(0.0, 2.0, exact.size)
    assert misfit_variance(noisy @ noisy, noisy.size, LtL, L.T @ noisy) == pytest.approx(4.0, rel=0.05)


def test_rotation_gate_shrinks_only_the_rotations_and_only_beyond_the_noise():
    gate = Gains().gate()
    np.testing.assert_array_equal(rotation_gate(gate, 2.0, 1.0), gate)
    np.testing.assert_array_equal(rotation_gate(gate, 2.0, 2.0), gate)
    shrunk = rotation_gate(gate, 1.0, 4.0)
    np.testing.assert_allclose(shrunk[3:], 0.5 * gate[3:])
    np.testing.assert_array_equal(shrunk[:3], gate[:3])
