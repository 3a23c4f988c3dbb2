"""Control laws: Levenberg-Marquardt-like law (eq. 5), hybrid law (eqs. 27-28), eye-to-hand mapping (eq. 4).

A control law knows nothing of images: it receives L^T L and L^T e of the intensity feature
(the normal equations) and the scalar e_G, L_G of the gradient feature, and returns stage pose
rates q_dot (m/s, rad/s) in the stage's pose coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.geometry import twist_transform

Array = NDArray[np.float64]
INTENSITY_AXES = (0, 1, 3, 4, 5)
"""Stage axes (x, y, rx, ry, rz) the hybrid law drives from image intensity (eq. 27)."""


@dataclass(frozen=True)
class Gains:
    """Gains of eqs. 5 and 28. ``lam`` and ``lam_z`` in 1/s; ``mu`` dimensionless.

    mu follows ViSP's schedule: ``mu`` until ``mu_switch_iteration``, then ``mu_final``.
    """

    lam: float = 20.0
    lam_z: float = 20.0
    mu: float = 0.01
    mu_final: float = 1e-4
    mu_switch_iteration: int = 30
    dt_s: float = 0.04
    """Sampling period: the pose setpoint advances by q_dot * dt each iteration."""

    def __post_init__(self) -> None:
        for name in ("lam", "lam_z", "mu", "mu_final", "dt_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"gain {name} must be a finite number >= 0, got {v}")
        if self.dt_s <= 0:
            raise ValueError("dt_s must be > 0")

    def mu_at(self, iteration: int) -> float:
        return self.mu if iteration < self.mu_switch_iteration else self.mu_final


def levenberg_marquardt_rate(H: Array, g: Array, lam: float, mu: float) -> Array:
    """Eq. 5: q_dot = -lam (H + mu diag(H))^-1 g with H = J^T J and g = J^T e."""
    A = H + mu * np.diag(np.diag(H))
    return -lam * np.linalg.solve(A, g)


def saturate(rate: Array, max_rate: Array) -> Array:
    """Scale the whole vector by one factor so no component exceeds its limit (ViSP's rule)."""
    ratio = float(np.max(np.abs(rate) / max_rate))
    return rate / ratio if ratio > 1.0 else rate


def feature_to_stage_jacobian(R_cF: Array, p_c_pivot: Array, J_n: Array) -> Array:
    """A = cV_F J_n(q) (eq. 4): stage pose rates -> object twist in the camera frame.

    ``p_c_pivot`` is the current pivot position in camera coordinates (m), the reference point
    of J_n's twist. The camera's relative velocity is v = -A q_dot, so J_s = -L_s A.
    """
    return twist_transform(R_cF, p_c_pivot) @ J_n


def joint_normal_equations(LtL: Array, Lte: Array, A: Array) -> tuple[Array, Array]:
    """H = J^T J and J^T e for J = -L A (eqs. 4, 27) from the feature's L^T L and L^T e."""
    return A.T @ LtL @ A, -(A.T @ Lte)


@dataclass
class ControlOutput:
    q_dot: Array
    """Stage pose rates (m/s, rad/s), saturated."""
    remaining: Array
    """Undamped Gauss-Newton estimate of the remaining pose error (m, rad), for stop rules."""
    remaining_std: Array
    """Noise-level standard deviation of ``remaining`` (from the residual and H^-1)."""


def _gauss_newton_estimate(H: Array, g: Array, residual_var: float) -> tuple[Array, Array]:
    Hinv = np.linalg.pinv(H)
    return Hinv @ g, np.sqrt(np.maximum(np.diag(Hinv) * residual_var, 0.0))


class IntensityLaw:
    """Photometric 6-DoF LM law of the baseline [10]: eq. 5 with J_s = -L_I cV_F J_n (eq. 4)."""

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)

    def compute(self, H: Array, g: Array, iteration: int, residual_var: float) -> ControlOutput:
        gn = self.gains
        q_dot = levenberg_marquardt_rate(H, g, gn.lam, gn.mu_at(iteration))
        remaining, std = _gauss_newton_estimate(H, g, residual_var)
        return ControlOutput(saturate(q_dot, self.max_rate), remaining, std)


class HybridLaw:
    """Hybrid law: eq. 5 on the 5 intensity axes (eq. 27), eq. 28 on z.

    The z rate is z_dot = -lam_z e_G / L_G (eq. 28), limited so that one step never exceeds the
    distance to focus implied by the blur (``z_step_limit_m``, from eq. 15) nor the stage speed.
    """

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)
        self._axes = np.array(INTENSITY_AXES)

    def z_rate(self, e_G: float, L_G: float, z_step_limit_m: float) -> float:
        if L_G == 0.0 or not np.isfinite(L_G):
            return 0.0
        z_dot = -self.gains.lam_z * e_G / L_G
        limit = min(z_step_limit_m / self.gains.dt_s, self.max_rate[2])
        return float(np.clip(z_dot, -limit, limit))

    def compute(self, H: Array, g: Array, e_G: float, L_G: float, z_step_limit_m: float,
                iteration: int, residual_var: float) -> ControlOutput:
        gn = self.gains
        ix = np.ix_(self._axes, self._axes)
        H5, g5 = H[ix], g[self._axes]
        q5 = saturate(levenberg_marquardt_rate(H5, g5, gn.lam, gn.mu_at(iteration)), self.max_rate[self._axes])
        q_dot = np.zeros(6)
        q_dot[self._axes] = q5
        q_dot[2] = self.z_rate(e_G, L_G, z_step_limit_m)
        rem5, std5 = _gauss_newton_estimate(H5, g5, residual_var)
        remaining, std = np.zeros(6), np.zeros(6)
        remaining[self._axes], std[self._axes] = rem5, std5
        remaining[2] = q_dot[2] / gn.lam_z if gn.lam_z > 0 else 0.0
        return ControlOutput(q_dot, remaining, std)
