"""The gradient-energy feature G (eqs. 16-17), its error e_G (eq. 18) and its scalar Jacobian
L_G = m dG/dsigma (eqs. 19-21)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from core.servo.features.defocus_model import DefocusModel
from core.servo.features.gradient import DERIVATIVE_NOISE_GAIN, DERIVATIVE_TAPS, crop, feature_gradient, saturated


def gradient_energy(image: NDArray, border: int = 10) -> float:
    """G per pixel: the mean over feature pixels of g = ||grad I||^2 (eqs. 16-17, divided by N)."""
    gu, gv = feature_gradient(image, border)
    return (cv2.norm(gu, cv2.NORM_L2SQR) + cv2.norm(gv, cv2.NORM_L2SQR)) / gu.size


@dataclass
class GradientEnergyMeasurement:
    """One evaluation of the gradient feature: e_G (eq. 18), L_G (eq. 21) and the sigma behind it."""

    G: float
    e_G: float
    sigma_px: float
    L_G: float
    """dG/dZ in grey^2 px^-2 per metre of stage z, per pixel (eqs. 20-21), sign from the focus side."""
    distance_m: float
    """|Z - Z*| implied by sigma (eq. 15): a bound on a sensible z step."""
    noise: float
    """Std of G from sensor noise (:meth:`GradientEnergyFeature.noise`)."""


class GradientEnergyFeature:
    """Gradient energy G (eqs. 16-17), its error e_G (eq. 18) and scalar Jacobian L_G (eqs. 20-26).

    L_G = m dG/dsigma (eq. 21) is evaluated at the sigma where the defocus model reproduces the
    measured e_G, so e_G / L_G stays finite close to focus. The measured G has the expected
    white-noise contribution removed (``noise_variance``: per-pixel variance in grey^2 as a
    function of the mean grey level, i.e. the camera's photon-transfer curve), so e_G does not
    shift when the light level changes the shot noise.
    """

    def __init__(
        self,
        desired: NDArray,
        m_px_per_m: float,
        border: int = 10,
        noise_variance: Callable[[float], float] | None = None,
        desired_frames: int = 1,
        light_compensation: bool = False,
    ):
        self.m, self.border = m_px_per_m, border
        self.noise_variance = noise_variance
        self.light_compensation = light_compensation
        desired = np.asarray(desired, np.float32)
        self._desired = desired
        self._desired_mean = float(crop(desired, border).mean())
        self.desired_noise_variance = self._noise_var(self._mean_grey(desired)) / max(desired_frames, 1)
        """Per-pixel noise variance of I* itself (grey^2): a frame's at I*'s mean grey over its frames."""
        self._desired_noise_floor = DERIVATIVE_NOISE_GAIN * self.desired_noise_variance
        self.model = DefocusModel(desired, border, self.desired_noise_variance)
        self.G_desired = gradient_energy(desired, border) - self._desired_noise_floor
        self._desired_g: NDArray[np.float32] | None = None

    def _mean_grey(self, image: NDArray) -> float:
        return float(cv2.mean(crop(image, self.border))[0])

    def _noise_var(self, mean_grey: float) -> float:
        """Per-pixel sensor noise variance (grey^2) at a mean grey level."""
        if self.noise_variance is None:
            return 0.0
        return float(self.noise_variance(mean_grey))

    def energy(self, image: NDArray) -> float:
        """G per pixel of ``image`` less the expected noise contribution.

        Light compensation scales the image by s = mean(I*)/mean(I), i.e. G by s^2.
        """
        return self._energy(image, self._mean_grey(image))

    def _energy(self, image: NDArray, mean_grey: float) -> float:
        if image.dtype == np.uint8 and saturated(roi := crop(image, self.border)):
            return self._unsaturated_energy(image, roi)
        return self._compensated_energy(gradient_energy(image, self.border), mean_grey, self._desired_mean)

    def _compensated_energy(self, g_mean: float, mean_grey: float, desired_mean_grey: float) -> float:
        """A mean of g over some pixels less its expected noise, light-scaled to I*'s level
        (s = desired mean / mean, G by s^2) when light compensation is on."""
        scale = desired_mean_grey / max(mean_grey, 1e-6) if self.light_compensation else 1.0
        return scale**2 * (g_mean - DERIVATIVE_NOISE_GAIN * self._noise_var(mean_grey))

    def _unsaturated_energy(self, image: NDArray[np.uint8], roi: NDArray[np.uint8]) -> float:
        """G of a frame with pixels clipped at 255, in the units of an unclipped one.

        Clipping flattens the gradient inside bright regions and sharpens it at their edges,
        and the clipped share follows the light, so G over the whole frame would move with the
        light and, where much of the die clips, fall short of G* at focus: the focus peak would
        never be sampled. G and G* are taken over the pixels at least 3 px (the filter's reach)
        from a clipped one, and G is reported as G* times their ratio.
        """
        r = len(DERIVATIVE_TAPS) // 2
        clipped = (roi >= 255).astype(np.uint8)
        usable = cv2.dilate(clipped, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) == 0
        if not usable.any():
            return 0.0
        if self._desired_g is None:
            gu, gv = feature_gradient(self._desired, self.border)
            self._desired_g = gu * gu + gv * gv
        gu, gv = feature_gradient(image, self.border)
        g = gu * gu + gv * gv
        mask = usable.astype(np.uint8)
        G = self._compensated_energy(
            cv2.mean(g, mask)[0], cv2.mean(roi, mask)[0], cv2.mean(crop(self._desired, self.border), mask)[0]
        )
        G_star = cv2.mean(self._desired_g, mask)[0] - self._desired_noise_floor
        return self.G_desired * G / max(G_star, 1e-12)

    def measure(self, image: NDArray, side: float) -> GradientEnergyMeasurement:
        """e_G and L_G for ``image``; ``side`` = +1 above focus (sigma grows with z), -1 below."""
        current = GradientEnergy.build_from(image, self)
        return GradientEnergyMeasurement(
            current.G,
            current.error(self),
            current.sigma_px,
            current.interaction(side),
            current.sigma_px / self.m,
            current.noise,
        )

    def noise(self, image: NDArray) -> float:
        """Approximate std of one G-per-pixel measurement caused by sensor noise.

        Two terms: the cross term 2 sum(grad I . grad n) / N and the fluctuation of the
        noise floor sum(|grad n|^2) / N, with an effective N/4 for the filter's correlation.
        """
        return self._noise_std(image.shape, self._mean_grey(image))

    def _noise_std(self, shape: tuple[int, ...], mean_grey: float) -> float:
        n_eff = (shape[0] - 2 * self.border) * (shape[1] - 2 * self.border) / 4.0
        g = max(self.G_desired, 0.0)
        floor = DERIVATIVE_NOISE_GAIN * self._noise_var(mean_grey)
        return float(np.sqrt((4.0 * g * floor / 2.0 + 2.0 * floor**2) / n_eff))


@dataclass(frozen=True)
class GradientEnergy:
    """G of one image (eqs. 16-17), read against the desired feature, ViSP-style: built from an
    image, it knows its error (eq. 18) and its interaction L_G (eq. 21). Immutable.

    sigma is found where the model's relative drop G(sigma)/G(0) matches G/G* (eqs. 13-15),
    which cancels the model's small absolute bias (image border, mirror extension).
    """

    G: float
    """G per pixel less the expected noise contribution, light-scaled as the desired feature is."""
    sigma_px: float
    """The blur the defocus model reads from G/G*."""
    noise: float
    """Std of G from the sensor noise."""
    desired: GradientEnergyFeature

    @classmethod
    def build_from(cls, image: NDArray, desired: GradientEnergyFeature) -> GradientEnergy:
        mean_grey = desired._mean_grey(image)
        G = desired._energy(image, mean_grey)
        sigma = desired.model.sigma_from_ratio(G / desired.G_desired)
        return cls(G, sigma, desired._noise_std(image.shape, mean_grey), desired)

    def error(self, desired: GradientEnergyFeature | None = None) -> float:
        """e_G = G - G* (eq. 18), grey^2 / px^2 per pixel."""
        return self.G - (desired or self.desired).G_desired

    def interaction(self, side: float) -> float:
        """L_G = m dG/dsigma (eq. 21) at the read blur, per metre of stage z, in the measured
        units (the model's dG/dsigma scaled by G*/G(0)); ``side`` = +1 above focus, -1 below."""
        d = self.desired
        return side * d.m * (d.G_desired / d.model.G0) * d.model.dG_dsigma(self.sigma_px)
