"""The servo loop: camera image -> features -> control law -> stage command (eqs. 4-28).

:class:`ServoLoop` is given a :class:`Camera`, a :class:`Stage` and a :class:`Calibration`; it
never constructs hardware and never reads a simulator's true pose (an optional
:class:`Observer` supplies that, for the records only). Stop rules use only what a real rig
observes: the images, the stage's reported pose and the law's own estimates.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Executor, Future
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from core.hardware.stage import AXES, UnreachablePose
from core.servo.acquisition import CoarseRegistration, CoarseToFine
from core.servo.calibration import Calibration
from core.servo.config import LawConfig
from core.servo.devices import Camera, Observer, Stage
from core.servo.features import GradientEnergyMeasurement
from core.servo.laws import IntensityLaw, Kinematics, LawInput, make_law
from core.servo.laws.base import ControlOutput
from core.servo.laws.levenberg_marquardt import misfit_variance
from core.servo.record import IterationRecord
from core.servo.stop import (
    StopPolicy,
    StopRule,
    Verdict,
    defocus_drift,
    refusal_context,
    unfinished,
)
from core.servo.teaching import Reference, teach
from core.servo.zdrive.focus import FocusDrive
from core.servo.zdrive.handover import TiltedTargetHandover
from core.servo.zdrive.side import FocusSide
from core.servo.zdrive.wobble import FocusWobble

Array = NDArray[np.float64]
QUANTISATION_VARIANCE_GREY2 = 1.0 / 12.0
"""Variance of 8-bit rounding (grey^2): the least a frame's noise can be."""
ALIGNED_SHIFT_M = 1e-6
ALIGNED_ROTATION_RAD = 0.01 * math.pi / 180.0
"""Focus-peak samples are kept while x, y are within ALIGNED_SHIFT_M and rz (and at least rx, ry,
see :meth:`ServoLoop.aligned_tilt_rad`) within ALIGNED_ROTATION_RAD: only samples of an aligned
image lie on one G(z) curve."""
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


def aligned(remaining: Array, unresolved: NDArray[np.bool_], tilt_rad: float = ALIGNED_ROTATION_RAD) -> bool:
    """The intensity axes' remaining-error estimates (view-centred twist axes, m, rad) are within
    :data:`ALIGNED_SHIFT_M` in x, y, ``tilt_rad`` in rx, ry and :data:`ALIGNED_ROTATION_RAD` in
    rz, ignoring the ``unresolved`` axes (those the observability gate left undriven)."""
    tolerance = np.array([ALIGNED_SHIFT_M, ALIGNED_SHIFT_M, np.inf, tilt_rad, tilt_rad, ALIGNED_ROTATION_RAD])
    return bool(np.all((np.abs(remaining) < tolerance) | unresolved))


def _inline(fn, *args) -> Future:
    future: Future = Future()
    future.set_result(fn(*args))
    return future


class ServoLoop:
    """One trial on a rig: :meth:`teach` at the desired pose, :meth:`start` at the start pose,
    then :meth:`step` until :attr:`done`."""

    def __init__(self, camera: Camera, stage: Stage, calibration: Calibration, law: LawConfig,
                 rule: StopRule = StopRule(), max_iterations: int = 400, observer: Observer | None = None,
                 side_work: Executor | None = None):
        self.camera, self.stage, self.calibration, self.config = camera, stage, calibration, law
        self.observer, self.max_iterations = observer, max_iterations
        self._submit = side_work.submit if side_work is not None else _inline
        self.gains = law.gains
        self.stop = StopPolicy(rule)
        self.side = FocusSide()
        self.records: list[IterationRecord] = []
        self.epochs: list[int] = []
        self.trajectory: list[Array] = []
        self.iteration, self.epoch = 0, 0
        self.stop_reason: str | None = None
        self.converged = False
        self.last_image: NDArray[np.uint8] | None = None
        self.xy_coarse = False
        self._predicted_dG = 0.0
        self._setpoint: Array | None = None

    # -- set-up -------------------------------------------------------------------------
    def teach(self) -> None:
        """Take the stage's pose as the desired one (the microscope focused there)."""
        law, rule = self.config, self.stop.rule
        ref = self.reference = teach(self.camera, self.stage, self.calibration, law, rule, self.noise_variance)
        self.photometric, self.gradient, self.peak = ref.photometric, ref.gradient, ref.peak
        max_rate = np.asarray(self.stage.limits.max_speed, float)
        self.law = make_law(law.method, self.gains, max_rate)
        self.handover_law = IntensityLaw(self.gains, max_rate)
        self.handover = TiltedTargetHandover(ref.target_blur_px)
        self.wobble = FocusWobble(self.photometric, self.law.z_from_gradient and law.focus_wobble and law.light_compensation)
        self.coarse = CoarseRegistration(self.photometric, law.defocus_aware)
        self.drive = FocusDrive(self.gradient, self.peak, self.side, rule)
        self.stop.restart()
        self.converged = False
        if self.observer is not None:
            self.observer.taught(ref.pose)

    def start(self) -> None:
        """The stage is at the start pose: the focus side's prior is the side of the z travel's
        middle the start is on (the focus is set near it)."""
        self.side = self.drive.side = FocusSide(initial=1.0 if self.stage.pose()[2] >= 0 else -1.0)
        self.smoothing = CoarseToFine(float(self.config.initial_smoothing_px), self.calibration)

    def noise_variance(self, grey: float) -> float:
        return self.calibration.noise.variance(grey)

    def set_gains(self, gains) -> None:
        self.gains = gains
        self.law.gains = self.handover_law.gains = self._law_gains()

    def _law_gains(self):
        if self.stop.refining_since is None:
            return self.gains
        return replace(self.gains, lam=self.gains.lam * self.stop.rule.refine_gain)

    def light_changed(self, new_level: bool = True) -> None:
        """The scene's light changed: G before and after do not lie on one focus peak."""
        self.peak.clear()
        self.stop.scene_changed()
        self.epoch += int(new_level)

    @property
    def done(self) -> bool:
        return self.stop_reason is not None

    def focus_height(self, q: Array) -> float:
        return self.reference.focus_height(q, self.stage.pivot)

    # -- one iteration ------------------------------------------------------------------
    def step(self) -> IterationRecord | None:
        """One servo iteration; returns None once the trial has stopped."""
        if self.done:
            return None
        t0 = time.perf_counter()
        # The focus-peak fit needs only past samples: it runs on the side worker during the grab.
        fit = self._submit(self.peak.fit) if self.law.z_from_gradient else None
        q = self.stage.pose()
        focus_h = self.focus_height(q)
        image = self.camera.grab()
        t1 = time.perf_counter()
        f = self._features(image)
        t2 = time.perf_counter()
        out = self._control(f, image, q, focus_h, fit)
        t3 = time.perf_counter()
        self.last_image = image
        truth = self.observer.pose_error(q) if self.observer is not None else NO_TRUTH
        light = self.observer.light_level if self.observer is not None else math.nan
        rec = IterationRecord(self.iteration, tuple(out.q_dot), tuple(truth), f.eI, abs(f.meas.e_G), f.meas.G,
                              f.meas.sigma_px, self.side.side, light, (t1 - t0) * 1e3, (t2 - t1) * 1e3,
                              (t3 - t2) * 1e3, tuple(q))
        self.records.append(rec)
        self.epochs.append(self.epoch)
        if self.observer is not None:
            self.trajectory.append(self.observer.sample_position(q))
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
            version = self.photometric.reference_version
            # Eq. 13's defocus-aware reference: I* blurred as much as G says the image is
            # (near a tilted target G's sigma is not the image's blur: I* itself).
            self.photometric.set_blur(meas.sigma_px if focus_z else 0.0, self.smoothing.smoothing_px)
            if self.photometric.reference_version != version:
                e, LtL, Lte, Bte = self._photometric_terms(image)
        ete = float(e @ e)
        noise_G = meas.noise
        if self.side.update(meas.G, self._predicted_dG, noise_G):
            meas = self.gradient.measure(image, self.side.side)
        return Features(e, LtL, Lte, Bte, ete, meas, noise_G, focus_z)

    def _photometric_terms(self, image: NDArray[np.uint8]):
        e = self.photometric.error(image)
        return (e, *self.photometric.normal_equations(image, e), self.wobble.Bte(e))

    def _control(self, f: Features, image: NDArray[np.uint8], q: Array, focus_h: float, fit) -> ControlOutput:
        """Eq. 5 through eq. 4's chain on the intensity axes, eq. 28 (or the hand-over) on z."""
        c = self.calibration
        p_pivot = c.T_cF[:3, :3] @ (np.asarray(self.stage.pivot, float) + q[:3]) + c.T_cF[:3, 3]
        kin = Kinematics.at(c.T_cF[:3, :3], p_pivot, self.stage.pose_rate_jacobian(q), self.reference.view_centre_c)
        base = LawInput(kin, f.LtL, f.Lte, self.iteration, self.noise_variance(cv2.mean(image)[0]),
                        misfit_variance(f.ete, f.e.size, f.LtL, f.Lte))
        self.xy_coarse = False
        if not self.law.z_from_gradient:
            out = self.law.compute(base)
        elif not f.focus_z:
            fit.result()
            self.drive.release()
            out = self.handover_law.compute(base)
        else:
            z = self.drive.command(fit.result(), f.meas, f.noise_G, focus_h, self.iteration, self.gains)
            LtL, Lte = self.wobble.normal_equations(f.LtL, f.Lte, f.Bte, z.known_m)
            inputs = replace(base, LtL=LtL, Lte=Lte, z=replace(z, response_Lte=self.photometric.z_response_Lte))
            out = self.law.compute(inputs)
            coarse = self.coarse.offset(image, out.remaining[:2])
            if coarse is not None:
                self.xy_coarse = True
                out = self.law.compute(replace(inputs, xy_offset_m=coarse))
        smoothing_done = self.smoothing.smoothing_px == 0
        if f.focus_z and aligned(np.mean(self.stop.remaining[-3:] + [out.remaining], axis=0),
                                 ~out.driven & smoothing_done, self.aligned_tilt_rad()):
            self.peak.add(focus_h, f.meas.G, f.meas.sigma_px)
        return out

    def _act(self, out: ControlOutput, f: Features, q: Array, focus_h: float) -> None:
        """Stop, or send the next setpoint q + q_dot dt to the stage."""
        if not np.all(np.isfinite(out.q_dot)) or not math.isfinite(f.eI):
            self._stop("numerical failure: a non-finite value in the features or the control law")
            return
        if self.config.models_defocus:
            self.smoothing.update(out.remaining)
        verdict = self._verdict(out, f.eI)
        if verdict is not None:
            self._stop(verdict.reason or "", verdict.converged)
            if self.converged and self.drive.z_peak is not None:
                self._settle_on_peak(q)
            return
        setpoint = self._command_base(q) + out.q_dot * self.gains.dt_s
        try:
            self.stage.move_to(setpoint)
        except UnreachablePose as exc:
            self._stop(f"stage refused the move: {exc}{self._refusal_context()}")
            return
        self._setpoint = setpoint
        if not self.calibration.sample_covers_view(self.stage.pose(), self.stage.pivot):
            self._stop("diverged: the die is leaving the field of view")
            return
        self._predicted_dG = f.meas.L_G * (self.focus_height(self.stage.pose()) - focus_h)
        if self.iteration >= self.max_iterations:
            self._stop(f"max iterations ({self.max_iterations}) reached without convergence: {self.unfinished()}")

    def _stop(self, reason: str, converged: bool = False) -> None:
        self.stop_reason, self.converged = reason, converged

    # -- the stop test --------------------------------------------------------------------
    def _verdict(self, out: ControlOutput, eI: float) -> Verdict | None:
        """Converged, stalled or diverged (a :class:`Verdict` with its reason), else None;
        begins the refinement phase when the window first settles."""
        stop, rule = self.stop, self.stop.rule
        z = None
        if self.law.z_from_gradient and not self.handover.handed_over:
            z = self.drive.status(self.focus_height(self.stage.pose()))
        settled = stop.settled(stop.axes_within(out, z), self.iteration)
        if settled is not None and settled.refine:
            self.law.gains = self.handover_law.gains = self._law_gains()
            self.peak.window += rule.refine_iterations
        elif settled is not None:
            ratio = self._residual_ratio(eI)
            if ratio > rule.residual_ratio:
                return Verdict(reason=f"stalled: the steps settled, but the intensity error is {ratio:.1f}x what the "
                               "sensor noise explains: the image does not match I* (a light change with light "
                               "compensation off, an occlusion, another sample?)")
            refined = f" after {rule.refine_iterations} refining iterations" if rule.refine_iterations else ""
            held = [AXES[i] for i in np.flatnonzero(~np.asarray(out.driven))]
            unresolved = f"; {', '.join(held)} not resolved by the image (held, not driven)" if held else ""
            return Verdict(reason=f"converged: remaining error within tolerance or noise on every axis{refined}"
                           f"{unresolved}", converged=True)
        if stop.diverging(eI, self.photometric.reference_version):
            return Verdict(reason=f"diverged: the intensity error grew above {rule.divergence_ratio:g}x its minimum")
        drift = defocus_drift(rule, self._z_history(), self._G_history(), self.epochs)
        return Verdict(reason=f"diverged: {drift}") if drift else None

    def _z_history(self) -> list[float]:
        return [r.pose[2] for r in self.records]

    def _G_history(self) -> list[float]:
        return [r.G_per_pixel for r in self.records]

    def _refusal_context(self) -> str:
        return refusal_context(self.stop.rule, self._z_history(), self._G_history(), self.epochs,
                               self.gradient.G_desired)

    def unfinished(self) -> str:
        """What an unconverged trial still lacked (observables only)."""
        G_last = self.records[-1].G_per_pixel if self.records else None
        return unfinished(self.stop, G_last, self.gradient.G_desired, self.residual_ratio)

    @property
    def residual_ratio(self) -> float | None:
        """The last e_I^2 per pixel over what the sensor noise explains (1 at a perfect match);
        None before the first iteration and while the reference is blurred or smoothed."""
        if not self.records or self.last_image is None or self.photometric.blur_px > 0:
            return None
        return self._residual_ratio(self.records[-1].eI_per_pixel)

    def _residual_ratio(self, eI: float) -> float:
        """e_I^2 per pixel over the current frame's noise variance (over the light gain squared)
        plus I*'s own over its frames."""
        image = self.last_image
        expected = (self.noise_variance(cv2.mean(image)[0]) / self.photometric.light_gain(image) ** 2
                    + self.gradient.desired_noise_variance)
        return eI / max(expected, QUANTISATION_VARIANCE_GREY2)

    # -- commands ------------------------------------------------------------------------
    def _command_base(self, q: Array) -> Array:
        """Where the next setpoint starts: the last unrounded setpoint while the stage sits on its
        rounding, so steps below the 1 nm / 1 µrad resolution accumulate instead of being rounded
        away; the measured pose once anything else has moved the stage."""
        sp = self._setpoint
        if sp is not None and np.all(np.abs(sp - q) <= np.asarray(self.stage.limits.resolution)):
            return sp
        return q

    def _settle_on_peak(self, q: Array) -> None:
        """Last move of a converged trial whose z the focus peak drives: onto it, without dither."""
        target = q.copy()
        target[2] += self.drive.z_peak - self.focus_height(q)
        try:
            self.stage.move_to(target)
        except UnreachablePose:
            pass

    def aligned_tilt_rad(self) -> float:
        """The rx, ry residual up to which focus-peak samples are kept (rad): a tilt theta
        spreads the die's depth across the view by theta h, kept to a quarter of the dither."""
        c = self.calibration.camera
        h_m = 0.5 * max(c.width_px, c.height_px) * self.calibration.object_pixel_m
        return max(ALIGNED_ROTATION_RAD, 0.25 * self.peak.dither_m / h_m)

    # -- what the loop reports -----------------------------------------------------------
    @property
    def z_source(self) -> str:
        """What drove z in the last iteration: "G" (eq. 28), "focus peak" or "intensity"."""
        if not self.law.z_from_gradient or self.handover.handed_over:
            return "intensity"
        return self.drive.source

    @property
    def xy_source(self) -> str:
        """What drove x, y in the last iteration: "coarse registration" or "intensity" (eq. 5)."""
        return "coarse registration" if self.xy_coarse else "intensity"

    def error_image(self) -> NDArray[np.float32] | None:
        """I - I* of the last grabbed image (grey levels, full frame), light-compensated as the feature is."""
        if self.last_image is None:
            return None
        return self.photometric.compensated(self.last_image) - self.reference.image
