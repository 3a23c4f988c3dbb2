"""Trial configuration: the control law's settings and the whole trial's (SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from core.hardware.microscope import Optics
from core.servo.laws import LAWS, Gains
from core.servo.laws.base import InteractionMode
from core.servo.stop import StopRule

Array = NDArray[np.float64]
MIN_PROJECTION_DISTANCE_M, MAX_PROJECTION_DISTANCE_M = 0.02, 10.0
"""Accepted perspective-centre distances: clear of the stage's 3 mm z travel, and up to a
practically orthographic 10 m."""


@dataclass(frozen=True)
class LawConfig:
    """What the servo loop is told of its law and features."""

    method: str = "hybrid"
    gains: Gains = field(default_factory=Gains)
    interaction: InteractionMode = "desired"
    """The image L_I is built from; a law may require its own (:attr:`ControlLaw.interaction`)."""
    light_compensation: bool = True
    defocus_aware: bool = True
    focus_wobble: bool = False
    initial_smoothing_px: float = 64.0
    desired_frames: int = 8

    @property
    def z_from_gradient(self) -> bool:
        return LAWS[self.method].z_from_gradient

    @property
    def models_defocus(self) -> bool:
        """Whether L_I models a tilted target's defocus (the defocus-aware hybrid)."""
        return self.z_from_gradient and self.defocus_aware


@dataclass(frozen=True)
class TrialConfig:
    """Everything that defines a trial. Poses are stage poses (m, rad)."""

    desired: tuple[float, ...] = (0.0,) * 6
    start_offset: tuple[float, ...] = (0.0,) * 6
    method: str = "hybrid"
    """A law of :data:`core.servo.laws.LAWS`."""
    gains: Gains = field(default_factory=Gains)
    noise: float = 1.0
    light_level: float = 1.0
    light_steps: tuple[tuple[int, float], ...] = ()
    max_iterations: int = 400
    seed: int = 0
    interaction: InteractionMode = "desired"
    light_compensation: bool = True
    defocus_aware: bool = True
    """Hybrid only: compare with the desired image blurred to the estimated sigma (eq. 13)."""
    focus_wobble: bool = False
    """Hybrid only: read the tilt from the blur the focus dither makes (beyond the paper,
    :meth:`core.servo.features.PhotometricFeature.wobble_normal_equations`), with the microscope
    blurring every pixel by its own variance (``Optics.per_pixel_small_blur``). Off by
    default: it costs ~2 ms an iteration (the render and B^T e)."""
    initial_smoothing_px: float = 64.0
    """Hybrid with ``defocus_aware``: extra blur of both images at the start, halved as the
    alignment settles (coarse-to-fine), so a sharp start far off still converges."""
    desired_frames: int = 8
    defocus_px_per_m: float = Optics().defocus_px_per_m
    """m of eq. 15 for the simulated microscope: the depth of field (blur px per metre of defocus)."""
    projection_distance_m: float | None = None
    """The simulated microscope's perspective centre above the focal plane (m); None keeps the
    microscope's own (0.1 m for the one :func:`build_microscope` makes)."""
    width_px: int = 659
    height_px: int = 494
    stop: StopRule = field(default_factory=StopRule)
    scenario: str = "custom"

    def __post_init__(self) -> None:
        if self.method not in LAWS:
            raise ValueError(f"method must be one of {', '.join(LAWS)}, not {self.method!r}")
        for name in ("desired", "start_offset"):
            v = np.asarray(getattr(self, name), float)
            if v.shape != (6,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be 6 finite numbers (x, y, z, rx, ry, rz)")
        if not (math.isfinite(self.noise) and self.noise >= 0):
            raise ValueError("noise must be a finite number >= 0")
        if not (math.isfinite(self.light_level) and self.light_level > 0):
            raise ValueError("light level must be a finite number > 0")
        for it, level in self.light_steps:
            if it < 0 or not (math.isfinite(level) and level > 0):
                raise ValueError(f"light step {it}:{level} needs an iteration >= 0 and a level > 0")
        if self.max_iterations < 1:
            raise ValueError("max iterations must be >= 1")
        if not (math.isfinite(self.defocus_px_per_m) and self.defocus_px_per_m > 0):
            raise ValueError("defocus gain m must be a finite number > 0")
        d = self.projection_distance_m
        if d is not None and not (math.isfinite(d) and MIN_PROJECTION_DISTANCE_M <= d <= MAX_PROJECTION_DISTANCE_M):
            raise ValueError(f"projection distance must be {MIN_PROJECTION_DISTANCE_M * 1e3:g}-"
                             f"{MAX_PROJECTION_DISTANCE_M * 1e3:g} mm, got {d * 1e3:g} mm")
        if self.width_px < 64 or self.height_px < 64:
            raise ValueError("image size must be at least 64x64")

    @property
    def law(self) -> LawConfig:
        """The control law's part of the trial."""
        return LawConfig(self.method, self.gains, self.interaction, self.light_compensation, self.defocus_aware,
                         self.focus_wobble, self.initial_smoothing_px, self.desired_frames)

    @property
    def start(self) -> Array:
        return np.asarray(self.desired, float) + np.asarray(self.start_offset, float)
