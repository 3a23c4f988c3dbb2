"""The servo loop: camera image -> features -> control law -> stage command (eqs. 4-28).

:class:`ServoLoop` is given a :class:`Camera`, a :class:`Stage` and a :class:`Calibration`; it
never constructs hardware and never reads a simulator's true pose (an optional
:class:`Observer` supplies that, for the records only). Stop rules use only what a real rig
observes: the images, the stage's reported pose and the law's own estimates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from core.hardware.stage import UnreachablePose
from core.servo.acquisition import CoarseRegistration, CoarseToFine
from core.servo.calibration import Calibration
from core.servo.command import Setpoint
from core.servo.config import LawConfig
from core.servo.devices import Camera, Observer, Stage
from core.servo.features import GradientEnergyMeasurement
from core.servo.laws import Gains, IntensityLaw, Kinematics, LawInput, make_law
from core.servo.laws.base import ControlOutput
from core.servo.laws.levenberg_marquardt import misfit_variance
from core.servo.record import IterationRecord, TrialHistory, stage_error_um_deg
from core.servo.stop import (
    StopPolicy,
    StopRule,
    refusal_context,
    residual_eI,
    residual_ratio,
    unfinished,
    verdict,
)
from core.servo.teaching import teach
from core.servo.zdrive.focus import FocusDrive
from core.servo.zdrive.handover import TiltedTargetHandover
from core.servo.zdrive.side import FocusSide
from core.servo.zdrive.wobble import FocusWobble

Array = NDArray[np.float64]
NO_TRUTH = (math.nan,) * 6


@dataclass
class Features:
    """What the features made of one image (eqs. 6, 12, 17-21)."""

    e: NDArray[np.float32]
    LtL: Array
    Lte: Array
    Bte: Array | None
    ete: float
    """e_I . e_I (grey^2)."""
    meas: GradientEnergyMeasurement
    noise_G: float
    focus_z: bool
    """G drives z this iteration (eq. 28)."""

    @property
    def eI(self) -> float:
        """e_I^2 per pixel (grey^2)."""
        return self.ete / self.e.size


def iteration_record(
    iteration: int,
    q: Array,
    taught: Array,
    out: ControlOutput,
    f: Features,
    side: float,
    observer: Observer | None,
    times,
) -> IterationRecord:
    """The record of one iteration: the stage's sensors against the ``taught`` pose, and the
    true error and the light level where an observer gives them."""
    truth = tuple(observer.pose_error(q)) if observer is not None else NO_TRUTH
    light = observer.light_level if observer is not None else math.nan
    t0, t1, t2, t3 = times
    ms = ((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3)
    m = f.meas
    return IterationRecord(
        iteration,
        tuple(out.q_dot),
        truth,
        f.eI,
        abs(m.e_G),
        m.G,
        m.sigma_px,
        side,
        light,
        *ms,
        tuple(q),
        stage_error_um_deg(q, taught),
    )


def _inline(fn, *args) -> Future:
    future: Future = Future()
    future.set_result(fn(*args))
    return future


class ServoLoop:
    """One trial on a rig: :meth:`teach` at the desired pose, :meth:`start` at the start pose,
    then :meth:`step` until :attr:`done`. ``side_work`` runs the focus-peak fit and e_I beside
    the grab and G (None: inline)."""

    def __init__(
        self,
        camera: Camera,
        stage: Stage,
        calibration: Calibration,
        law: LawConfig,
        rule: StopRule = StopRule(),
        max_iterations: int = 400,
        observer: Observer | None = None,
        side_work: Executor | None = None,
    ):
        self.camera, self.stage, self.calibration, self.config = camera, stage, calibration, law
        self.observer, self.max_iterations = observer, max_iterations
        self._submit = side_work.submit if side_work is not None else _inline
        self.gains, self.stop, self.side = law.gains, StopPolicy(rule), FocusSide(learning=law.focus_side)
        self.history, self.setpoint = TrialHistory(), Setpoint(stage)
        self.iteration, self.epoch, self.xy_coarse, self.converged = 0, 0, False, False
        self.stop_reason: str | None = None
        self.held_axes: tuple[int, ...] = ()
        """Axes the image could not resolve when the trial settled (held by the law, not converged)."""
        self._judged_eI: float | None = None
        """With :attr:`StopRule.measured_noise`, the last iteration's e_I^2 per pixel as the
        residual test judges it (what no pose change explains), for :attr:`residual_ratio`."""
        self.last_image: NDArray[np.uint8] | None = None
        self.smoothing = CoarseToFine(0.0, calibration)
        self._started = False
        self._predicted_dG = 0.0

    def teach(self, on_desired_image: Callable[[NDArray[np.float32]], None] | None = None) -> None:
        """Take the stage's pose as the desired one (the microscope focused there);
        ``on_desired_image`` as in :func:`~core.servo.teaching.teach`."""
        law, rule, c = self.config, self.stop.rule, self.calibration
        ref = self.reference = teach(self.camera, self.stage, c, law, rule, self.noise_variance, on_desired_image)
        self.photometric, self.gradient, self.peak = ref.photometric, ref.gradient, ref.peak
        max_rate = np.asarray(self.stage.limits.max_speed, float)
        gains = law.law_gains(self.gains)
        self.law, self.handover_law = make_law(law.method, gains, max_rate), IntensityLaw(gains, max_rate)
        self.handover = TiltedTargetHandover(ref.target_blur_px if law.tilted_handover else 0.0)
        self.wobble = FocusWobble(
            self.photometric, self.law.z_from_gradient and law.focus_wobble and law.light_compensation
        )
        self.coarse = CoarseRegistration(self.photometric, law.defocus_aware and law.coarse_registration)
        half_view_m = 0.5 * max(c.camera.width_px, c.camera.height_px) * c.object_pixel_m
        self.drive = FocusDrive(
            self.gradient, self.peak, self.side, rule, half_view_m, law.focus_peak, law.z_step_limit
        )
        self.stop.restart()
        self.converged = False
        if self._started:  # a new target mid-trial: coarse to fine again, as from a start
            self.smoothing = CoarseToFine(float(law.initial_smoothing_px), c)
        if self.observer is not None:
            self.observer.taught(ref.pose)

    def start(self) -> None:
        """At the start pose: the focus side's prior is the side of mid-travel the start is on."""
        side = FocusSide(initial=1.0 if self.stage.pose()[2] >= 0 else -1.0, learning=self.config.focus_side)
        self.side = self.drive.side = side
        self.smoothing = CoarseToFine(float(self.config.initial_smoothing_px), self.calibration)
        self._started = True

    def noise_variance(self, grey: float) -> float:
        return self.calibration.noise.variance(grey)

    def set_gains(self, gains: Gains) -> None:
        self.gains = gains
        refining = self.stop.refining_since is not None
        applied = self.config.law_gains(gains)
        self.law.gains = self.handover_law.gains = (
            replace(applied, lam=gains.lam * self.stop.rule.refine_gain) if refining else applied
        )

    def light_changed(self, new_level: bool = True) -> None:
        """The scene's light changed: G before and after do not lie on one focus peak."""
        self.peak.clear()
        self.stop.scene_changed()
        self.epoch += int(new_level)

    @property
    def done(self) -> bool:
        return self.stop_reason is not None

    @property
    def records(self) -> list[IterationRecord]:
        return self.history.records

    def focus_height(self, q: Array) -> float:
        return self.reference.focus_height(q, self.stage.pivot)

    def step(self) -> IterationRecord | None:
        """One servo iteration; returns None once the trial has stopped."""
        if self.done:
            return None
        t0 = time.perf_counter()
        # The focus-peak fit needs only past samples: it runs on the side worker during the grab.
        fit = self._submit(self.peak.fit) if self.law.z_from_gradient and self.config.focus_peak else None
        q = self.stage.pose()
        focus_h = self.focus_height(q)
        image = self.camera.grab()
        t1 = time.perf_counter()
        f = self._features(image)
        t2 = time.perf_counter()
        out = self._control(f, image, q, focus_h, fit)
        t3 = time.perf_counter()
        self.last_image = image
        rec = iteration_record(
            self.iteration, q, self.reference.pose, out, f, self.side.side, self.observer, (t0, t1, t2, t3)
        )
        self.history.append(rec, self.epoch)
        if self.observer is not None:
            self.history.trajectory.append(self.observer.sample_position(q))
        self.iteration += 1
        self._act(out, f, q, focus_h)
        return rec

    def _features(self, image: NDArray[np.uint8]) -> Features:
        """e_I and L_I's normal equations (eqs. 6, 12), G, e_G and L_G (eqs. 17-21)."""
        photometric = self._submit(self._photometric_terms, image)  # in parallel with G
        meas = self.gradient.measure(image, self.side.side)
        e, LtL, Lte, Bte = photometric.result()
        focus_z = self.law.z_from_gradient and self.handover.focus_drives_z(meas.sigma_px)
        if self.config.models_defocus:
            # Eq. 13's defocus-aware reference: I* blurred as much as G says the image is
            # (near a tilted target G's sigma is not the image's blur: I* itself).
            version = self.photometric.reference_version
            self.photometric.set_blur(meas.sigma_px if focus_z else 0.0, self.smoothing.smoothing_px)
            if self.photometric.reference_version != version:
                e, LtL, Lte, Bte = self._photometric_terms(image)
        ete, noise_G = float(e @ e), meas.noise
        if self.side.update(meas.G, self._predicted_dG, noise_G):
            meas = self.gradient.measure(image, self.side.side)
        return Features(e, LtL, Lte, Bte, ete, meas, noise_G, focus_z)

    def _photometric_terms(self, image: NDArray[np.uint8]):
        e = self.photometric.error(image)
        return (e, *self.photometric.normal_equations(image, e), self.wobble.Bte(e))

    def kinematics(self, q: Array) -> Kinematics:
        """Eq. 4's chain at stage pose ``q`` in the camera L_I models (eq. 8): its origin Z (the
        calibration's depth) behind the focal plane's point on the axis, the twist's reference.
        Where Z is off, that origin is not the calibrated camera centre: it moves along the
        axis by Z - Z_focus, so the view centre stays the sample point in focus. With the camera
        centre instead, a rotation about the view centre would swing the focused point by
        (Z - Z_focus) times the angle, a translation L_I does not model."""
        R, t = self.calibration.T_cF[:3, :3], self.calibration.T_cF[:3, 3]
        shift = np.array([0.0, 0.0, self.calibration.depth_m - self.reference.view_centre_c[2]])
        return Kinematics.at(
            R,
            R @ (np.asarray(self.stage.pivot, float) + q[:3]) + t + shift,
            self.stage.pose_rate_jacobian(q),
            self.reference.view_centre_c + shift,
        )

    def _control(self, f: Features, image: NDArray[np.uint8], q: Array, focus_h: float, fit) -> ControlOutput:
        """Eq. 5 through eq. 4's chain on the intensity axes, eq. 28 (or the hand-over) on z."""
        base = LawInput(
            self.kinematics(q),
            f.LtL,
            f.Lte,
            self.iteration,
            self.noise_variance(cv2.mean(image)[0]),
            misfit_variance(f.ete, f.e.size, f.LtL, f.Lte),
        )
        self.xy_coarse = False
        if not self.law.z_from_gradient:
            return self.law.compute(base)
        peak_fit = fit.result() if fit is not None else None
        if not f.focus_z:
            self.drive.release()
            return self.handover_law.compute(base)
        z = self.drive.command(peak_fit, f.meas, f.noise_G, focus_h, self.iteration, self.gains)
        LtL, Lte = self.wobble.normal_equations(f.LtL, f.Lte, f.Bte, z.known_m)
        inputs = replace(base, LtL=LtL, Lte=Lte, z=replace(z, response_Lte=self.photometric.z_response_Lte))
        out = self.law.compute(inputs)
        coarse = self.coarse.offset(image, out.remaining[:2])
        if coarse is not None:
            self.xy_coarse = True
            out = self.law.compute(replace(inputs, xy_offset_m=coarse))
        self.drive.sample(
            focus_h,
            f.meas,
            np.mean(self.stop.remaining[-3:] + [out.remaining], axis=0),
            ~out.driven & (self.smoothing.smoothing_px == 0),
        )
        return out

    def _act(self, out: ControlOutput, f: Features, q: Array, focus_h: float) -> None:
        """Stop, or send the next setpoint q + q_dot dt to the stage."""
        if not np.all(np.isfinite(out.q_dot)) or not math.isfinite(f.eI):
            return self._stop("numerical failure: a non-finite value in the features or the control law")
        if self.config.models_defocus:
            self.smoothing.update(out.remaining)
        z = None
        if self.law.z_from_gradient and not self.handover.handed_over:
            z = self.drive.status(self.focus_height(q))
        judged_eI = residual_eI(self.stop.rule, f.ete, f.e.size, f.LtL, f.Lte)  # off: f.eI itself
        self._judged_eI = judged_eI if self.stop.rule.measured_noise else None
        v = verdict(
            self.stop,
            out,
            f.eI,
            self.iteration,
            z,
            self.photometric.reference_version,
            lambda: self._residual_ratio(judged_eI),
            self.history,
        )
        if v is not None and v.refine:
            self.set_gains(self.gains)
            self.peak.window += self.stop.rule.refine_iterations
        elif v is not None:
            self._stop(v.reason or "", v.converged)
            self.held_axes = v.held
            if v.settled and self.drive.z_peak is not None:
                self.setpoint.shift_z(q, self.drive.z_peak - focus_h)  # onto the fitted peak, no dither
            return
        try:
            self.setpoint.send(q, out.q_dot, self.gains.dt_s)
        except UnreachablePose as exc:
            return self._stop(f"stage refused the move: {exc}{self._refusal_context()}")
        moved = self.stage.pose()
        if not self.calibration.sample_covers_view(moved, self.stage.pivot):
            return self._stop("diverged: the die is leaving the field of view")
        self._predicted_dG = f.meas.L_G * (self.focus_height(moved) - focus_h)
        if self.iteration >= self.max_iterations:
            self._stop(f"max iterations ({self.max_iterations}) reached without convergence: {self.unfinished()}")

    def _stop(self, reason: str, converged: bool = False) -> None:
        self.stop_reason, self.converged = reason, converged

    def _residual_ratio(self, eI: float) -> float:
        image = self.last_image
        assert image is not None, "the residual needs a grabbed frame"
        return residual_ratio(
            eI,
            self.noise_variance(cv2.mean(image)[0]),
            self.photometric.light_gain(image),
            self.gradient.desired_noise_variance,
        )

    @property
    def residual_ratio(self) -> float | None:
        """The last e_I^2 per pixel over what the sensor noise explains (1 at a perfect match),
        as the residual test judges it; None before the first iteration and while the reference
        is blurred or smoothed."""
        if not self.records or self.last_image is None or self.photometric.blur_px > 0:
            return None
        return self._residual_ratio(self.records[-1].eI_per_pixel if self._judged_eI is None else self._judged_eI)

    def unfinished(self) -> str:
        """What an unconverged trial still lacked (observables only)."""
        G_last = self.records[-1].G_per_pixel if self.records else None
        return unfinished(self.stop, G_last, self.gradient.G_desired, self.residual_ratio)

    def _refusal_context(self) -> str:
        h = self.history
        return refusal_context(self.stop.rule, h.z_m(), h.G(), h.epochs, self.gradient.G_desired)
