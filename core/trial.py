"""A servo trial on the simulated rig: the simulated microscope and hexapod behind the loop's
protocols, an ideal calibration read off the simulator, and the simulator's truth for reports.

:class:`ServoRunner` is what the CLI, the studies and the web lab drive; the servo itself is
:class:`core.servo.loop.ServoLoop`, which sees only the Camera, Stage and Calibration seams.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import asdict, replace

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from core.geometry import rotvec_from_rotation
from core.hardware.disturbances import BenchCamera, BenchStage, calibration_with_errors
from core.hardware.microscope import (
    MicroscopeConfig,
    Sensor,
    SimulatedMicroscope,
    StageCamera,
)
from core.hardware.sample import Die, procedural_die
from core.hardware.stage import SimulatedHexapod
from core.servo import report
from core.servo.blur_slope import ZResponse, measure_blur_slope
from core.servo.calibration import Calibration, SensorNoise
from core.servo.config import TrialConfig
from core.servo.loop import ServoLoop
from core.servo.record import IterationRecord, stage_error_um_deg
from core.servo.targets import UnusablePose, pose_problem
from core.units import DEG, UM

Array = NDArray[np.float64]


def build_microscope(config: TrialConfig, die: Die | None = None) -> SimulatedMicroscope:
    """The simulated microscope a trial's configuration describes: its preset's lens
    (:meth:`core.servo.config.MicroscopeSettings.optics`) over the procedural die by default."""
    die = die if die is not None else procedural_die()
    mc = MicroscopeConfig(
        optics=replace(config.microscope.optics(), per_pixel_small_blur=config.focus_wobble),
        sensor=replace(Sensor(), noise_scale=config.noise),
        light_level=config.light_level,
        seed=config.seed,
    )
    return SimulatedMicroscope(die, mc)


def ideal_calibration(microscope: SimulatedMicroscope, m_px_per_m: float | None = None) -> Calibration:
    """The calibration a perfect calibration of the simulated rig would give (its true values)."""
    o, s = microscope.config.optics, microscope.config.sensor
    spec = microscope.die.spec
    return Calibration(
        camera=microscope.camera_model,
        depth_m=microscope.focus_depth_m,
        object_pixel_m=o.pixel_m,
        projection_distance_m=o.projection_distance_m,
        T_cF=microscope.T_cF,
        T_PD=microscope.T_PD,
        sample_size_m=(spec.width_m, spec.height_m),
        m_px_per_m=o.defocus_px_per_m if m_px_per_m is None else m_px_per_m,
        noise=SensorNoise(s.grey_per_e, s.read_noise_e, microscope.noise_scale),
    )


def _reading(q: Array) -> Array:
    """The sample's pose on an ideal rig: the stage's reading itself."""
    return np.asarray(q, float)


class SimulatedObserver:
    """The simulator's truth: the die's true pose error, for reports only. ``physical`` maps the
    stage's sensor reading to where the sample physically is (:meth:`BenchStage.physical`; the
    reading itself on an ideal rig)."""

    def __init__(self, microscope: SimulatedMicroscope, physical: Callable[[Array], Array] | None = None):
        self.microscope = microscope
        self.physical: Callable[[Array], Array] = physical or _reading
        self.T_cD_desired = np.eye(4)

    def taught(self, desired_pose: Array, physical: bool = False) -> None:
        """The desired pose was taught with the stage reading ``desired_pose`` (or with the
        sample physically there)."""
        self.T_cD_desired = self.microscope.die_in_camera(desired_pose if physical else self.physical(desired_pose))

    def pose_error(self, q: Array) -> Array:
        """True pose error of the die while the stage reads ``q``, camera frame: (x, y, z) µm and
        rotation vector in degrees."""
        T = self.microscope.die_in_camera(self.physical(q))
        dt = T[:3, 3] - self.T_cD_desired[:3, 3]
        dr = rotvec_from_rotation(T[:3, :3] @ self.T_cD_desired[:3, :3].T)
        return np.concatenate([dt / UM, dr / DEG])

    def sample_position(self, q: Array) -> Array:
        return self.microscope.die_in_camera(self.physical(q))[:3, 3].copy()

    @property
    def light_level(self) -> float:
        return self.microscope.light_level


class ServoRunner:
    """One trial on the simulated rig; ``step()`` performs one iteration and returns its record.

    Between iterations the desired pose, the gains, the light level and the noise may change
    (the web lab drives it this way). ``one_core`` runs the loop's side work inline instead of
    on a worker thread (results are the same either way).
    """

    def __init__(
        self,
        config: TrialConfig,
        die: Die | None = None,
        microscope: SimulatedMicroscope | None = None,
        one_core: bool = False,
    ):
        self.microscope = microscope if microscope is not None else build_microscope(config, die)
        self.hexapod = SimulatedHexapod()
        self.stage: SimulatedHexapod | BenchStage = self.hexapod
        """The stage the loop drives: the hexapod, or the hexapod on the bench (``config.bench``)."""
        self.microscope.pivot_m = np.asarray(self.hexapod.pivot, float)
        self._side_work: Executor | None = None if one_core else ThreadPoolExecutor(1, "hvslab-features")
        self.config = config
        self.z_response: ZResponse | None = None
        """The z response teaching measured m from (None while m is the true one)."""
        self.reset(config)

    def close(self) -> None:
        """Stop the side-work thread (also done when the runner is garbage-collected)."""
        if isinstance(self._side_work, ThreadPoolExecutor):
            self._side_work.shutdown(wait=False)

    # -- set-up -------------------------------------------------------------------------
    def reset(self, config: TrialConfig | None = None) -> None:
        """Start a new trial: teach the desired pose, then move to the start pose."""
        config = config or self.config
        m = self.microscope
        optics = replace(
            config.microscope.optics(),
            per_pixel_small_blur=m.config.optics.per_pixel_small_blur,
            texture_interpolation=m.config.optics.texture_interpolation,
        )
        if optics != m.config.optics:
            # Another lens, PSF, m or perspective (the camera's pose and intrinsics follow from
            # it): a new microscope on the same die.
            m = SimulatedMicroscope(m.die, replace(m.config, optics=optics), pivot_m=m.pivot_m)
        calibration = calibration_with_errors(ideal_calibration(m), config.bench, config.seed)
        for pose, role in ((np.asarray(config.desired, float), "desired"), (config.start, "start")):
            why = pose_problem(self.hexapod, calibration, config.law, pose, role)
            if why:
                raise UnusablePose(pose, why)
        self.config, self.microscope = config, m
        m.noise_scale = config.noise
        m.light_level = config.light_level
        m.reseed(config.seed)
        camera = self._rig(config)
        self.loop = ServoLoop(
            camera,
            self.stage,
            calibration,  # replaced by the focused one at teaching (_teach_here)
            config.law,
            config.stop,
            config.max_iterations,
            self.observer,
            self._side_work,
        )
        self.stage.move_to(np.asarray(config.desired, float))
        self._teach_here()
        self.stage.move_to(config.start)
        self._settle()
        self.loop.start()

    def _rig(self, config: TrialConfig) -> StageCamera | BenchCamera:
        """The stage, camera and observer of a trial: the bench's when any disturbance is on."""
        m, bench = self.microscope, config.bench
        if bench.ideal:
            self.stage, self.observer = self.hexapod, SimulatedObserver(m)
            return StageCamera(m, self.hexapod)
        stage = self.stage = BenchStage(self.hexapod, bench, config.seed)
        self.observer = SimulatedObserver(m, stage.physical)
        return BenchCamera(m, stage, bench, config.seed)

    def _teach_here(self, on_desired_image: Callable[[NDArray[np.float32]], None] | None = None) -> None:
        """The paper's teaching: focus the microscope where the sample is, then grab I* there.
        The true desired pose is where the sample was for I*: teaching's z steps move the
        stage and come back, and on the bench it lands elsewhere (repeatability)."""
        self.microscope.focus_at(self.observer.physical(self.stage.pose()))
        calibration, self.z_response = ideal_calibration(self.microscope), None
        if self.config.microscope.measures_blur_slope:  # m from the z response, as on a real rig
            law = self.config.law
            self.z_response = measure_blur_slope(
                self.loop.camera, self.stage, calibration.noise, law.desired_frames, law.light_compensation
            )
            calibration = replace(calibration, m_px_per_m=self.z_response.m_px_per_m)
        self.loop.calibration = calibration_with_errors(calibration, self.config.bench, self.config.seed)
        here = self.observer.physical(self.stage.pose())  # after the z response's steps: where I* is grabbed
        self.loop.teach(on_desired_image)
        self.observer.taught(here, physical=True)

    def _settle(self) -> None:
        """The servo starts (or resumes) with the stage at rest."""
        if isinstance(self.stage, BenchStage):
            self.stage.settle()

    def pose_problem(self, pose: Array, role: str = "desired") -> str:
        """Why ``pose`` (m, rad) cannot be this trial's ``role`` pose, or ""."""
        return pose_problem(self.stage, self.loop.calibration, self.config.law, np.asarray(pose, float), role)

    def set_desired(self, pose: Array, on_desired_image: Callable[[NDArray[np.float32]], None] | None = None) -> None:
        """Teach a new desired pose mid-trial: visit it, grab the desired image, come back (m, rad).
        ``on_desired_image(I*)`` is called once I*, the new desired image, is grabbed."""
        pose = np.asarray(pose, float)
        why = self.pose_problem(pose, "desired")
        if why:
            raise UnusablePose(pose, why)
        here = self.stage.pose()
        self.stage.move_to(pose)
        self._teach_here(on_desired_image)
        self.stage.move_to(here)
        self._settle()

    def set_gains(self, gains) -> None:
        self.loop.set_gains(gains)

    def set_light(self, level: float) -> None:
        if not (math.isfinite(level) and level > 0):
            raise ValueError("light level must be a finite number > 0")
        changed = float(level) != self.microscope.light_level
        self.microscope.light_level = float(level)
        self.loop.light_changed(changed)

    def set_noise(self, scale: float) -> None:
        """The simulated sensor's noise scale (1 = data sheet); the calibration's noise model follows."""
        if not (math.isfinite(scale) and scale >= 0):
            raise ValueError("noise scale must be a finite number >= 0")
        self.microscope.noise_scale = float(scale)
        self.loop.calibration = self.loop.calibration.with_noise_scale(scale)

    # -- running ------------------------------------------------------------------------
    def step(self) -> IterationRecord | None:
        """One iteration, after the scenario's light steps due at it."""
        if self.loop.done:
            return None
        for it, level in self.config.light_steps:
            if it == self.loop.iteration:
                self.set_light(level)
        return self.loop.step()

    def run(self) -> Iterator[IterationRecord]:
        """Step to the end. numpy's BLAS is held to one thread meanwhile: its own threads beside
        the loop's side-work thread made the iteration time bimodal on two cores."""
        with threadpool_limits(1, user_api="blas"):
            while not self.done:
                rec = self.step()
                if rec is not None:
                    yield rec

    def pose_error(self) -> Array:
        """True pose error of the die now, camera frame: (x, y, z) µm and rotation vector in degrees."""
        return self.observer.pose_error(self.stage.pose())

    def stage_error(self) -> Array:
        """What the stage's own sensors measure now: its pose less the taught one (µm, degrees)."""
        return np.asarray(stage_error_um_deg(self.stage.pose(), self.desired_pose))

    def summary(self) -> dict:
        """The trial's outcome: ``final_error`` is the simulator's true die error (camera frame),
        ``stage_error`` what the paper could measure (the stage's sensors, stage axes)."""
        keys = ("x_um", "y_um", "z_um", "rx_deg", "ry_deg", "rz_deg")
        err = dict(zip(keys, (float(v) for v in self.pose_error())))
        return {
            "converged": self.converged,
            "held_axes": {keys[i]: err[keys[i]] for i in self.loop.held_axes},
            "iterations": self.iteration,
            "stop_reason": self.stop_reason,
            "method": self.config.method,
            "scenario": self.config.scenario.name,
            "final_error": err,
            "stage_error": dict(zip(keys, (float(v) for v in self.stage_error()))),
            "gains": asdict(self.gains),
        }

    def final_record(self) -> IterationRecord | None:
        """Once the trial has stopped, the pose after its last move (a settled trial's last move
        puts z onto the fitted focus peak): iteration = the iterations run, v = 0, the true and the
        stage's errors of :meth:`summary`, and NaN where only an image would tell (no frame is
        taken there). None while the trial runs."""
        if not self.done or not self.records:
            return None
        nan = math.nan
        return IterationRecord(
            self.iteration,
            (0.0,) * 6,
            tuple(float(v) for v in self.pose_error()),
            nan,
            nan,
            nan,
            nan,
            nan,
            self.observer.light_level,
            nan,
            nan,
            nan,
            tuple(float(v) for v in self.stage.pose()),
            tuple(float(v) for v in self.stage_error()),
        )

    def saved_records(self) -> list[IterationRecord]:
        """What a records file holds: the iterations, then :meth:`final_record` once stopped, so
        that its last row is the trial's result."""
        final = self.final_record()
        return self.records + ([final] if final is not None else [])

    # -- the loop's state, as the lab and the reports read it ---------------------------
    @property
    def records(self) -> list[IterationRecord]:
        return self.loop.records

    @property
    def iteration(self) -> int:
        return self.loop.iteration

    @property
    def done(self) -> bool:
        return self.loop.done

    @property
    def stop_reason(self) -> str | None:
        return self.loop.stop_reason

    @property
    def converged(self) -> bool:
        return self.loop.converged

    @property
    def gains(self):
        return self.loop.gains

    @property
    def last_image(self) -> NDArray[np.uint8] | None:
        return self.loop.last_image

    @property
    def desired_image(self) -> NDArray[np.float32]:
        return self.loop.reference.image

    @property
    def desired_pose(self) -> Array:
        return self.loop.reference.pose

    @property
    def T_cD_desired(self) -> Array:
        return self.observer.T_cD_desired

    @property
    def trajectory(self) -> list[Array]:
        return self.loop.history.trajectory

    @property
    def refining_since(self) -> int | None:
        return self.loop.stop.refining_since

    @property
    def residual_ratio(self) -> float | None:
        return self.loop.residual_ratio

    @property
    def z_source(self) -> str:
        return report.z_source(self.loop)

    @property
    def xy_source(self) -> str:
        return report.xy_source(self.loop)

    @property
    def target_blur_px(self) -> float:
        return self.loop.reference.target_blur_px

    def error_image(self) -> NDArray[np.float32] | None:
        return report.error_image(self.loop)
