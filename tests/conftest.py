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


def _fake_trial(what: str, converged: bool, iterations: int, stop_reason: str, z_um: float,
                light_steps=()) -> dict:
    error = {"x_um": 0.001, "y_um": -0.002, "z_um": z_um, "rx_deg": 0.0009, "ry_deg": -0.0022, "rz_deg": 0.0}
    levels = {"1": 0} | {f"{lv:g}": it for it, lv in light_steps}
    return {"what": what, "method": "hybrid", "scenario": "paper-6dof", "converged": converged,
            "iterations": iterations, "stop_reason": stop_reason, "final_error": error,
            "start_offset_um_deg": [0.0, 0.0, 2000.0, 0.0, 0.0, 2.0], "light_levels_seen": [1.0],
            "first_iteration_at_each_light": levels, "light_steps": [list(s) for s in light_steps]}


@pytest.fixture
def fake_reproduce_results() -> dict:
    """A small results dict shaped like core.studies.reproduce.reproduce's, without running a trial."""
    from core.studies.reproduce import evaluate_claims

    converged = "converged: remaining error within tolerance or noise on every axis"
    results = {
        "command": "hvslab reproduce --out fake --seed 0 --update-docs", "seed": 0, "quick": False,
        "parameters": {"max_iterations": 400},
        "fig3": {"peaks": 1, "max_z_um": -20.0, "z_um": [-20.0, 20.0], "G_per_pixel": [2.0, 1.0]},
        "trials": {
            "paper-6dof": _fake_trial("Sec. IV-B", True, 66, converged, 0.013),
            "compare-intensity": _fake_trial("Sec. IV-C", False, 325, "diverged: the die is drifting out of "
                                             "focus: over 100 iterations z moved 204 µm up", 2460.0),
            "compare-hybrid": _fake_trial("Sec. IV-C", True, 65, converged, 0.020),
            "light-hybrid": _fake_trial("Sec. IV-D", True, 70, converged, -0.033, light_steps=((8, 1.5),)),
            "heavy-blur-intensity": _fake_trial("Sec. IV-C", False, 64, "stage refused the move: unreachable "
                                                "pose: z = 3000.394 µm above upper limit | 3000 µm", 400.0),
            "heavy-blur-hybrid": _fake_trial("Sec. IV-C", True, 73, converged, -0.017),
        },
    }
    results["claims"] = evaluate_claims(results)
    return results
