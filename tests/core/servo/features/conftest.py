"""The shared fixtures (defined beside the helpers they use)."""

from tests.core.servo.scenes import gradient_feature, microscope, model, pair, smooth_model, smooth_random, wide_scene  # noqa: F401
