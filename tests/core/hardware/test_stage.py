"""Tests for core.hardware.stage: kinematics, Jacobians, limits, quantisation and the simulated stage."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core.geometry import rotation_from_angles
from core.hardware.stage import (
    AXES,
    HexapodGeometry,
    SimulatedHexapod,
    StageLimits,
    UnreachablePose,
)
from core.servo.devices import Stage

LIMITS = StageLimits()
GEOMETRY = HexapodGeometry()
LOWER = np.array(LIMITS.lower)
UPPER = np.array(LIMITS.upper)
RES = np.array(LIMITS.resolution)
SPEED = np.array(LIMITS.max_speed)


def _box_pose(fraction: float = 1.0) -> st.SearchStrategy[np.ndarray]:
    axes = [st.floats(fraction * lo, fraction * hi) for lo, hi in zip(LIMITS.lower, LIMITS.upper)]
    return st.tuples(*axes).map(np.array)


def _command_axis(lo: float, hi: float) -> st.SearchStrategy[float]:
    span = hi - lo
    return st.one_of(
        st.floats(lo, hi),
        st.floats(lo - span, hi + span),
        st.sampled_from([lo, hi, math.nextafter(hi, math.inf), math.nextafter(lo, -math.inf)]),
        st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300]),
    )


_CORNERS = [np.array(c) for c in itertools.product(*zip(LIMITS.lower, LIMITS.upper))]
_LEG_LIMITED_CORNERS = [c for c in _CORNERS if GEOMETRY.leg_violation(c)]
# Poses near the corners where a leg exceeds l_max, to exercise the leg-length limit.
_NEAR_LEG_LIMIT = st.builds(
    lambda corner, scale: corner * np.array(scale),
    st.sampled_from(_LEG_LIMITED_CORNERS),
    st.tuples(*[st.floats(0.8, 1.0)] * 6),
)
_COMMAND = st.one_of(
    st.tuples(*[_command_axis(lo, hi) for lo, hi in zip(LIMITS.lower, LIMITS.upper)]).map(np.array),
    st.sampled_from(_CORNERS),
    _NEAR_LEG_LIMIT,
    _box_pose(),
)


def _vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2.0


def _is_quantised(q: np.ndarray) -> bool:
    steps = q / RES
    return bool(np.all(np.abs(steps - np.rint(steps)) < 1e-6))


# --- limits, quantisation, duration -------------------------------------------------------


def test_table_i_limits_in_si_units() -> None:
    assert LOWER == pytest.approx([-6e-3, -6e-3, -3e-3, -np.deg2rad(10), -np.deg2rad(10), -np.deg2rad(20)])
    assert UPPER == pytest.approx(-LOWER)
    assert RES == pytest.approx([1e-9] * 3 + [1e-6] * 3)
    assert SPEED == pytest.approx([5e-3] * 3 + [np.deg2rad(10)] * 3)


def test_contains_and_clamp() -> None:
    assert LIMITS.contains(np.zeros(6))
    assert LIMITS.contains(UPPER) and LIMITS.contains(LOWER)
    outside = np.array([7e-3, -7e-3, 0.0, 0.0, 0.0, -1.0])
    assert not LIMITS.contains(outside)
    assert not LIMITS.contains(np.array([0, 0, 0, 0, 0, np.nan]))
    clamped = LIMITS.clamp(outside)
    assert LIMITS.contains(clamped)
    assert clamped == pytest.approx([6e-3, -6e-3, 0.0, 0.0, 0.0, -np.deg2rad(20)])


def test_quantise_to_nm_and_urad() -> None:
    q = np.array([1.2345678e-3, -2.0000004e-6, 1.5e-10, 0.0123456789, -0.1000004, 0.2])
    expected = np.array([1.234568e-3, -2.0e-6, 0.0, 0.012346, -0.1, 0.2])
    assert LIMITS.quantise(q) == pytest.approx(expected, abs=1e-15)
    assert _is_quantised(LIMITS.quantise(q))


def test_quantise_keeps_limit_values_inside() -> None:
    # +-10 deg and +-20 deg are not whole numbers of microradians.
    for q in (UPPER, LOWER):
        quantised = LIMITS.quantise(q)
        assert LIMITS.contains(quantised)
        assert _is_quantised(quantised)
        assert np.all(np.abs(quantised - q) <= RES)


@settings(derandomize=True, max_examples=200)
@given(_box_pose())
def test_quantise_property(q: np.ndarray) -> None:
    quantised = LIMITS.quantise(q)
    assert _is_quantised(quantised)
    assert LIMITS.contains(quantised)
    assert np.all(np.abs(quantised - q) <= RES * (1.0 + 1e-9))


def test_move_duration_uses_max_speed() -> None:
    stage = SimulatedHexapod()
    assert stage.move_to(np.zeros(6)) == 0.0
    assert stage.move_to([1e-3, 0, 0, 0, 0, 0]) == pytest.approx(0.2)  # 1 mm at 5 mm/s
    assert stage.move_to([1e-3, 0, 0, 0, 0, np.deg2rad(5)]) == pytest.approx(0.5, rel=1e-5)  # 5 deg at 10 deg/s
    # Slowest axis wins: 2 mm in z (0.4 s) vs 1 deg in rx (0.1 s).
    assert stage.move_to([1e-3, 0, 2e-3, np.deg2rad(1), 0, np.deg2rad(5)]) == pytest.approx(0.4)
    assert stage.move_to(np.zeros(6)) == pytest.approx(0.5, rel=1e-5)


@settings(derandomize=True, max_examples=100)
@given(_box_pose(0.6), _box_pose(0.6))
def test_move_duration_property(a: np.ndarray, b: np.ndarray) -> None:
    stage = SimulatedHexapod()
    stage.move_to(a)
    start = stage.pose()
    duration = stage.move_to(b)
    assert duration == pytest.approx(float(np.max(np.abs(stage.pose() - start) / SPEED)), rel=1e-12, abs=1e-15)
    # Quantisation moves each endpoint by at most one resolution step.
    assert duration == pytest.approx(float(np.max(np.abs(b - a) / SPEED)), abs=float(np.max(2 * RES / SPEED)))


# --- kinematics -------------------------------------------------------------------------


def test_home_geometry() -> None:
    lengths = GEOMETRY.leg_lengths(np.zeros(6))
    assert lengths == pytest.approx(np.full(6, lengths[0]))
    assert GEOMETRY.leg_min < lengths[0] < GEOMETRY.leg_max
    assert GEOMETRY.pivot == pytest.approx([0.0, 0.0, 0.5e-3])
    assert np.all(GEOMETRY.base_joints[:, 2] < 0.0)
    assert np.max(np.linalg.norm(GEOMETRY.platform_joints[:, :2], axis=1)) <= 35e-3
    assert GEOMETRY.platform_transform(np.zeros(6)) == pytest.approx(np.eye(4))


def test_platform_transform_convention() -> None:
    q = np.array([1e-3, -2e-3, 0.5e-3, 0.05, -0.08, 0.2])
    T = GEOMETRY.platform_transform(q)
    c = GEOMETRY.pivot
    R = rotation_from_angles(q[3:])
    assert T[:3, :3] == pytest.approx(R)
    # The pivot's platform point ends at c + t.
    assert T[:3, :3] @ c + T[:3, 3] == pytest.approx(c + q[:3], abs=1e-15)


def test_reachable_corner_fraction_is_documented_value() -> None:
    assert GEOMETRY.reachable_corner_fraction() == pytest.approx(60 / 64)


def test_single_axis_extremes_reachable() -> None:
    for i in range(6):
        for value in (LIMITS.lower[i], LIMITS.upper[i]):
            q = np.zeros(6)
            q[i] = value
            assert GEOMETRY.reachable(q) == (True, "")


@settings(derandomize=True, max_examples=200)
@given(_box_pose())
def test_inverse_forward_round_trip(q: np.ndarray) -> None:
    assume(GEOMETRY.reachable(q)[0])
    recovered = GEOMETRY.forward_kinematics(GEOMETRY.leg_lengths(q))
    assert np.max(np.abs(recovered[:3] - q[:3])) <= 1e-9
    assert np.max(np.abs(recovered[3:] - q[3:])) <= 1e-6
    assert np.max(np.abs(GEOMETRY.leg_lengths(recovered) - GEOMETRY.leg_lengths(q))) < 1e-12


def test_forward_kinematics_rejects_impossible_lengths() -> None:
    with pytest.raises(ValueError, match="did not converge"):
        GEOMETRY.forward_kinematics(np.full(6, 1e-3))
    with pytest.raises(ValueError):
        GEOMETRY.forward_kinematics(np.full(5, 40e-3))
    with pytest.raises(ValueError):
        GEOMETRY.forward_kinematics(np.array([40e-3] * 5 + [np.nan]))


@settings(derandomize=True, max_examples=100)
@given(_box_pose(), st.tuples(*[st.floats(-1, 1)] * 6).map(np.array))
def test_pose_rate_jacobian_matches_finite_differences(q: np.ndarray, direction: np.ndarray) -> None:
    assume(np.linalg.norm(direction) > 1e-3)
    dq = direction / np.linalg.norm(direction)
    h = 1e-6
    T_plus = GEOMETRY.platform_transform(q + h * dq)
    T_minus = GEOMETRY.platform_transform(q - h * dq)
    T0 = GEOMETRY.platform_transform(q)
    body_point = np.append(GEOMETRY.pivot, 1.0)  # the platform point currently at c + t
    v = ((T_plus - T_minus) @ body_point)[:3] / (2 * h)
    w = _vee((T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ T0[:3, :3].T)
    twist_fd = np.concatenate([v, w])
    twist = GEOMETRY.pose_rate_jacobian(q) @ dq
    assert np.linalg.norm(twist - twist_fd) <= 1e-6 * np.linalg.norm(twist)


@settings(derandomize=True, max_examples=100)
@given(_box_pose())
def test_leg_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    analytic = GEOMETRY.leg_jacobian(q) @ GEOMETRY.pose_rate_jacobian(q)
    assert GEOMETRY.kinematic_jacobian(q) == pytest.approx(analytic)
    for j in range(6):
        h = 1e-7 if j < 3 else 1e-6
        e = np.zeros(6)
        e[j] = h
        fd = (GEOMETRY.leg_lengths(q + e) - GEOMETRY.leg_lengths(q - e)) / (2 * h)
        assert np.linalg.norm(analytic[:, j] - fd) <= 1e-6 * np.linalg.norm(analytic[:, j])


def test_leg_jacobian_along_known_twist() -> None:
    # Pure rotation about the pivot's world z axis at 0.1 rad/s: T(s) = Rz(0.1 s) T0 (about c + t).
    q = np.array([2e-3, -1e-3, 1e-3, 0.05, -0.04, 0.1])
    w = np.array([0.0, 0.0, 0.1])
    h = 1e-5

    def lengths_at(s: float) -> np.ndarray:
        qs = q.copy()
        qs[5] += w[2] * s  # Rz(a) Rz(b) Ry Rx = Rz(a + b) Ry Rx; centre c + t is fixed
        return GEOMETRY.leg_lengths(qs)

    fd = (lengths_at(h) - lengths_at(-h)) / (2 * h)
    predicted = GEOMETRY.leg_jacobian(q) @ np.concatenate([np.zeros(3), w])
    assert predicted == pytest.approx(fd, rel=1e-6)


# --- reachability and the simulated stage -------------------------------------------------


def test_reachable_reasons_name_axis_and_units() -> None:
    ok, reason = GEOMETRY.reachable(np.array([6.5e-3, 0, 0, 0, 0, 0]))
    assert not ok and reason.startswith("x = 6500.000 µm") and "6000.000 µm" in reason
    ok, reason = GEOMETRY.reachable(np.array([0, 0, 0, 0, -np.deg2rad(12), 0]))
    assert not ok and reason.startswith("ry = -12.0000 deg") and "-10.0000 deg" in reason
    unreachable = [c for c in _CORNERS if not GEOMETRY.reachable(c)[0]]
    assert len(unreachable) == len(_LEG_LIMITED_CORNERS) == 4
    assert all(c[2] == LIMITS.upper[2] and c[3] == LIMITS.upper[3] for c in unreachable)
    ok, reason = GEOMETRY.reachable(unreachable[0])
    assert not ok and reason.startswith("leg ") and "l_max" in reason and "µm" in reason


def test_stage_protocol_and_home() -> None:
    stage = SimulatedHexapod()
    assert isinstance(stage, Stage)
    assert stage.pose() == pytest.approx(np.zeros(6))
    assert stage.limits == LIMITS
    assert stage.pivot == pytest.approx([0.0, 0.0, 0.5e-3])
    assert stage.leg_lengths() == pytest.approx(GEOMETRY.leg_lengths(np.zeros(6)))


def test_move_to_rejects_bad_input_without_moving() -> None:
    stage = SimulatedHexapod()
    stage.move_to([1e-3, 0, 0, 0, 0, 0])
    before = stage.pose()
    for bad in ([0, 0, 0, 0, 0, np.nan], [np.inf, 0, 0, 0, 0, 0], [0, 0, 0], [[0] * 6]):
        with pytest.raises(ValueError) as info:
            stage.move_to(bad)
        assert not isinstance(info.value, UnreachablePose) and str(info.value)
        assert np.array_equal(stage.pose(), before)
    with pytest.raises(UnreachablePose, match=r"^unreachable pose: z = ") as unreachable:
        stage.move_to([0, 0, 4e-3, 0, 0, 0])
    assert "\n" not in str(unreachable.value)
    assert np.array_equal(stage.pose(), before)


@settings(derandomize=True, max_examples=150)
@given(st.lists(_COMMAND, min_size=1, max_size=15))
def test_random_commands_never_pass_a_limit(commands: list[np.ndarray]) -> None:
    stage = SimulatedHexapod()
    for command in commands:
        before = stage.pose()
        try:
            duration = stage.move_to(command)
        except (UnreachablePose, ValueError) as error:
            message = str(error)
            assert message and "\n" not in message
            assert np.array_equal(stage.pose(), before)
            finite = bool(np.isfinite(command).all())
            assert isinstance(error, UnreachablePose) == finite
            if finite:
                assert not GEOMETRY.reachable(command)[0]
        else:
            assert GEOMETRY.reachable(command)[0]
            assert duration >= 0.0 and math.isfinite(duration)
            assert np.all(np.abs(stage.pose() - command) <= RES * (1.0 + 1e-9))
        pose = stage.pose()
        assert LIMITS.contains(pose)
        assert GEOMETRY.reachable(pose) == (True, "")
        assert _is_quantised(pose)


def test_set_pivot_at_home_and_away() -> None:
    stage = SimulatedHexapod()
    stage.set_pivot([0.0, 0.0, 2e-3])
    assert stage.pivot == pytest.approx([0.0, 0.0, 2e-3])
    assert stage.pose() == pytest.approx(np.zeros(6))
    stage.move_to([1e-3, 0, 0, np.deg2rad(3), 0, np.deg2rad(5)])
    T_before = stage.platform_transform()
    lengths_before = stage.leg_lengths()
    stage.set_pivot([1e-3, -2e-3, 0.0])
    assert stage.platform_transform() == pytest.approx(T_before, abs=1e-15)
    assert stage.leg_lengths() == pytest.approx(lengths_before, abs=1e-15)
    assert stage.pose()[3:] == pytest.approx([np.deg2rad(3), 0, np.deg2rad(5)], abs=1e-6)


def test_set_pivot_refused_if_pose_would_leave_limits() -> None:
    stage = SimulatedHexapod()
    stage.move_to([0, 0, 0, np.deg2rad(10) - 1e-5, 0, 0])
    pose, pivot = stage.pose(), stage.pivot
    with pytest.raises(UnreachablePose, match="y = "):
        stage.set_pivot([0.0, 0.0, -0.1])  # 100 mm below: re-expressed y is ~17 mm
    assert np.array_equal(stage.pose(), pose) and np.array_equal(stage.pivot, pivot)
    with pytest.raises(ValueError):
        stage.set_pivot([0.0, np.nan, 0.0])


def test_dataclasses_are_frozen() -> None:
    with pytest.raises(AttributeError):
        LIMITS.lower = (0.0,) * 6  # type: ignore[misc]
    with pytest.raises(AttributeError):
        GEOMETRY.leg_max = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        GEOMETRY.pivot[0] = 1.0
    assert AXES == ("x", "y", "z", "rx", "ry", "rz")
