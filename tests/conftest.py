"""Shared fixtures for the core tests (kept small: cheap dies and microscopes)."""

from __future__ import annotations

import numpy as np
import pytest

from core.hardware.microscope import (
    MicroscopeConfig,
    Optics,
    Sensor,
    SimulatedMicroscope,
)
from core.hardware.sample import Die, DieSpec

SMALL_W, SMALL_H = 320, 240


def uniform_die(albedo: float = 0.5) -> Die:
    """A 4 mm x 3 mm die of constant albedo (20 µm texels): covers a 320x240 view at home."""
    spec = DieSpec(width_m=4e-3, height_m=3e-3, texel_m=20e-6)
    rows, cols = spec.texture_shape
    return Die(spec=spec, albedo=np.full((rows, cols), albedo, np.float32), texel_m=spec.texel_m)


def small_microscope(die: Die, noise: float = 0.0, light: float = 1.0, seed: int = 0,
                     width: int = SMALL_W, height: int = SMALL_H) -> SimulatedMicroscope:
    optics = Optics(width_px=width, height_px=height)
    cfg = MicroscopeConfig(optics=optics, sensor=Sensor(noise_scale=noise), light_level=light, seed=seed)
    return SimulatedMicroscope(die, cfg)


@pytest.fixture(scope="session")
def flat_die() -> Die:
    return uniform_die(0.5)


@pytest.fixture(scope="session")
def flat_microscope(flat_die) -> SimulatedMicroscope:
    """Noise-free 320x240 microscope over the uniform die (geometry only; do not mutate)."""
    return small_microscope(flat_die)
