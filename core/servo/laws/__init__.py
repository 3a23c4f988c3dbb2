"""Control laws behind one interface (:class:`core.servo.laws.base.ControlLaw`), by name."""

from __future__ import annotations

from core.servo.laws.base import (
    Array,
    ControlLaw,
    ControlOutput,
    Gains,
    Kinematics,
    LawInput,
    ZCommand,
)
from core.servo.laws.gauss_newton import GaussNewtonLaw
from core.servo.laws.hybrid import HybridLaw
from core.servo.laws.intensity import IntensityLaw

LAWS: dict[str, type[ControlLaw]] = {
    HybridLaw.name: HybridLaw,
    IntensityLaw.name: IntensityLaw,
    GaussNewtonLaw.name: GaussNewtonLaw,
}
"""Every law a trial can run, by ``TrialConfig.method``."""


def make_law(name: str, gains: Gains, max_rate: Array) -> ControlLaw:
    """The law called ``name`` with ``gains`` and the stage's speed limits (m/s, rad/s)."""
    if name not in LAWS:
        raise ValueError(f"method must be one of {', '.join(LAWS)}, not {name!r}")
    return LAWS[name](gains, max_rate)


__all__ = [
    "LAWS",
    "ControlLaw",
    "ControlOutput",
    "Gains",
    "HybridLaw",
    "IntensityLaw",
    "Kinematics",
    "LawInput",
    "ZCommand",
    "make_law",
]
