"""Tests for core.trial: the simulated rig a ServoRunner builds."""

from __future__ import annotations

from dataclasses import replace

from core.hardware.microscope import SimulatedMicroscope
from core.servo.config import TrialConfig
from core.trial import ServoRunner, build_microscope
from tests.conftest import SMALL_H, SMALL_W


def test_a_microscope_handed_in_keeps_its_texture_interpolation():
    """The runner rebuilds a microscope whose lens differs from the configuration's, but the
    texture's reading (Optics.texture_interpolation, not a trial setting) stays the one given."""
    config = TrialConfig.build(noise=0.0, width_px=SMALL_W, height_px=SMALL_H, max_iterations=1)
    m = build_microscope(config)
    optics = replace(m.config.optics, texture_interpolation="spline")
    spline = SimulatedMicroscope(m.die, replace(m.config, optics=optics))
    runner = ServoRunner(config, microscope=spline, one_core=True)
    try:
        assert runner.microscope is spline
        other = ServoRunner(config.updated(projection_distance_m=0.2), microscope=spline, one_core=True)
        assert other.microscope is not spline
        assert other.microscope.config.optics.texture_interpolation == "spline"
        other.close()
    finally:
        runner.close()
