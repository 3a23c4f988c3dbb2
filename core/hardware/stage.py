"""Simulated SmarPod-like 6-DoF parallel positioning stage (SmarAct SmarPod 70.42).

The pose ``q = (x, y, z, rx, ry, rz)`` (metres, radians) follows :mod:`core.geometry`:
``T_FP(q) = Trans(c + t) @ R(r) @ Trans(-c)`` with ``t = q[:3]``, ``r = q[3:]``,
``R = rotation_from_angles(r)`` and ``c`` the pivot point (metres, base frame F).

Frames: F is fixed to the base; its origin is the centre of the top plate's upper surface
at home, z up.  The platform frame P is attached to the top plate and coincides with F at
home (``q = 0``).

Kinematic model: a Gough-Stewart-style hexapod (six extensible legs between spherical
joints) sized like a SmarPod 70.42.  The real SmarPod uses piezo stick-slip positioners,
but the model only needs a well-conditioned parallel mechanism with a bounded workspace
that contains the Table I travel box of Cui et al. (ICRA 2015).

Default geometry (see :data:`BASE_RADIUS` and friends; assumption: values sized like a
SmarPod 70.42):

* base joints on a circle of radius 45 mm at z = -40 mm, in three pairs centred at
  90, 210 and 330 degrees, +-15 degrees about each pair centre;
* platform joints on a circle of radius 30 mm (top plate of ~70 mm diameter) at
  z = -5 mm in P (underside of a 5 mm thick plate), in three pairs centred at 30, 150 and
  270 degrees, +-15 degrees about each pair centre; for k = 0, 1, 2 and s = -1, +1, leg
  ``2k + (s + 1) / 2`` joins the base joint at ``90 + 120 k + 15 s`` degrees to the platform
  joint at ``90 + 120 k + 45 s`` degrees (the classic zig-zag layout);
* home leg length 42.56 mm, leg length range [27.0 mm, 61.0 mm].

A few corners of the Table I box (z = +3 mm with rx = +10 deg) need a leg longer than
``LEG_MAX`` and are refused; the measured workspace is in docs/history/hardware-and-studies.md.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from core.geometry import (
    Array,
    angular_rate_matrix,
    platform_transform,
    rotation_from_angles,
)

AXES: tuple[str, ...] = ("x", "y", "z", "rx", "ry", "rz")
"""Pose axis names, in pose-vector order."""

# Travel range and closed-loop resolution: Table I of Cui et al. (ICRA 2015), SI units.
TRAVEL_XY = 6e-3  # m, +-6 mm
TRAVEL_Z = 3e-3  # m, +-3 mm
TRAVEL_RXY = float(np.deg2rad(10.0))  # rad, +-10 deg
TRAVEL_RZ = float(np.deg2rad(20.0))  # rad, +-20 deg
RESOLUTION_TRANSLATION = 1e-9  # m, closed-loop resolution 1 nm
RESOLUTION_ROTATION = 1e-6  # rad, closed-loop resolution 1 urad
# Maximum speeds: assumption, of the order SmarAct quotes for the SmarPod 70.42 (a few mm/s).
MAX_SPEED_TRANSLATION = 5e-3  # m/s, 5 mm/s
MAX_SPEED_ROTATION = float(np.deg2rad(10.0))  # rad/s, 10 deg/s

# Default hexapod geometry and leg range, SI units (see the module docstring): assumption,
# sized like a SmarPod 70.42.
BASE_RADIUS = 45e-3  # m
BASE_JOINT_Z = -40e-3  # m, in F
BASE_HALF_ANGLE = float(np.deg2rad(15.0))  # rad, half spread of a base joint pair
PLATFORM_RADIUS = 30e-3  # m
PLATFORM_JOINT_Z = -5e-3  # m, in P
PLATFORM_HALF_ANGLE = float(np.deg2rad(45.0))  # rad, offset of a platform joint from its base pair centre
LEG_MIN = 27.0e-3  # m
LEG_MAX = 61.0e-3  # m
DEFAULT_PIVOT: tuple[float, float, float] = (0.0, 0.0, 0.5e-3)  # m, top of the paper's 0.5 mm die (Sec. IV-A)

_FK_TOLERANCE = 1e-12  # m, leg-length residual for forward kinematics
_FK_MAX_ITERATIONS = 50


class UnreachablePose(ValueError):
    """A pose outside the travel limits or the leg-length workspace."""

    def __init__(self, pose: ArrayLike, reason: str) -> None:
        self.pose = np.array(pose, dtype=float)
        self.reason = reason
        super().__init__(f"unreachable pose: {reason}")


def as_pose(q: ArrayLike) -> Array:
    """Validate and copy a pose (6,) of metres/radians; ValueError if malformed or non-finite."""
    arr = np.array(q, dtype=float)
    if arr.shape != (6,):
        raise ValueError(f"pose must have shape (6,), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"pose must be finite, got {AXES[i]} = {arr[i]}")
    return arr


def _as_point(c: ArrayLike) -> Array:
    arr = np.array(c, dtype=float)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"pivot must be a finite 3-vector in metres, got {c!r}")
    return arr


def format_axis_value(axis: int, value: float) -> str:
    """Human-readable pose component: micrometres for translations, degrees for rotations."""
    if axis < 3:
        return f"{value * 1e6:.3f} µm"
    return f"{np.rad2deg(value):.4f} deg"


def format_axis_excess(axis: int, excess: float) -> str:
    """How far past a limit, with the digits that show it (µm or degrees, 3 significant)."""
    return f"{excess * 1e6:.3g} µm" if axis < 3 else f"{np.rad2deg(excess):.3g} deg"


def _readonly(a: ArrayLike, shape: tuple[int, ...], name: str) -> Array:
    arr = np.array(a, dtype=float)
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be a finite array of shape {shape}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class StageLimits:
    """Per-axis travel limits and closed-loop resolution (Table I) and maximum speed (assumption).

    All fields are 6-tuples in pose order (x, y, z, rx, ry, rz): ``lower``/``upper`` in
    m and rad, ``resolution`` in m and rad, ``max_speed`` in m/s and rad/s.
    """

    lower: tuple[float, ...] = (-TRAVEL_XY, -TRAVEL_XY, -TRAVEL_Z, -TRAVEL_RXY, -TRAVEL_RXY, -TRAVEL_RZ)
    upper: tuple[float, ...] = (TRAVEL_XY, TRAVEL_XY, TRAVEL_Z, TRAVEL_RXY, TRAVEL_RXY, TRAVEL_RZ)
    resolution: tuple[float, ...] = (RESOLUTION_TRANSLATION,) * 3 + (RESOLUTION_ROTATION,) * 3
    max_speed: tuple[float, ...] = (MAX_SPEED_TRANSLATION,) * 3 + (MAX_SPEED_ROTATION,) * 3

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "resolution", "max_speed"):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != 6 or not all(np.isfinite(values)):
                raise ValueError(f"StageLimits.{name} must hold 6 finite values, got {values}")
            object.__setattr__(self, name, values)
        if not all(lo < hi for lo, hi in zip(self.lower, self.upper)):
            raise ValueError("StageLimits.lower must be below StageLimits.upper on every axis")
        if min(self.resolution) <= 0.0 or min(self.max_speed) <= 0.0:
            raise ValueError("StageLimits.resolution and max_speed must be positive")

    @property
    def lower_array(self) -> Array:
        """Lower limits (6,), m and rad."""
        return np.array(self.lower)

    @property
    def upper_array(self) -> Array:
        """Upper limits (6,), m and rad."""
        return np.array(self.upper)

    def contains(self, pose: ArrayLike) -> bool:
        """True if the pose is finite and inside the closed travel box."""
        q = np.asarray(pose, dtype=float)
        return bool(np.isfinite(q).all() and (q >= self.lower_array).all() and (q <= self.upper_array).all())

    def clamp(self, pose: ArrayLike) -> Array:
        """Pose clipped to the travel box (NaN components stay NaN)."""
        return np.clip(np.asarray(pose, dtype=float), self.lower_array, self.upper_array)

    def violation(self, pose: ArrayLike) -> str:
        """Description of the first axis outside the box ("" if inside)."""
        q = np.asarray(pose, dtype=float)
        for i, (v, lo, hi) in enumerate(zip(q, self.lower, self.upper)):
            if not np.isfinite(v):
                return f"{AXES[i]} is not finite ({v})"
            if v < lo:
                return (
                    f"{AXES[i]} = {format_axis_value(i, v)} below lower limit {format_axis_value(i, lo)} "
                    f"by {format_axis_excess(i, lo - v)}"
                )
            if v > hi:
                return (
                    f"{AXES[i]} = {format_axis_value(i, v)} above upper limit {format_axis_value(i, hi)} "
                    f"by {format_axis_excess(i, v - hi)}"
                )
        return ""

    def quantise(self, pose: ArrayLike) -> Array:
        """Pose rounded to the closed-loop resolution (1 nm, 1 urad).

        Components inside the travel box stay inside it: a rounding that would cross a limit
        (e.g. +-10 deg is not a whole number of urad) takes the adjacent in-range step.
        """
        q = np.asarray(pose, dtype=float)
        res = np.array(self.resolution)
        lo, hi = self.lower_array, self.upper_array
        inside = (q >= lo) & (q <= hi)
        steps = np.rint(q / res)
        for _ in range(3):
            value = steps * res
            steps = np.where(inside & (value > hi), steps - 1.0, steps)
            steps = np.where(inside & (value < lo), steps + 1.0, steps)
        return steps * res

    def move_duration(self, start: ArrayLike, end: ArrayLike) -> float:
        """Duration (s) of a move: max over axes of |end - start| / max_speed."""
        delta = np.abs(np.asarray(end, dtype=float) - np.asarray(start, dtype=float))
        return float(np.max(delta / np.array(self.max_speed)))


def joint_circle(radius: float, z: float, centres: Array, offset: float) -> Array:
    """Joint positions (6, 3), metres: pairs at ``centre -+ offset`` on a horizontal circle."""
    angles = np.array([c + s * offset for c in centres for s in (-1.0, 1.0)])
    return np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.full(6, z)])


_PAIR_CENTRES = np.deg2rad([90.0, 210.0, 330.0])


def default_base_joints() -> Array:
    """SmarPod-70.42-sized base joints b_i (6, 3) in F, metres."""
    return joint_circle(BASE_RADIUS, BASE_JOINT_Z, _PAIR_CENTRES, BASE_HALF_ANGLE)


def default_platform_joints() -> Array:
    """SmarPod-70.42-sized platform joints p_i (6, 3) in P, metres."""
    return joint_circle(PLATFORM_RADIUS, PLATFORM_JOINT_Z, _PAIR_CENTRES, PLATFORM_HALF_ANGLE)


@dataclass(frozen=True, eq=False)
class HexapodGeometry:
    """Gough-Stewart 6-leg model: joints (metres), leg range (metres), pivot (metres, in F).

    ``base_joints[i]`` (in F) and ``platform_joints[i]`` (in P) are the two ends of leg i.
    Arrays are stored read-only; use :func:`dataclasses.replace` to derive a variant.
    """

    base_joints: Array = field(default_factory=default_base_joints)
    platform_joints: Array = field(default_factory=default_platform_joints)
    leg_min: float = LEG_MIN
    leg_max: float = LEG_MAX
    pivot: Array = field(default_factory=lambda: np.array(DEFAULT_PIVOT))

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_joints", _readonly(self.base_joints, (6, 3), "base_joints"))
        object.__setattr__(self, "platform_joints", _readonly(self.platform_joints, (6, 3), "platform_joints"))
        object.__setattr__(self, "pivot", _readonly(self.pivot, (3,), "pivot"))
        object.__setattr__(self, "leg_min", float(self.leg_min))
        object.__setattr__(self, "leg_max", float(self.leg_max))
        if not 0.0 < self.leg_min < self.leg_max:
            raise ValueError(f"need 0 < leg_min < leg_max, got {self.leg_min}, {self.leg_max}")

    def with_pivot(self, c: ArrayLike) -> HexapodGeometry:
        """Same mechanism with another pivot point (metres, in F)."""
        return dataclasses.replace(self, pivot=_as_point(c))

    def platform_transform(self, q: ArrayLike) -> Array:
        """T_FP(q) (4x4): platform frame P in base frame F."""
        return platform_transform(np.asarray(q, dtype=float), self.pivot)

    def platform_joints_world(self, q: ArrayLike) -> Array:
        """Platform joint positions (6, 3) in F at pose q, metres."""
        T = self.platform_transform(q)
        return self.platform_joints @ T[:3, :3].T + T[:3, 3]

    def leg_vectors(self, q: ArrayLike) -> Array:
        """Leg vectors (6, 3) from base joint to platform joint, in F, metres."""
        return self.platform_joints_world(q) - self.base_joints

    def leg_lengths(self, q: ArrayLike) -> Array:
        """Closed-form inverse kinematics: leg lengths (6,), metres."""
        return np.linalg.norm(self.leg_vectors(q), axis=1)

    def pose_rate_jacobian(self, q: ArrayLike) -> Array:
        """J_n(q) (6x6, eq. 4): dq/dt -> twist (v of the point at c + t, w), both in F."""
        q = np.asarray(q, dtype=float)
        J = np.eye(6)
        J[3:, 3:] = angular_rate_matrix(q[3:])
        return J

    def leg_jacobian(self, q: ArrayLike) -> Array:
        """6x6 map from the platform twist (v at c + t, w; in F) to leg rates dl/dt (m/s)."""
        q = np.asarray(q, dtype=float)
        joints = self.platform_joints_world(q)
        legs = joints - self.base_joints
        n = legs / np.linalg.norm(legs, axis=1)[:, None]
        lever = joints - (self.pivot + q[:3])
        return np.hstack([n, np.cross(lever, n)])

    def kinematic_jacobian(self, q: ArrayLike) -> Array:
        """dl/dq (6x6): leg_jacobian(q) @ pose_rate_jacobian(q)."""
        return self.leg_jacobian(q) @ self.pose_rate_jacobian(q)

    def forward_kinematics(
        self,
        lengths: ArrayLike,
        initial_guess: ArrayLike | None = None,
        tolerance: float = _FK_TOLERANCE,
        max_iterations: int = _FK_MAX_ITERATIONS,
    ) -> Array:
        """Pose q (6,) whose leg lengths match ``lengths`` (metres) to ``tolerance`` (m).

        Damped Newton iteration on ``leg_lengths(q) - lengths`` with the kinematic Jacobian,
        starting from ``initial_guess`` (home by default).  Raises ValueError if it does not
        converge (e.g. lengths outside the assembly space, or a singular Jacobian).
        """
        target = np.array(lengths, dtype=float)
        if target.shape != (6,) or not np.isfinite(target).all():
            raise ValueError(f"leg lengths must be 6 finite values in metres, got {lengths!r}")
        q = np.zeros(6) if initial_guess is None else as_pose(initial_guess)
        residual = self.leg_lengths(q) - target
        error = float(np.max(np.abs(residual)))
        for _ in range(max_iterations):
            if error < tolerance:
                return q
            try:
                step = np.linalg.solve(self.kinematic_jacobian(q), residual)
            except np.linalg.LinAlgError as exc:
                raise ValueError(f"forward kinematics hit a singular Jacobian at q = {q}") from exc
            scale = 1.0
            while True:
                candidate = q - scale * step
                cand_residual = self.leg_lengths(candidate) - target
                cand_error = float(np.max(np.abs(cand_residual)))
                if cand_error < error or scale < 1e-3:
                    break
                scale *= 0.5
            if not np.isfinite(cand_error):
                break
            q, residual, error = candidate, cand_residual, cand_error
        if error < tolerance:
            return q
        raise ValueError(
            f"forward kinematics did not converge: leg-length residual {error * 1e6:.3g} µm "
            f"after {max_iterations} iterations (tolerance {tolerance * 1e6:.3g} µm)"
        )

    def leg_violation(self, q: ArrayLike) -> str:
        """Description of the first leg outside [leg_min, leg_max] ("" if none)."""
        for i, length in enumerate(self.leg_lengths(q)):
            if length < self.leg_min:
                return f"leg {i} length {length * 1e6:.3f} µm below l_min {self.leg_min * 1e6:.3f} µm"
            if length > self.leg_max:
                return f"leg {i} length {length * 1e6:.3f} µm above l_max {self.leg_max * 1e6:.3f} µm"
        return ""

    def reachable(self, q: ArrayLike, limits: StageLimits | None = None) -> tuple[bool, str]:
        """(True, "") if q is inside ``limits`` (Table I by default) and every leg is in range.

        Otherwise (False, reason) naming the first violated axis or leg with value and limit.
        """
        limits = StageLimits() if limits is None else limits
        arr = np.asarray(q, dtype=float)
        if arr.shape != (6,):
            return False, f"pose must have shape (6,), got {arr.shape}"
        reason = limits.violation(arr) or self.leg_violation(arr)
        return reason == "", reason

    def reachable_corner_fraction(self, limits: StageLimits | None = None) -> float:
        """Fraction of the 64 corners of the travel box that are reachable."""
        limits = StageLimits() if limits is None else limits
        corners = list(itertools.product(*zip(limits.lower, limits.upper)))
        return sum(self.reachable(np.array(c), limits)[0] for c in corners) / len(corners)


class SimulatedHexapod:
    """Deterministic kinematic simulation of the hexapod, implementing :class:`core.servo.devices.Stage`."""

    def __init__(self, geometry: HexapodGeometry | None = None, limits: StageLimits | None = None) -> None:
        self._geometry = HexapodGeometry() if geometry is None else geometry
        self._limits = StageLimits() if limits is None else limits
        self._pose = np.zeros(6)
        ok, reason = self._geometry.reachable(self._pose, self._limits)
        if not ok:
            raise ValueError(f"home pose is unreachable with this geometry: {reason}")

    @property
    def geometry(self) -> HexapodGeometry:
        """Kinematic model, including the current pivot."""
        return self._geometry

    @property
    def limits(self) -> StageLimits:
        """Travel limits, resolution and speeds."""
        return self._limits

    @property
    def pivot(self) -> Array:
        """Pivot point c (3,), metres, in F."""
        return self._geometry.pivot.copy()

    def pose(self) -> Array:
        """Current pose (6,), metres and radians."""
        return self._pose.copy()

    def reachable(self, q: ArrayLike) -> tuple[bool, str]:
        """(whether pose ``q`` is within the travel limits and the leg workspace, why not)."""
        return self._geometry.reachable(q, self._limits)

    def pose_rate_jacobian(self, q: ArrayLike) -> Array:
        """J_n(q) of eq. 4: stage pose rates -> platform twist at the pivot, in F."""
        return self._geometry.pose_rate_jacobian(q)

    def leg_lengths(self) -> Array:
        """Leg lengths (6,) at the current pose, metres."""
        return self._geometry.leg_lengths(self._pose)

    def platform_transform(self) -> Array:
        """T_FP (4x4) at the current pose."""
        return self._geometry.platform_transform(self._pose)

    def move_to(self, q: ArrayLike) -> float:
        """Blocking move to q (metres, radians), quantised to 1 nm / 1 urad; returns duration (s).

        Raises ValueError for malformed or non-finite q, UnreachablePose if q is outside the
        travel limits or the leg workspace; in both cases the pose is unchanged.
        """
        target = as_pose(q)
        ok, reason = self._geometry.reachable(target, self._limits)
        if not ok:
            raise UnreachablePose(target, reason)
        quantised = self._limits.quantise(target)
        ok, reason = self._geometry.reachable(quantised, self._limits)
        if not ok:
            raise UnreachablePose(target, f"{reason} after rounding to the closed-loop resolution")
        duration = self._limits.move_duration(self._pose, quantised)
        self._pose = quantised
        return duration

    def set_pivot(self, c: ArrayLike) -> None:
        """Move the pivot point to c (metres, in F) without moving the platform.

        The pose is re-expressed about the new pivot (rotation unchanged, translation
        ``t' = t + (I - R)(c_old - c)``; identical at home).  Refused with UnreachablePose,
        leaving pivot and pose unchanged, if the re-expressed pose leaves the travel limits.
        """
        new_pivot = _as_point(c)
        R = rotation_from_angles(self._pose[3:])
        t_new = self._pose[:3] + (np.eye(3) - R) @ (self._geometry.pivot - new_pivot)
        new_pose = np.concatenate([t_new, self._pose[3:]])
        new_geometry = self._geometry.with_pivot(new_pivot)
        ok, reason = new_geometry.reachable(new_pose, self._limits)
        if not ok:
            raise UnreachablePose(new_pose, f"{reason} (re-expressed about pivot {new_pivot.tolist()} m)")
        self._geometry = new_geometry
        self._pose = new_pose
