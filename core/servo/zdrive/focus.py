"""The hybrid's z strategy: eq. 28 from G far from focus, the focus-peak fit with its dither near it."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from core.servo.features import GradientEnergyFeature, GradientEnergyMeasurement
from core.servo.laws.base import Gains, ZCommand
from core.servo.stop import StopRule, ZStatus
from core.servo.zdrive.peak import FocusPeak
from core.servo.zdrive.side import FocusSide

ALIGNED_SHIFT_M = 1e-6
ALIGNED_ROTATION_RAD = 0.01 * math.pi / 180.0
"""Focus-peak samples are kept while x, y are within ALIGNED_SHIFT_M and rz (and at least rx, ry,
see :func:`aligned_tilt_rad`) within ALIGNED_ROTATION_RAD: only samples of an aligned image lie
on one G(z) curve (a residual tilt or shift lowers G as defocus would)."""


def aligned(remaining, unresolved: NDArray[np.bool_], tilt_rad: float = ALIGNED_ROTATION_RAD) -> bool:
    """The intensity axes' remaining-error estimates (view-centred twist axes, m, rad) are within
    :data:`ALIGNED_SHIFT_M` in x, y, ``tilt_rad`` in rx, ry and :data:`ALIGNED_ROTATION_RAD` in
    rz, ignoring the ``unresolved`` axes (those the observability gate left undriven)."""
    tolerance = np.array([ALIGNED_SHIFT_M, ALIGNED_SHIFT_M, np.inf, tilt_rad, tilt_rad, ALIGNED_ROTATION_RAD])
    return bool(np.all((np.abs(remaining) < tolerance) | unresolved))


def aligned_tilt_rad(dither_m: float, view_half_extent_m: float) -> float:
    """The rx, ry residual up to which focus-peak samples are kept (rad): a tilt theta spreads
    the die's depth across the view by theta h (h the view's larger half extent at the focal
    plane), kept to a quarter of the focus dither in z, and never below 0.01°."""
    return max(ALIGNED_ROTATION_RAD, 0.25 * dither_m / view_half_extent_m)


class FocusDrive:
    """Chooses z's target each iteration (a :class:`ZCommand`) and says when z is done.

    Far from focus z follows e_G / L_G (eq. 28), its step held to a probe until the side of
    focus is known (:class:`FocusSide`). Near focus L_G vanishes (eq. 21 at sigma = 0); once
    the focus-peak fit is sure enough (``peak_std_px`` of blur) it places the peak, and z
    steps onto it with an alternating dither that keeps sampling both sides.
    ``fit_peak`` False: eq. 28 alone, no fit and no dither, and z is tested for convergence as
    every other axis (:meth:`status` None); ``limit_step`` False: no step limit but the probe's.
    """

    def __init__(
        self,
        gradient: GradientEnergyFeature,
        peak: FocusPeak,
        side: FocusSide,
        rule: StopRule,
        view_half_extent_m: float,
        fit_peak: bool = True,
        limit_step: bool = True,
    ):
        self.gradient, self.peak, self.side, self.rule = gradient, peak, side, rule
        self.fit_peak, self.limit_step = fit_peak, limit_step
        self.tilt_tolerance_rad = aligned_tilt_rad(peak.dither_m, view_half_extent_m)
        self.z_peak: float | None = None
        """The fitted focus (m, focus coordinate) while it drives z, else None."""
        self.z_std = 0.0
        """Std (m) of z's current estimate: the fit's, or G's noise as blur."""
        self.z_std_sensor = 0.0
        """The fit's std (m) with the sensor noise alone (its misfit aside): see
        :attr:`core.servo.stop.StopRule.measured_noise`."""
        self.predicted_dG = 0.0
        """L_G dz of the last step, which :class:`FocusSide` checks G's answer against."""

    @property
    def source(self) -> str:
        return "focus peak" if self.z_peak is not None else "G"

    def release(self) -> None:
        """z is driven by something else this iteration (the tilted-target hand-over)."""
        self.z_peak = None

    def command(
        self, fit, meas: GradientEnergyMeasurement, noise_G: float, focus_h: float, iteration: int, gains: Gains
    ) -> ZCommand:
        """z's target from ``meas`` (eqs. 18-21) or the focus-peak ``fit`` (:meth:`FocusPeak.fit`)."""
        peak = FocusPeak.with_std(fit, noise_G)
        m, step = self.gradient.m, gains.lam_z * gains.dt_s
        self.z_peak = None
        dither = self.peak.dither_m * (1 if iteration % 2 else -1)
        if peak is not None and peak[1] * m < self.rule.peak_std_px:
            self.z_peak, self.z_std = peak[0], peak[1]
            sensor = FocusPeak.with_std(fit, noise_G, measured=False)
            assert sensor is not None  # the same fit as peak's
            self.z_std_sensor = sensor[1]
            offset = focus_h - peak[0] - dither
            return ZCommand(offset, step * max(abs(offset), meas.distance_m), focus_h - peak[0], std_m=self.z_std)
        offset = meas.e_G / meas.L_G if meas.L_G != 0 else 0.0
        self.z_std = self.gradient.model.sigma_from_ratio(1.0 - noise_G / self.gradient.G_desired) / m
        limit = self.side.step_limit(step * meas.distance_m if self.limit_step else math.inf)
        if meas.L_G == 0 and self.fit_peak:
            # At G = G* (sigma = 0) e_G / L_G would stop z wherever it is; the dither keeps
            # sampling both sides until the fit can place the peak.
            offset -= dither
            limit = max(limit, 2 * step * self.peak.dither_m)
        return ZCommand(offset, limit, std_m=self.z_std)

    def status(self, focus_h: float) -> ZStatus | None:
        """z is done once the fit is full, sure (``peak_converged_std_px``) and the stage
        (at focus coordinate ``focus_h``) sits on its peak within the dither and the noise;
        None without the fit (z's estimate and std are then tested as the other axes')."""
        if not self.fit_peak:
            return None
        rule = self.rule
        done = (
            self.z_peak is not None
            and self.peak.full
            and (self.z_std_sensor if rule.measured_noise else self.z_std) * self.gradient.m
            <= rule.peak_converged_std_px
            and abs(focus_h - self.z_peak) <= self.peak.dither_m + rule.noise_sigmas * self.z_std
        )
        return ZStatus(done, self.z_peak is not None)

    def sample(self, focus_h: float, meas: GradientEnergyMeasurement, remaining, unresolved) -> None:
        """Keep (focus_h, G) for the focus-peak fit when the intensity axes' ``remaining``
        estimates (a few iterations' mean) say the image is aligned, ``unresolved`` axes aside."""
        if self.fit_peak and aligned(remaining, unresolved, self.tilt_tolerance_rad):
            self.peak.add(focus_h, meas.G, meas.sigma_px)
