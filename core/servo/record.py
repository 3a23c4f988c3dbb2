"""One servo iteration as it is recorded (CSV/Parquet columns in :attr:`IterationRecord.FIELDS`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.units import POSE_UNITS

NO_POSE = (math.nan,) * 6


def stage_error_um_deg(q, taught) -> tuple[float, ...]:
    """What the stage's own sensors measure: its pose ``q`` less the taught pose (m, rad), in
    µm and degrees per stage axis. The paper's Sec. IV figures are of this kind; the
    simulator's true die error (:attr:`IterationRecord.error_um_deg`) is what it cannot see."""
    return tuple(float(v) for v in (np.asarray(q, float) - np.asarray(taught, float)) / POSE_UNITS)


@dataclass
class IterationRecord:
    """One iteration. Velocities in m/s, rad/s; the true die pose error in µm and degrees
    (camera frame); ``stage_error_um_deg``: the stage's sensors against the taught pose."""

    iteration: int
    v: tuple[float, ...]
    error_um_deg: tuple[float, ...]
    eI_per_pixel: float
    """sum(e_I^2) / N, grey^2."""
    eG_per_pixel: float
    """|e_G| per pixel, grey^2 / px^2."""
    G_per_pixel: float
    sigma_px: float
    focus_side: float
    light_level: float
    render_ms: float
    features_ms: float
    control_ms: float
    pose: tuple[float, ...]
    stage_error_um_deg: tuple[float, ...] = NO_POSE

    FIELDS = (
        "iteration",
        "vx",
        "vy",
        "vz",
        "wx",
        "wy",
        "wz",
        "x_um",
        "y_um",
        "z_um",
        "rx_deg",
        "ry_deg",
        "rz_deg",
        "eI_per_pixel",
        "eG_per_pixel",
        "G_per_pixel",
        "sigma_px",
        "focus_side",
        "light_level",
        "render_ms",
        "features_ms",
        "control_ms",
        "q_x",
        "q_y",
        "q_z",
        "q_rx",
        "q_ry",
        "q_rz",
        "stage_x_um",
        "stage_y_um",
        "stage_z_um",
        "stage_rx_deg",
        "stage_ry_deg",
        "stage_rz_deg",
    )
    LEGACY_LENGTH = 28
    """Records written before the stage's error was recorded end at ``q_rz``."""

    @property
    def is_final(self) -> bool:
        """The row a stopped trial's records end with (:meth:`core.trial.ServoRunner.final_record`):
        no image taken (NaN features and timings), no command."""
        return math.isnan(self.eI_per_pixel) and math.isnan(self.render_ms) and not any(self.v)

    def row(self) -> list[float]:
        return [
            self.iteration,
            *self.v,
            *self.error_um_deg,
            self.eI_per_pixel,
            self.eG_per_pixel,
            self.G_per_pixel,
            self.sigma_px,
            self.focus_side,
            self.light_level,
            self.render_ms,
            self.features_ms,
            self.control_ms,
            *self.pose,
            *self.stage_error_um_deg,
        ]

    @classmethod
    def from_row(cls, values) -> IterationRecord:
        """The record :meth:`row` wrote (values in FIELDS order, numbers or their text)."""
        v = [float(x) for x in values]
        if len(v) not in (len(cls.FIELDS), cls.LEGACY_LENGTH):
            raise ValueError(f"a record has {len(cls.FIELDS)} values, not {len(v)}")
        if not (math.isfinite(v[0]) and v[0] >= 0 and v[0] == int(v[0])):
            raise ValueError(f"the iteration must be a whole number >= 0, not {values[0]!r}")
        eI, eG, G, sigma, side, light, render, features, control = v[13:22]
        return cls(
            int(v[0]),
            tuple(v[1:7]),
            tuple(v[7:13]),
            eI,
            eG,
            G,
            sigma,
            side,
            light,
            render,
            features,
            control,
            tuple(v[22:28]),
            tuple(v[28:34]) if len(v) > cls.LEGACY_LENGTH else NO_POSE,
        )


@dataclass
class TrialHistory:
    """The records of a trial so far, with the light epoch each was taken in (a light change
    starts a new epoch: z and G across it are not compared)."""

    records: list[IterationRecord] = field(default_factory=list)
    epochs: list[int] = field(default_factory=list)
    trajectory: list = field(default_factory=list)
    """The die's true position in the camera frame per iteration (m), where an observer gives it."""

    def append(self, record: IterationRecord, epoch: int) -> None:
        self.records.append(record)
        self.epochs.append(epoch)

    def z_m(self, last: int | None = None) -> list[float]:
        """The stage's reported z per iteration (m), of the ``last`` iterations if given."""
        return [r.pose[2] for r in self._tail(last)]

    def G(self, last: int | None = None) -> list[float]:
        """G per pixel per iteration (eq. 17), of the ``last`` iterations if given."""
        return [r.G_per_pixel for r in self._tail(last)]

    def _tail(self, last: int | None) -> list[IterationRecord]:
        return self.records if last is None else self.records[-last:]
