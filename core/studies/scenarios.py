"""Named trial presets from the paper's Section IV and the z sweep of Fig. 3.

Start offsets are relative to the desired pose, in the stage frame (m, rad), and are the
paper's (Sec. IV-B, IV-C, IV-D).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.hardware.microscope import SimulatedMicroscope
from core.servo.config import TrialConfig
from core.servo.features import gradient_energy
from core.units import DEG, POSE_UNITS, UM


@dataclass(frozen=True)
class Scenario:
    """A named start: offset from the desired pose (m, rad) and (iteration, light level) steps."""

    name: str
    description: str
    start_offset: tuple[float, ...]
    light_steps: tuple[tuple[int, float], ...] = ()


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario(
            "paper-6dof",
            "Sec. IV-B: start 500 µm x, 1 mm y, 2 mm z, 0.1° rx, 2° rz from the in-focus home",
            (500 * UM, 1000 * UM, 2000 * UM, 0.1 * DEG, 0.0, 2.0 * DEG),
        ),
        Scenario(
            "paper-compare",
            "Sec. IV-C: start 2 mm z, 2° rz; run with either method",
            (0.0, 0.0, 2000 * UM, 0.0, 0.0, 2.0 * DEG),
        ),
        # The light change at iteration 8 is the paper's (Sec. IV-D); its level 1.5 is an assumption.
        Scenario(
            "paper-light",
            "Sec. IV-D: as paper-compare with a sudden light change at iteration 8",
            (0.0, 0.0, 2000 * UM, 0.0, 0.0, 2.0 * DEG),
            ((8, 1.5),),
        ),
    )
}


def scenario_config(name: str, **overrides) -> TrialConfig:
    """The TrialConfig of a named scenario, with field overrides (SI units)."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    s = SCENARIOS[name]
    return TrialConfig.build(start_offset=s.start_offset, light_steps=s.light_steps, scenario=name).updated(**overrides)


def offsets_from_um_deg(values) -> tuple[float, ...]:
    """(µm, µm, µm, deg, deg, deg) -> (m, m, m, rad, rad, rad)."""
    v = np.asarray(values, float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError("a pose needs 6 finite numbers: x,y,z in µm and rx,ry,rz in degrees")
    return tuple(v * POSE_UNITS)


def z_sweep(
    microscope: SimulatedMicroscope, z_from_m: float = -2.3e-3, z_to_m: float = 2.1e-3, step_m: float = 40e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Fig. 3: G per pixel of the raw image at stage z from ``z_from_m`` to ``z_to_m``.

    The defaults are the paper's sweep: -2.3 mm to 2.1 mm in 40 µm steps (Sec. IV-B).
    """
    n = int(round((z_to_m - z_from_m) / step_m)) + 1
    zs = z_from_m + step_m * np.arange(n)
    G = np.array([gradient_energy(microscope.render(np.array([0, 0, z, 0, 0, 0.0]))) for z in zs])
    return zs, G
