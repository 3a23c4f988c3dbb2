"""Visual features: image intensity (eqs. 6-12) and the gradient energy with its defocus
Jacobian (eqs. 13-26). A feature knows its error and its interaction matrix and nothing of
the control law.

``LuminanceFeature`` and ``GradientEnergy`` are built from one image (``build_from``) and
give ``error(desired)`` and ``interaction()``, as ViSP's features do; ``PhotometricFeature``
and ``GradientEnergyFeature`` are the desired features as the loop holds them, with what
the loop precomputes from I*.
"""

from core.servo.features.coarse import COARSE_FACTOR, CoarseMatch, coarse_match
from core.servo.features.defocus_model import DefocusModel, spatial_dG_dsigma
from core.servo.features.defocus_terms import DefocusPlane, defocus_interaction, defocus_laplacian, plane_depth_rates
from core.servo.features.gradient import DERIVATIVE_NOISE_GAIN, DERIVATIVE_TAPS, crop, feature_gradient, image_gradient
from core.servo.features.gradient_energy import (
    GradientEnergy,
    GradientEnergyFeature,
    GradientEnergyMeasurement,
    gradient_energy,
)
from core.servo.features.luminance import (
    InteractionMode,
    Intrinsics,
    LuminanceFeature,
    LuminanceMoments,
    gram,
    luminance_interaction,
)
from core.servo.features.luminance_reference import PhotometricFeature

__all__ = [
    "COARSE_FACTOR",
    "DERIVATIVE_NOISE_GAIN",
    "DERIVATIVE_TAPS",
    "CoarseMatch",
    "DefocusModel",
    "DefocusPlane",
    "GradientEnergy",
    "GradientEnergyFeature",
    "GradientEnergyMeasurement",
    "InteractionMode",
    "Intrinsics",
    "LuminanceFeature",
    "LuminanceMoments",
    "PhotometricFeature",
    "coarse_match",
    "crop",
    "defocus_interaction",
    "defocus_laplacian",
    "feature_gradient",
    "gradient_energy",
    "gram",
    "image_gradient",
    "luminance_interaction",
    "plane_depth_rates",
    "spatial_dG_dsigma",
]
