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
    """At most 1 / dt_s (25/s): a step may remove at most the whole estimated error."""
    lam_z: float = 20.0
    mu: float = 0.01
    mu_final: float = 1e-4
    mu_switch_iteration: int = 30
    dt_s: float = 0.04
    """Sampling period: the pose setpoint advances by q_dot * dt each iteration."""
    gate_translation_m: float = 50e-6
    gate_rotation_rad: float = 0.05 * np.pi / 180
    """An axis is driven only while the noise std of its estimate is below this (inf = always).

    Under heavy blur the image cannot tell rx, ry from x, y (keystone is a second-order
    effect); driving them there only lets noise and model error tilt the die.
    """

    def gate(self) -> Array:
        return np.array([self.gate_translation_m] * 3 + [self.gate_rotation_rad] * 3)

    def __post_init__(self) -> None:
        for name in ("lam", "lam_z", "mu", "mu_final", "dt_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"gain {name} must be a finite number >= 0, got {v}")
        if self.dt_s <= 0:
            raise ValueError("dt_s must be > 0")
        for name in ("lam", "lam_z"):
            if getattr(self, name) * self.dt_s > 1.0:
                raise ValueError(f"gain {name} = {getattr(self, name):g}/s is above 1/dt = {1 / self.dt_s:g}/s: one "
                                 "step would move past the estimated error and the sampled loop overshoots "
                                 "(at 30/s paper-6dof ends in a limit cycle)")

    def mu_at(self, iteration: int) -> float:
        return self.mu if iteration < self.mu_switch_iteration else self.mu_final


def levenberg_marquardt_rate(H: Array, g: Array, lam: float, mu: float) -> Array:
    """Eq. 5: q_dot = -lam (H + mu diag(H))^-1 g with H = J^T J and g = J^T e."""
    A = H.copy()
    A.flat[:: len(H) + 1] *= 1.0 + mu
    return -lam * np.linalg.solve(A, g)


def observable_axes(H: Array, noise_var: float, gate: Array, H_inv: Array | None = None) -> NDArray[np.bool_]:
    """Axes whose estimate has a noise std below ``gate`` once the worse axes are held fixed.

    Drops the axis with the largest std / gate ratio and re-evaluates the rest, so an axis
    that is only ill-determined through its coupling to a dropped one (x through ry) stays.
    ``H_inv``: H^-1 if the caller has it already (saves the first inversion).
    """
    keep = np.ones(len(gate), bool)
    while keep.any():
        idx = np.flatnonzero(keep)
        inv = H_inv if H_inv is not None and keep.all() else _inverse(H[np.ix_(idx, idx)])
        std = np.sqrt(np.maximum(np.diag(inv) * noise_var, 0.0))
        ratio = std / gate[idx]
        worst = int(np.argmax(ratio))
        if ratio[worst] <= 1.0:
            break
        keep[idx[worst]] = False
    return keep


def rotation_gate(gate: Array, noise_var: float, misfit_var: float) -> Array:
    """The observability gate with the rotations held to the fit's misfit as well as to the noise.

    The gate compares an estimate's noise std with ``gate``; rx, ry, rz are also held back
    while the image differs from the model (I* blurred and smoothed) by more than noise: their
    gate shrinks by sqrt(noise_var / misfit_var). Under heavy blur the rotations are estimated
    from model error rather than noise, and a rate drawn from it runs at the stage's speed limit:
    with the sensor noise at 0.3 the tilt of a target at x 1.5, y 0.5 mm ran to the stage's limit,
    and from the paper-6dof start to a target at (-3, -1) mm the rz estimate was -25 to -38 deg
    against a true error of at most 2 deg and rz ran to its 20 deg limit. The translations are
    left to the noise gate: x, y and z are what heavy blur still shows (held to the misfit, the
    intensity-only law no longer converged from 2.8 mm below focus)."""
    out = np.array(gate, float)
    if misfit_var > noise_var > 0:
        out[3:6] *= np.sqrt(noise_var / misfit_var)
    return out


def misfit_variance(ete: float, n: int, LtL: Array, Lte: Array, n_params: int = 6) -> float:
    """Per-pixel variance of the least-squares residual of e on L_I, (e.e - Lte^T LtL^-1 Lte) / (N - 6),
    from ``ete`` = e.e over the ``n`` feature pixels (the caller has it already for e_I^2)."""
    try:
        explained = float(Lte @ np.linalg.solve(LtL, Lte))
    except np.linalg.LinAlgError:
        explained = 0.0
    return max(ete - explained, 0.0) / max(n - n_params, 1)


def gated_rate(H: Array, g: Array, lam: float, mu: float, observable: NDArray[np.bool_]) -> Array:
    """Eq. 5 restricted to the ``observable`` axes; the others get zero rate."""
    if observable.all():
        return levenberg_marquardt_rate(H, g, lam, mu)
    q_dot = np.zeros(len(g))
    idx = np.flatnonzero(observable)
    if idx.size:
        q_dot[idx] = levenberg_marquardt_rate(H[np.ix_(idx, idx)], g[idx], lam, mu)
    return q_dot


def saturate(rate: Array, max_rate: Array) -> Array:
    """Scale translations and rotations, each group by one factor, so none exceeds its limit.

    ViSP scales the whole twist by one factor; far from the goal the Gauss-Newton rotation can
    be huge and would then freeze the translation, so the two groups are scaled apart.
    """
    out = np.array(rate, float)
    ratio = (np.abs(out) / max_rate).tolist()
    for group in (slice(0, 3), slice(3, 6)):
        worst = max(ratio[group])
        if worst > 1.0:
            out[group] /= worst
    return out


@dataclass(frozen=True)
class Kinematics:
    """Eq. 4's chain at the current pose, with the control twist taken at the view centre.

    ``A = cV_F J_n(q)`` maps stage pose rates to the object twist at the camera origin
    (camera frame); ``T_f`` maps the object twist at the view centre f (the point of the focal
    plane on the optical axis) to the camera origin. The laws solve for the view-centred twist
    nu, in which a rotation about the optical axis leaves the image centre fixed and so does
    not trade off against x, y; the stage then receives q_dot = A^-1 T_f nu.
    """

    A: Array
    T_f: Array

    @classmethod
    def at(cls, R_cF: Array, p_c_pivot: Array, J_n: Array, view_centre_c: Array) -> "Kinematics":
        """``p_c_pivot``: current pivot in camera coordinates (m), the reference point of J_n's twist."""
        return cls(twist_transform(R_cF, p_c_pivot) @ J_n, twist_transform(np.eye(3), view_centre_c))

    def normal_equations(self, LtL: Array, Lte: Array) -> tuple[Array, Array]:
        """H = J^T J and J^T e for J = -L_I T_f (eqs. 4, 27) from the feature's L^T L and L^T e."""
        return self.T_f.T @ LtL @ self.T_f, self.gradient(Lte)

    def gradient(self, Lte: Array) -> Array:
        """J^T e for J = -L_I T_f from the feature's L^T e."""
        return -(self.T_f.T @ Lte)

    def stage_rates(self, nu: Array) -> Array:
        """Stage pose rates (m/s, rad/s) realising the view-centred twist ``nu``."""
        return np.linalg.solve(self.A, self.T_f @ nu)

    def saturated_stage_rates(self, nu: Array, max_rate: Array) -> Array:
        """Stage pose rates for ``nu`` saturated as a view-centred twist (:func:`saturate`), then
        scaled as a whole if the stage must still exceed a speed limit.

        Saturating the stage rates instead would scale a rotation and leave the translation that
        keeps its centre on the view (lever arm x rate) whole: about a pivot 3.2 mm from the view,
        a 77 deg/s rz estimate held to 10 deg/s moved the view 134 µm in one step.
        """
        q_dot = self.stage_rates(saturate(nu, max_rate))
        worst = float(np.max(np.abs(q_dot) / max_rate))
        return q_dot / worst if worst > 1.0 else q_dot


@dataclass
class ControlOutput:
    q_dot: Array
    """Stage pose rates (m/s, rad/s), saturated."""
    remaining: Array
    """Undamped Gauss-Newton estimate of the remaining error, view-centred twist axes (m, rad)."""
    remaining_std: Array
    """Noise-level standard deviation of ``remaining``: sqrt(noise_var diag(H^-1))."""
    driven: NDArray[np.bool_]
    """Axes (view-centred twist axes) the law drove; the others failed the observability gate."""


def _inverse(H: Array) -> Array:
    """H^-1 for the small normal matrices here; the pseudo-inverse if H is singular."""
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(H)


def _gauss_newton_estimate(H: Array, g: Array, noise_var: float) -> tuple[Array, Array, Array]:
    """(H^-1 g, its noise std, H^-1)."""
    Hinv = _inverse(H)
    return Hinv @ g, np.sqrt(np.maximum(np.diag(Hinv) * noise_var, 0.0)), Hinv


class IntensityLaw:
    """Photometric 6-DoF LM law of the baseline [10]: eq. 5 with J_s = -L_I T_f (eq. 4)."""

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)

    def compute(self, kin: Kinematics, LtL: Array, Lte: Array, iteration: int, noise_var: float,
                misfit_var: float = 0.0) -> ControlOutput:
        """``misfit_var``: per-pixel variance the least-squares fit leaves unexplained (see
        :func:`rotation_gate`)."""
        gn = self.gains
        H, g = kin.normal_equations(LtL, Lte)
        remaining, std, H_inv = _gauss_newton_estimate(H, g, noise_var)
        observable = observable_axes(H, noise_var, rotation_gate(gn.gate(), noise_var, misfit_var), H_inv)
        nu = gated_rate(H, g, gn.lam, gn.mu_at(iteration), observable)
        return ControlOutput(kin.saturated_stage_rates(nu, self.max_rate), remaining, std, observable)


class HybridLaw:
    """Hybrid law: eq. 5 on vx, vy, wx, wy, wz from intensity (eq. 27), eq. 28 on z from G.

    The z rate is z_dot = -lam_z e_G / L_G (eq. 28), limited so that one step never exceeds
    ``z_step_limit_m`` (from the blur, eq. 15) nor the stage speed. Stage z is the optical axis,
    so z_dot maps to nu_z = -z_dot alone.
    """

    def __init__(self, gains: Gains, max_rate: Array):
        self.gains, self.max_rate = gains, np.asarray(max_rate, float)
        self._axes = np.array(INTENSITY_AXES)

    def z_rate(self, z_offset_m: float, z_step_limit_m: float) -> float:
        """Eq. 28 as z_dot = -lam_z dZ with dZ = e_G / L_G (or the focus-peak estimate), clipped."""
        if not np.isfinite(z_offset_m):
            return 0.0
        limit = min(z_step_limit_m / self.gains.dt_s, self.max_rate[2])
        return max(-limit, min(limit, -self.gains.lam_z * float(z_offset_m)))

    def compute(self, kin: Kinematics, LtL: Array, Lte: Array, z_offset_m: float,
                z_step_limit_m: float, iteration: int, noise_var: float,
                z_known_m: float | None = None, misfit_var: float = 0.0,
                z_response_Lte: Array | None = None, xy_coarse_m: Array | None = None) -> ControlOutput:
        """``z_offset_m``: the target of eq. 28, e_G / L_G or the focus-peak step.

        ``z_known_m``: the stage z minus the focus estimate, where that is sure (the focus-peak
        fit). Eq. 27 drives 5 axes from intensity, but the image still changes with the z
        offset; with the offset known, its share of L^T e is taken out before the 5-axis solve,
        so the focus dither does not show up as a wobble of x, y and the tilts. That share is
        z_known times L^T of the image's measured change per metre of stage z where given
        (``z_response_Lte``, :attr:`core.servo.features.PhotometricFeature.z_response_Lte`), else
        L_I's vz column's prediction (g5 - H[5, z] r_z, r_z = -z_known in the twist's z).

        ``xy_coarse_m``: a coarse registration's (x, y) offset (view-centred twist axes, m),
        given while the shift is beyond what the linearised L_I can read under heavy blur. It
        then drives x, y (nu = -lam offset) and is reported as their remaining error; the
        rotations keep the 5-axis solve's rates (holding them let a 2 deg rz error carry the
        view's corner past the die's edge near one) and z stays G's.
        """
        gn, ax = self.gains, self._axes
        H, g = kin.normal_equations(LtL, Lte)
        H5, g5 = H[np.ix_(ax, ax)], g[ax]
        if z_known_m is not None and z_response_Lte is not None:
            g5 = g5 - kin.gradient(z_response_Lte)[ax] * z_known_m
        elif z_known_m is not None:
            g5 = g5 + H[ax, 2] * z_known_m
        remaining, std = np.zeros(6), np.zeros(6)
        remaining[ax], std[ax], H_inv = _gauss_newton_estimate(H5, g5, noise_var)
        nu, driven = np.zeros(6), np.ones(6, bool)  # z is G's (eq. 28), always driven
        driven[ax] = observable_axes(H5, noise_var, rotation_gate(gn.gate(), noise_var, misfit_var)[ax], H_inv)
        nu[ax] = gated_rate(H5, g5, gn.lam, gn.mu_at(iteration), driven[ax])
        if xy_coarse_m is not None:
            remaining[:2] = xy_coarse_m
            nu[:2] = -gn.lam * np.asarray(xy_coarse_m, float)
        q_dot = kin.saturated_stage_rates(nu, self.max_rate)
        q_dot[2] += self.z_rate(z_offset_m, z_step_limit_m)
        remaining[2] = z_offset_m if np.isfinite(z_offset_m) else 0.0
        return ControlOutput(q_dot, remaining, std, driven)
