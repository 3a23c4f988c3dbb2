"""What the servo thread publishes: the lab's fixed geometry and immutable views of its state.

Units: SI poses (m, rad) like the core.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from core.hardware.sample import Die
from core.hardware.stage import HexapodGeometry, StageLimits
from core.servo.config import TrialConfig
from core.servo.laws import Gains
from core.servo.record import IterationRecord
from core.trial import ServoRunner
from webapp.lab.notices import Notice
from webapp.lab.records import PastTrial


@dataclass(frozen=True)
class LabStatics:
    """What never changes while the lab runs: the stage model and the microscope's geometry."""

    geometry: HexapodGeometry
    """Frozen, read-only arrays."""
    limits: StageLimits
    T_Fc: NDArray[np.float64]
    """Camera pose in the stage base frame F."""
    T_PD: NDArray[np.float64]
    """Die top-face frame in the platform frame."""
    die: Die
    image_size: tuple[int, int]
    """(width, height) in pixels."""
    pixel_m: float
    projection_distance_m: float

    @classmethod
    def of(cls, runner: ServoRunner) -> LabStatics:
        m, stage = runner.microscope, runner.stage
        o = m.config.optics
        return cls(
            stage.geometry,
            stage.limits,
            m.T_Fc.copy(),
            m.T_PD.copy(),
            m.die,
            (o.width_px, o.height_px),
            o.pixel_m,
            o.projection_distance_m,
        )


@dataclass(frozen=True)
class LabSnapshot:
    """An immutable view of the lab, published by the servo thread."""

    version: int
    trial_id: int
    iteration: int
    running: bool
    done: bool
    converged: bool
    stop_reason: str | None
    config: TrialConfig
    gains: Gains
    light_level: float
    noise: float
    iterations_per_s: float | None
    light_schedule: tuple[tuple[int, float], ...]
    pose: tuple[float, ...]
    """Current stage pose (m, rad)."""
    desired_pose: tuple[float, ...]
    desired_version: int
    desired_origin: str
    """What last set the desired pose: "slider", "gizmo", "clamp", "reset", ..."""
    light_version: int
    """Bumped when the lab itself changed the light (steps, resets), not a slider."""
    records: tuple[IterationRecord, ...]
    record_times: tuple[float, ...]
    """time.monotonic() when each record was made (same length as ``records``)."""
    live_image: NDArray[np.uint8] | None
    desired_image: NDArray[np.float32]
    error_image: NDArray[np.float32] | None
    trajectory_camera: NDArray[np.float64]
    """(N, 3) die positions in the camera frame (m), one per iteration."""
    loop_rate_hz: float
    z_sweep: tuple[NDArray[np.float64], NDArray[np.float64]] | None
    """(stage z in m, G per pixel) of Fig. 3, or None until computed."""
    notices: tuple[Notice, ...]
    busy: str | None = None
    """What the servo thread is doing when it is not servoing ("computing the z sweep")."""
    refining_since: int | None = None
    """Iteration at which the trial's low-gain refinement phase began (None before)."""
    z_source: str = ""
    """What drove z in the last iteration (:attr:`core.servo.ServoRunner.z_source`)."""
    xy_source: str = ""
    """What drove x, y in the last iteration (:attr:`core.servo.ServoRunner.xy_source`)."""
    residual_ratio: float | None = None
    """The last e_I^2 over what the sensor noise explains (:attr:`core.servo.ServoRunner.residual_ratio`)."""
    final_record: IterationRecord | None = None
    """Once the trial stopped: the pose after its last move
    (:meth:`core.trial.ServoRunner.final_record`), as ``hvslab trial --json`` reports it. The
    last record holds the error where that iteration grabbed its image, one move earlier."""
    past_trials: tuple[PastTrial, ...] = ()
    """The last trials that ran, newest first, for download."""
    commands_applied: int = 0
    """How many posted commands were applied when this snapshot was made (:meth:`LabState.post`)."""
    die_version: int = 0
    """Bumped when the user's sample replaced the die (:attr:`LabState.statics` then holds the new one)."""

    @property
    def final_error(self) -> tuple[float, ...] | None:
        """The true pose error after the last move (x, y, z µm, rx, ry, rz °), once stopped."""
        return None if self.final_record is None else self.final_record.error_um_deg

    @property
    def final_stage_error(self) -> tuple[float, ...] | None:
        """The same moment as the stage's own sensors measure it against the taught pose (stage
        axes, µm and °): what the paper could report."""
        return None if self.final_record is None else self.final_record.stage_error_um_deg

    @property
    def saved_records(self) -> tuple[IterationRecord, ...]:
        """Once stopped, what the trial's CSV holds: ``records``, then :attr:`final_record`
        (:meth:`core.trial.ServoRunner.saved_records`); empty while it runs."""
        return () if self.final_record is None else (*self.records, self.final_record)
