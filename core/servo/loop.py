"""The servo runner: stage pose -> microscope image -> features -> control law -> stage command.

A trial is steppable one iteration at a time; between iterations the desired pose, the gains,
the light level and the noise may change (the web lab drives it this way). Stop rules use only
what a real set-up observes (images, the stage's reported pose, the control law's estimates);
the simulator's true pose is used only to report the error.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Iterator, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from core.geometry import invert, rotvec_from_rotation
from core.hardware.microscope import (
    MicroscopeConfig,
    Optics,
    Sensor,
    SimulatedMicroscope,
)
from core.hardware.sample import Die, procedural_die
from core.hardware.stage import AXES, SimulatedHexapod, UnreachablePose
from core.servo.control import (
    Gains,
    HybridLaw,
    IntensityLaw,
    Kinematics,
    misfit_variance,
)
from core.servo.features import (
    MAX_DITHER_SCALE,
    DefocusPlane,
    FocusPeak,
    FocusSide,
    GradientEnergyFeature,
    InteractionMode,
    Intrinsics,
    PhotometricFeature,
)

Method = Literal["hybrid", "intensity"]
Array = NDArray[np.float64]
UM, DEG = 1e-6, math.pi / 180.0
POSE_UNITS = np.array([UM, UM, UM, DEG, DEG, DEG])
"""Multiply an (µm, µm, µm, deg, deg, deg) vector by this to get SI (m, rad)."""
UNREFINED_DITHER_PX = 0.016
"""Focus-peak dither (px of blur) without a refinement phase: 0.4 µm at m = 40 px/mm."""
QUANTISATION_VARIANCE_GREY2 = 1.0 / 12.0
"""Variance of 8-bit rounding (grey^2): the least a frame's noise can be, whatever the camera says."""
MIN_PROJECTION_DISTANCE_M, MAX_PROJECTION_DISTANCE_M = 0.02, 10.0
"""Accepted perspective-centre distances: clear of the stage's 3 mm z travel, and up to a
practically orthographic 10 m."""


class _InlineExecutor:
    """Runs each submitted call at once, in the calling thread: the one-core loop."""

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        future.set_result(fn(*args))
        return future


_SECOND_CORE = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hvslab-features")
_FEATURE_WORKER: ThreadPoolExecutor | _InlineExecutor = _SECOND_CORE
"""Where the loop's side work runs: the focus-peak fit during render, e_I and L^T e while G is
measured (OpenCV and numpy release the GIL). One worker shared by every runner."""


def use_second_core(enabled: bool) -> bool:
    """Run the side work on a worker thread (default) or inline, e.g. in a process that is
    itself one of several single-threaded workers. Results are the same either way.
    Returns the previous setting."""
    global _FEATURE_WORKER
    previous = _FEATURE_WORKER is _SECOND_CORE
    _FEATURE_WORKER = _SECOND_CORE if enabled else _InlineExecutor()
    return previous


@dataclass(frozen=True)
class StopRule:
    """Convergence and divergence tests on observable quantities only."""

    tolerance: tuple[float, ...] = (0.01e-6, 0.01e-6, 0.01e-6, 2e-6, 2e-6, 1e-6)
    """Remaining-error tolerance per axis (m, rad) below which an axis counts as converged."""
    noise_sigmas: float = 3.0
    """An axis whose remaining error is within this many noise stds also counts as converged."""
    window: int = 8
    """Iterations over which the remaining-error estimates are averaged."""
    min_iterations: int = 10
    peak_std_px: float = 0.08
    """The focus-peak fit drives z once its std, as blur (m x std, eq. 15), is below this (px):
    2 µm at m = 40 px/mm. Blur units keep the rule right for any depth of field."""
    peak_converged_std_px: float = 0.004
    """z counts as converged only when the focus-peak fit is this sure of the peak (px of blur;
    0.1 µm at m = 40 px/mm)."""
    divergence_ratio: float = 3.0
    divergence_window: int = 20
    divergence_floor_grey2: float = 1.0
    """The divergence test compares e_I^2 with ``divergence_ratio`` times its minimum, but never
    with less than this (grey levels^2, an RMS of 1 grey level): with the sensor noise off the
    minimum falls to the quantisation's ~0.2 and the focus dither alone would triple it."""
    drift_window: int = 100
    drift_G_drop: float = 0.2
    drift_min_um: float = 100.0
    """Divergence by defocus: over the last ``drift_window`` iterations the stage's z moved one
    way by more than ``drift_min_um`` and G (eq. 17) fell by more than ``drift_G_drop`` (the
    means of the window's first and last tenths). The intensity-only law from the paper-compare
    start drifts away from focus that way, ever faster (0.7 to 2.8 µm per iteration)."""
    residual_ratio: float = 1.25
    """Convergence also needs e_I^2 per pixel within this factor of what the sensor noise explains
    at a perfect match (:meth:`ServoRunner._residual_ratio`): 0.83-1.00 in 25 converged trials
    measured (noise 0-5, light steps, tilted and off-home targets, other microscopes), lower
    where clipped pixels are left out. Above it the law has settled on a biased point and the
    trial stops as stalled: with light compensation off, a light step to 0.95 left 13.9x with
    rx 0.33 deg off, and one to 0.99 left 1.49x with rx 0.058 deg off."""
    refine_iterations: int = 24
    """Once the tests above first pass, keep servoing this many iterations at ``refine_gain``
    before declaring convergence (0 = stop at once)."""
    refine_gain: float = 0.125
    """Factor on lam while refining. At lam dt = 0.8 each step passes 80 % of one frame's noise
    to the pose; at 0.1 the pose averages ~20 frames. The focus-peak fit keeps the phase's
    samples too, so z is averaged alike."""
    dither_px: float = 0.128
    """Focus-peak z dither (px of blur; 3.2 µm at m = 40 px/mm, and at most 3.2e-5 of the
    projection distance, see :class:`core.servo.features.FocusPeak`). The wider it is, the surer the
    fit of the peak (at 0.128 px about 4x surer than at 0.016 px), but what the hybrid law's
    decoupling leaves of its alternating image scaling needs the refinement phase's lam/8 to
    average out of the tilt: with ``refine_iterations`` = 0 the runner uses at most
    :data:`UNREFINED_DITHER_PX` (see :attr:`focus_dither_px`)."""

    def __post_init__(self) -> None:
        if self.refine_iterations < 0 or not (0 < self.refine_gain <= 1):
            raise ValueError("refine_iterations must be >= 0 and refine_gain in (0, 1]")
        if not (math.isfinite(self.dither_px) and 0 < self.dither_px <= 0.2):
            raise ValueError("dither_px must be in (0, 0.2] px of blur")
        if not (math.isfinite(self.residual_ratio) and self.residual_ratio > 1):
            raise ValueError("residual_ratio must be a finite number > 1")
        if not (self.drift_window >= 10 and 0 < self.drift_G_drop < 1
                and math.isfinite(self.drift_min_um) and self.drift_min_um >= 0):
            raise ValueError("drift_window must be >= 10, drift_G_drop in (0, 1) and drift_min_um >= 0")

    @property
    def focus_dither_px(self) -> float:
        """The focus-peak dither the runner uses (px of blur)."""
        return self.dither_px if self.refine_iterations > 0 else min(self.dither_px, UNREFINED_DITHER_PX)


@dataclass(frozen=True)
class TrialConfig:
    """Everything that defines a trial. Poses are stage poses (m, rad)."""

    desired: tuple[float, ...] = (0.0,) * 6
    start_offset: tuple[float, ...] = (0.0,) * 6
    method: Method = "hybrid"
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
    defocus_px_per_m: float = Optics.defocus_px_per_m
    """m of eq. 15 for the simulated microscope: the depth of field (blur px per metre of defocus)."""
    projection_distance_m: float | None = None
    """The simulated microscope's perspective centre above the focal plane (m); None keeps the
    microscope's own (0.1 m for the one :func:`build_microscope` makes)."""
    width_px: int = 659
    height_px: int = 494
    stop: StopRule = field(default_factory=StopRule)
    scenario: str = "custom"

    def __post_init__(self) -> None:
        if self.method not in ("hybrid", "intensity"):
            raise ValueError(f"method must be hybrid or intensity, not {self.method!r}")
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
    def start(self) -> Array:
        return np.asarray(self.desired, float) + np.asarray(self.start_offset, float)


@dataclass
class IterationRecord:
    """One iteration. Velocities in m/s, rad/s; pose error in µm and degrees (camera frame)."""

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

    FIELDS = ("iteration", "vx", "vy", "vz", "wx", "wy", "wz", "x_um", "y_um", "z_um", "rx_deg", "ry_deg",
              "rz_deg", "eI_per_pixel", "eG_per_pixel", "G_per_pixel", "sigma_px", "focus_side", "light_level",
              "render_ms", "features_ms", "control_ms", "q_x", "q_y", "q_z", "q_rx", "q_ry", "q_rz")

    def row(self) -> list[float]:
        return [self.iteration, *self.v, *self.error_um_deg, self.eI_per_pixel, self.eG_per_pixel,
                self.G_per_pixel, self.sigma_px, self.focus_side, self.light_level, self.render_ms,
                self.features_ms, self.control_ms, *self.pose]

    @classmethod
    def from_row(cls, values) -> IterationRecord:
        """The record :meth:`row` wrote (values in FIELDS order, numbers or their text)."""
        v = [float(x) for x in values]
        if len(v) != len(cls.FIELDS):
            raise ValueError(f"a record has {len(cls.FIELDS)} values, not {len(v)}")
        if not (math.isfinite(v[0]) and v[0] >= 0 and v[0] == int(v[0])):
            raise ValueError(f"the iteration must be a whole number >= 0, not {values[0]!r}")
        return cls(int(v[0]), tuple(v[1:7]), tuple(v[7:13]), *v[13:22], tuple(v[22:28]))


def build_microscope(config: TrialConfig, die: Die | None = None) -> SimulatedMicroscope:
    die = die if die is not None else procedural_die()
    optics = replace(Optics(), width_px=config.width_px, height_px=config.height_px,
                     defocus_px_per_m=config.defocus_px_per_m, per_pixel_small_blur=config.focus_wobble)
    if config.projection_distance_m is not None:
        optics = replace(optics, projection_distance_m=config.projection_distance_m)
    mc = MicroscopeConfig(optics=optics, sensor=replace(Sensor(), noise_scale=config.noise),
                          light_level=config.light_level, seed=config.seed)
    return SimulatedMicroscope(die, mc)


def uses_defocus_term(config: TrialConfig) -> bool:
    """Whether the trial's L_I models a tilted target's defocus (:class:`core.servo.features.DefocusPlane`)."""
    return config.method == "hybrid" and config.defocus_aware


def max_target_blur_px(config: TrialConfig) -> float:
    """The corner blur (px) up to which ``config``'s law accepts a tilted target."""
    return MAX_TARGET_BLUR_PX if uses_defocus_term(config) else MAX_TARGET_BLUR_PX_WITHOUT_DEFOCUS_TERM


class UnusablePose(UnreachablePose):
    """A pose a trial cannot use: beyond the stage's reach, the die off the view, or too slanted
    a target. Its message is the reason alone."""

    def __init__(self, pose: Array, reason: str) -> None:
        super().__init__(pose, reason)
        self.args = (reason,)


MAX_TARGET_BLUR_PX = 4.0
"""Largest blur (px, eq. 15) a desired pose may leave at the view's corners with the centre in
focus (about 3.45° of ry or 4.6° of rx at 40 px/mm) when L_I models the target's defocus (the
hybrid, defocus-aware). Measured from the paper-6dof and paper-compare starts, seeds 0-1: at 4 px
every trial met the paper's bounds (|z| <= 0.017 µm, |rx|, |ry| <= 0.0024°, 65-111 iterations);
at 6-7 px they still did, but in up to 345 iterations and with rx up to 0.018°."""
MAX_TARGET_BLUR_PX_WITHOUT_DEFOCUS_TERM = 1.5
"""The same limit for laws whose L_I lacks the defocus term (the intensity-only baseline, or the
hybrid with ``defocus_aware`` off): at 1.95 px (ry 1.7°) rx ended 0.09° off."""
TILTED_TARGET_BLUR_PX = 0.1
"""A desired pose whose view blurs by more than this at its corners (px of blur, eq. 15) is
'tilted': only a band of its desired image is in focus, so G peaks wherever the most textured
band is sharpest, not at the desired z (1 µm off at 0.5°, no convergence at 1°, measured).
Near such a target the hybrid hands z, and the other axes, to the 6-DoF intensity law, whose
L_I then models the change of each pixel's blur (:func:`core.servo.features.defocus_interaction`)."""
HANDOVER_SIGMA_PX = (1.0, 4.0)
"""(hand over below, take back above): G's blur estimate between which a tilted target's z
passes from G to intensity and back."""
COARSE_MIN_BLUR_PX = 32.0
"""Reference blur (px) from which the coarse registration may drive x, y (:meth:`ServoRunner._coarse_offset`):
four times its 8 px resolution."""
COARSE_MIN_GAIN = 0.15
"""How much better (in normalised cross-correlation) the coarse registration's offset must match
than the law's own estimate to override it. At the first iteration: 0.934 against -0.576 from
(0, -0.94, 1.44) mm (the law's 21 µm for a 940 µm y offset), 0.966 against 0.305 from the
paper-6dof start, and 0.923 against 0.828 at a target whose start view is 5 µm inside the
die's edge, where the blurred edge misleads the correlation (its peak was 600 µm off in y)."""
Z_RESPONSE_STEP_DITHERS = 4.0
MIN_Z_RESPONSE_STEP_M = 12.8e-6
"""The z response (:meth:`ServoRunner._z_step_frames`) is measured this many focus
dithers above and below the target, and at least this far (12.8 µm at the defaults): 8 frames
a side gave the same L^T response as 16 within 5 % there, and within 5-60 % at the dither
itself. The central difference cancels the blur however far it steps."""
ALIGNED_SHIFT_M = 1e-6
ALIGNED_ROTATION_RAD = 0.01 * DEG
"""Focus-peak samples are kept while x, y are within ALIGNED_SHIFT_M and rz (and at least rx,
ry, see :meth:`ServoRunner.aligned_tilt_rad`) within ALIGNED_ROTATION_RAD."""


def _z_and_G_trend(window: list[IterationRecord]) -> tuple[float, float, float]:
    """(how far stage z moved over ``window`` in µm, mean G of its first tenth, of its last)."""
    tenth = max(len(window) // 10, 1)
    G = np.array([r.G_per_pixel for r in window])
    return (window[-1].pose[2] - window[0].pose[2]) / UM, float(G[:tenth].mean()), float(G[-tenth:].mean())


class ServoRunner:
    """Runs one trial; ``step()`` performs one iteration and returns its record."""

    def __init__(self, config: TrialConfig, die: Die | None = None, microscope: SimulatedMicroscope | None = None):
        self.microscope = microscope if microscope is not None else build_microscope(config, die)
        self.stage = SimulatedHexapod()
        self.microscope.pivot_m = np.asarray(self.stage.pivot, float)
        self.config = config
        self.reset(config)

    # -- set-up -------------------------------------------------------------------------
    def reset(self, config: TrialConfig | None = None) -> None:
        """Start a new trial: move to the start pose, record the desired image and features."""
        config = config or self.config
        m = self.microscope
        d = config.projection_distance_m
        if d is not None and m.config.optics.projection_distance_m != d:
            # The camera's pose and intrinsics follow from it: a new microscope on the same die.
            optics = replace(m.config.optics, projection_distance_m=d)
            m = SimulatedMicroscope(m.die, replace(m.config, optics=optics), pivot_m=m.pivot_m)
        for pose, role in ((np.asarray(config.desired, float), "desired"), (config.start, "start")):
            why = self.pose_problem(pose, role, m, config.defocus_px_per_m, config)
            if why:
                raise UnusablePose(pose, why)
        self.config, self.microscope = config, m
        if m.config.optics.defocus_px_per_m != config.defocus_px_per_m:
            m.config = replace(m.config, optics=replace(m.config.optics, defocus_px_per_m=config.defocus_px_per_m))
        m.noise_scale = config.noise
        m.light_level = config.light_level
        m.reseed(config.seed)
        self.gains = config.gains
        self.iteration = 0
        self.last_image: NDArray[np.uint8] | None = None
        self.records: list[IterationRecord] = []
        self.stop_reason: str | None = None
        self.converged = False
        self._eI_reference = -1
        self._remaining: list[Array] = []
        self._remaining_std: list[Array] = []
        self._unsettled: list[tuple[int, float]] = []
        """Axes (indices) that failed the last stop test, with their window-mean remaining estimate (m, rad)."""
        self._best_eI = math.inf
        self._diverging_streak = 0
        self._prev_pred_dG = 0.0
        self._setpoint: Array | None = None
        self.refining_since: int | None = None
        """Iteration at which the refinement phase began (None before; see StopRule)."""
        self.stage.move_to(np.asarray(config.desired, float))
        self.set_desired(np.asarray(config.desired, float), move_back=False)
        self.stage.move_to(config.start)
        # Prior for the focus side: the focus is set near the middle of the z travel.
        self.focus_side = FocusSide(initial=1.0 if self.stage.pose()[2] >= 0 else -1.0)
        self._z_std = 0.0
        self._z_peak: float | None = None
        self._xy_coarse = False
        self._smoothing_px, self._settled = float(config.initial_smoothing_px), 0
        self.trajectory: list[Array] = []

    def pose_problem(self, pose: Array, role: str = "desired", microscope: SimulatedMicroscope | None = None,
                     m_px_per_m: float | None = None, config: TrialConfig | None = None) -> str:
        """Why ``pose`` (m, rad) cannot be a trial's ``role`` ("desired" or "start") pose, or "".

        Beyond the stage's reach, the die must fill the view (the image needs it), and a
        desired pose may tilt the die only so far that, with the view centre in focus, its
        corners blur by at most :func:`max_target_blur_px` of ``config`` (the trial's own by default)."""
        m = microscope or self.microscope
        limit = max_target_blur_px(config or self.config)
        ok, why = self.stage.geometry.reachable(pose, self.stage.limits)
        if not ok:
            return f"{role} pose is outside the stage's reach: {why}"
        if not m.die_covers_view(pose):
            return f"at the {role} pose the die would not fill the microscope's field of view"
        blur = (m_px_per_m or m.config.optics.defocus_px_per_m) * m.view_depth_spread_m(pose)
        if role == "desired" and blur > limit:
            return (f"the desired pose tilts the die so far that, with the view centre in focus, the "
                    f"view's corners blur by {blur:.2f} px (at most {limit:g} px: beyond it this law is "
                    "not known to reach so slanted a target within the paper's accuracy)")
        return ""

    def set_desired(self, pose: Array, move_back: bool = True) -> None:
        """Teach a new desired pose: visit it, grab the desired image, come back (m, rad)."""
        pose = np.asarray(pose, float)
        why = self.pose_problem(pose, "desired")
        if why:
            raise UnusablePose(pose, why)
        here = self.stage.pose()
        self.stage.move_to(pose)
        self.desired_pose = self.stage.pose()
        self.microscope.focus_at(self.desired_pose)
        self.desired_image = self._mean_frame(self.desired_pose)
        self._build_features()
        if move_back:
            self.stage.move_to(here)
        self.T_cD_desired = self.microscope.die_in_camera(self.desired_pose)
        self._target_depth_spread_m = self.microscope.view_depth_spread_m(self.desired_pose)
        if uses_defocus_term(self.config) and self.target_blur_px > TILTED_TARGET_BLUR_PX:
            # Near a tilted target the intensity law drives z and the tilt: give it their blur cue.
            n = self.T_cD_desired[:3, 2]
            plane = DefocusPlane(tuple(n), float(n @ self.T_cD_desired[:3, 3]), self.microscope.focus_depth_m,
                                 self.microscope.config.optics.defocus_px_per_m)
            self.photometric.set_defocus_plane(plane, self._mean_frame(self.desired_pose))
        self.focus_peak = FocusPeak(self.gradient.model, self.gradient.m, dither_px=self.config.stop.focus_dither_px,
                                    max_dither_m=MAX_DITHER_SCALE * self.microscope.config.optics.projection_distance_m)
        if self.config.method == "hybrid" and self.target_blur_px <= TILTED_TARGET_BLUR_PX:
            step = max(Z_RESPONSE_STEP_DITHERS * self.focus_peak.dither_m, MIN_Z_RESPONSE_STEP_M)
            frames = self._z_step_frames(step)
            self.photometric.set_z_response(None if frames is None else (frames[0] - frames[1]) / np.float32(2.0 * step))
            self.focus_peak.scale_slope_per_m = 0.0 if frames is None else self._scale_slope(frames, step)
            if self.config.defocus_aware and self.config.focus_wobble:
                self.photometric.set_wobble_source(self._mean_frame(self.desired_pose), self.gradient.m)
        self._remaining, self._remaining_std = [], []
        self._coarse_done = False
        self.converged = False
        self.refining_since = None  # the new law and focus-peak fit start unrefined

    def _z_step_frames(self, step_m: float) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
        """Mean frames (``desired_frames`` each) grabbed ``step_m`` above and below the desired
        pose, or None where the stage cannot go. Their difference over 2 ``step_m`` is the
        image's change per metre of stage z (the z response, grey per m, full frame): the
        central difference cancels the defocus blur, even in z about the focus, and leaves the
        image scale and whatever else z moves."""
        q = np.asarray(self.desired_pose, float)
        frames = []
        for sign in (1.0, -1.0):
            pose = q + sign * step_m * np.eye(6)[2]
            if not self.stage.geometry.reachable(pose, self.stage.limits)[0]:
                return None
            frames.append(self._mean_frame(pose))
        return frames[0], frames[1]

    def _scale_slope(self, frames: tuple[NDArray[np.float32], NDArray[np.float32]], step_m: float) -> float:
        """s = d ln G / dz from the image scale alone (1/m, :class:`core.servo.features.FocusPeak`):
        (G+ - G-) / ((G+ + G-) step) over the frames ``step_m`` above and below the in-focus
        desired pose. The defocus blurs both alike (eq. 15 is symmetric) and cancels from the
        ratio. G is taken as the focus-peak fit takes it (:meth:`GradientEnergyFeature.energy`):
        light compensation rescales it by the view's mean grey, which the scale moves too."""
        G_up, G_down = (self.gradient.energy(f) for f in frames)
        return float((G_up - G_down) / ((G_up + G_down) * step_m)) if G_up + G_down > 0 else 0.0

    def _mean_frame(self, pose: Array) -> NDArray[np.float32]:
        """The mean of ``desired_frames`` frames grabbed at stage pose ``pose``."""
        frames = self.microscope.render_frames(pose, self.config.desired_frames)
        return np.mean(np.asarray(frames, np.float32), axis=0, dtype=np.float32)

    def _build_features(self) -> None:
        m, cfg = self.microscope, self.config
        o = m.config.optics
        u0, v0 = o.principal_point
        # Eq. 8's constant Z and the control twist's reference point: the desired die depth,
        # which the focus was set to.
        depth = self.microscope.focus_depth_m
        self.intrinsics = Intrinsics(o.px, o.px, u0, v0, depth)
        self._view_centre = np.array([0.0, 0.0, depth])
        T_F_view = m.T_Fc @ np.append(self._view_centre, 1.0)
        self._focus_point_P = (invert(self.stage.geometry.platform_transform(self.desired_pose)) @ T_F_view)[:3]
        self._focus_height_offset = self._focus_point_height(self.desired_pose) - float(self.desired_pose[2])
        self.photometric = PhotometricFeature(self.desired_image, self.intrinsics, mode=cfg.interaction,
                                              light_compensation=cfg.light_compensation)
        self.gradient = GradientEnergyFeature(self.desired_image, o.defocus_px_per_m,
                                              noise_variance=self._noise_variance,
                                              desired_frames=cfg.desired_frames,
                                              light_compensation=cfg.light_compensation)
        max_rate = np.asarray(self.stage.limits.max_speed, float)
        self.law = (HybridLaw if cfg.method == "hybrid" else IntensityLaw)(self.gains, max_rate)
        self._handover_law = IntensityLaw(self.gains, max_rate)
        self._handed_over = False

    @property
    def target_blur_px(self) -> float:
        """Largest defocus blur (px, eq. 15) in the desired image: 0 for a level target, m
        theta h for one tilted by theta (h the view's half extent across the tilt axis)."""
        return self.gradient.m * self._target_depth_spread_m

    @property
    def z_source(self) -> str:
        """What drove z in the last iteration: "G" (eq. 28), "focus peak" (the fit near focus) or
        "intensity" (the baseline law, or the hybrid near a tilted target)."""
        if not isinstance(self.law, HybridLaw) or self._handed_over:
            return "intensity"
        return "focus peak" if self._z_peak is not None else "G"

    @property
    def xy_source(self) -> str:
        """What drove x, y in the last iteration: "coarse registration" (the hybrid's
        cross-correlation under heavy blur, :meth:`_coarse_offset`) or "intensity" (eq. 5)."""
        return "coarse registration" if self._xy_coarse else "intensity"

    def _focus_drives_z(self, sigma_px: float) -> bool:
        """Whether G drives z this iteration (eq. 28) or, near a tilted target, intensity does;
        updates the hand-over from G's blur estimate ``sigma_px`` (with hysteresis)."""
        if self.target_blur_px <= TILTED_TARGET_BLUR_PX:
            return True
        below, above = HANDOVER_SIGMA_PX
        if sigma_px < below:
            self._handed_over = True
        elif sigma_px > above:
            self._handed_over = False
        return not self._handed_over

    def _noise_variance(self, grey: float) -> float:
        return float(self.microscope.noise_std_grey(np.float64(grey)) ** 2)

    def set_gains(self, gains: Gains) -> None:
        self.gains = gains
        self.law.gains = self._handover_law.gains = self._law_gains()

    def _law_gains(self) -> Gains:
        if self.refining_since is None:
            return self.gains
        return replace(self.gains, lam=self.gains.lam * self.config.stop.refine_gain)

    def _begin_refinement(self) -> None:
        self.refining_since = self.iteration
        self.law.gains = self._handover_law.gains = self._law_gains()
        self.focus_peak.window += self.config.stop.refine_iterations

    def set_light(self, level: float) -> None:
        if not (math.isfinite(level) and level > 0):
            raise ValueError("light level must be a finite number > 0")
        self.microscope.light_level = float(level)
        self.focus_peak.clear()  # G before and after a light change do not lie on one parabola
        self._best_eI = math.inf
        self._diverging_streak = 0

    def error_image(self) -> NDArray[np.float32] | None:
        """I - I* of the last grabbed image (grey levels, full frame), light-compensated as the feature is."""
        if self.last_image is None:
            return None
        return self.photometric.compensated(self.last_image) - self.desired_image

    @property
    def done(self) -> bool:
        return self.stop_reason is not None

    # -- the loop -----------------------------------------------------------------------
    def pose_error(self) -> Array:
        """True pose error of the die, camera frame: (x, y, z) µm and rotation vector in degrees."""
        T = self.microscope.die_in_camera(self.stage.pose())
        dt = T[:3, 3] - self.T_cD_desired[:3, 3]
        dr = rotvec_from_rotation(T[:3, :3] @ self.T_cD_desired[:3, :3].T)
        return np.concatenate([dt / UM, dr / DEG])

    def _stop(self, reason: str, converged: bool = False) -> None:
        self.stop_reason, self.converged = reason, converged

    def step(self) -> IterationRecord | None:
        """One servo iteration; returns None once the trial has stopped."""
        if self.done:
            return None
        cfg, k = self.config, self.iteration
        for it, level in cfg.light_steps:
            if it == k:
                self.set_light(level)
        t0 = time.perf_counter()
        hybrid = isinstance(self.law, HybridLaw)
        # The focus-peak fit needs only past samples: it runs on the other core during render.
        peak_fit = _FEATURE_WORKER.submit(self.focus_peak.fit) if hybrid else None
        q = self.stage.pose()
        focus_h = self.focus_height(q)
        image = self.microscope.render(q)
        t1 = time.perf_counter()
        side = self.focus_side.side
        # Speculatively against the current reference, in parallel with G; recomputed below in
        # the (approach-only) case where G's sigma makes set_blur rebuild the reference.
        photometric = _FEATURE_WORKER.submit(self._photometric_terms, image)
        meas = self.gradient.measure(image, side)
        e, LtL, Lte, Bte = photometric.result()
        focus_z = hybrid and self._focus_drives_z(meas.sigma_px)
        if cfg.method == "hybrid" and cfg.defocus_aware:
            version = self.photometric.reference_version
            # Near a tilted target G's sigma is not the image's blur: compare with I* itself.
            self.photometric.set_blur(meas.sigma_px if focus_z else 0.0, self._smoothing_px)
            if self.photometric.reference_version != version:
                e, LtL, Lte, Bte = self._photometric_terms(image)
        ete = float(e @ e)
        eI = ete / e.size
        t2 = time.perf_counter()
        noise_G = meas.noise
        if self.focus_side.update(meas.G, self._prev_pred_dG, noise_G):
            meas = self.gradient.measure(image, self.focus_side.side)
        kin = Kinematics.at(self.microscope.T_cF[:3, :3], self._pivot_in_camera(q),
                            self.stage.geometry.pose_rate_jacobian(q), self._view_centre)
        noise_var = self._noise_variance(cv2.mean(image)[0])
        misfit_var = misfit_variance(ete, e.size, LtL, Lte)
        self._xy_coarse = False
        if hybrid and not focus_z:
            peak_fit.result()  # started before it was known whether G drives z
            self._z_peak = None
            out = self._handover_law.compute(kin, LtL, Lte, k, noise_var, misfit_var)
        elif hybrid:
            peak = FocusPeak.with_std(peak_fit.result(), noise_G)
            self._z_peak = None
            dither = self.focus_peak.dither_m * (1 if k % 2 else -1)
            if peak is not None and peak[1] * self.gradient.m < self.config.stop.peak_std_px:
                self._z_peak = peak[0]
                z_offset, self._z_std = focus_h - peak[0] - dither, peak[1]
                z_limit = self.gains.lam_z * self.gains.dt_s * max(abs(z_offset), meas.distance_m)
                z_known = focus_h - peak[0]
            else:
                z_offset = meas.e_G / meas.L_G if meas.L_G != 0 else 0.0
                z_known = None
                self._z_std = self.gradient.model.sigma_from_ratio(1.0 - noise_G / self.gradient.G_desired) / self.gradient.m
                z_limit = self.focus_side.step_limit(self.gains.lam_z * self.gains.dt_s * meas.distance_m)
                if meas.L_G == 0:
                    # Where G reaches G* (sigma = 0, L_G = 0) e_G / L_G would stop z wherever it
                    # is; the dither keeps sampling both sides until the fit can place the peak.
                    z_offset -= dither
                    z_limit = max(z_limit, 2 * self.gains.lam_z * self.gains.dt_s * self.focus_peak.dither_m)
            if z_known is not None and Bte is not None:
                # Dithered off focus by a known offset, the view's blur shows the tilt.
                LtL, Lte = self.photometric.wobble_normal_equations(LtL, Lte, Bte, -z_known)
            out = self.law.compute(kin, LtL, Lte, z_offset, z_limit, k, noise_var, z_known, misfit_var,
                                   self.photometric.z_response_Lte)
            coarse = self._coarse_offset(image, out.remaining[:2])
            self._xy_coarse = coarse is not None
            if coarse is not None:
                out = self.law.compute(kin, LtL, Lte, z_offset, z_limit, k, noise_var, z_known, misfit_var,
                                       self.photometric.z_response_Lte, coarse)
        else:
            out = self.law.compute(kin, LtL, Lte, k, noise_var, misfit_var)
        if focus_z and self._aligned(np.mean(self._remaining[-3:] + [out.remaining], axis=0),
                                    ~out.driven & (self._smoothing_px == 0), self.aligned_tilt_rad()):
            # Only samples of an aligned image lie on one G(z) curve: a residual tilt or shift
            # lowers G as defocus would, and would bias the focus-peak fit. Axes the image cannot
            # resolve are skipped, but not while the coarse-to-fine smoothing is what hides them.
            self.focus_peak.add(focus_h, meas.G, meas.sigma_px)
        t3 = time.perf_counter()
        self.last_image = image
        rec = IterationRecord(k, tuple(out.q_dot), tuple(self.pose_error()), eI, abs(meas.e_G), meas.G,
                              meas.sigma_px, self.focus_side.side, self.microscope.light_level,
                              (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, tuple(q))
        self.records.append(rec)
        self.trajectory.append(self.microscope.die_in_camera(q)[:3, 3].copy())
        self.iteration += 1
        if not np.all(np.isfinite(out.q_dot)) or not math.isfinite(eI):
            self._stop("numerical failure: a non-finite value in the features or the control law")
            return rec
        if cfg.method == "hybrid" and cfg.defocus_aware:
            self._refine_scale(out.remaining)
        if self._check_stop(out, eI):
            if self.converged and self._z_peak is not None:
                self._settle_on_peak(q)
            return rec
        setpoint = self._command_base(q) + out.q_dot * self.gains.dt_s
        try:
            self.stage.move_to(setpoint)
        except UnreachablePose as exc:
            self._stop(f"stage refused the move: {exc}{self._refusal_context()}")
            return rec
        self._setpoint = setpoint
        if not self.microscope.die_covers_view(self.stage.pose()):
            self._stop("diverged: the die is leaving the field of view")
            return rec
        self._prev_pred_dG = meas.L_G * (self.focus_height(self.stage.pose()) - focus_h)
        if self.iteration >= cfg.max_iterations:
            self._stop(f"max iterations ({cfg.max_iterations}) reached without convergence: {self._unfinished()}")
        return rec

    def _coarse_offset(self, image: NDArray[np.uint8], law_xy_m: Array) -> Array | None:
        """The coarse registration's (x, y) offset (m) where it should drive x, y, else None.

        Under heavy blur the linearised L_I reads a large shift poorly: from (0, -0.94, 1.44)
        mm its estimate of the 940 µm y offset was 21 µm, and the 5-axis solve drove x at 5
        mm/s until the die left the view. While the reference is blurred by at least
        :data:`COARSE_MIN_BLUR_PX` (defocus-aware hybrid only), the shift found by normalised
        cross-correlation drives x, y instead where it is more than half the blur (the linear
        law's reach) from the law's own estimate ``law_xy_m`` and correlates better there by
        :data:`COARSE_MIN_GAIN`. Once it is within half the blur of no offset, the law drives
        x, y for the rest of the approach."""
        p = self.photometric
        if self._coarse_done or not self.config.defocus_aware or p.blur_px < COARSE_MIN_BLUR_PX:
            return None
        offset, score, law_score = p.coarse_registration(image, (float(law_xy_m[0]), float(law_xy_m[1])))
        reach_m = 0.5 * p.blur_px * p.intrinsics.depth_m / p.intrinsics.px
        if np.hypot(*offset) <= reach_m:
            self._coarse_done = True
            return None
        if np.hypot(*(offset - law_xy_m)) <= reach_m or score - law_score < COARSE_MIN_GAIN:
            return None
        return offset

    def _unfinished(self) -> str:
        """What an unconverged trial still lacked, from observables only: the axes the stop test
        did not pass, with the law's own window-mean estimate of their remaining error, and G
        against G* (eq. 17-18)."""
        parts = []
        if self.refining_since is not None:
            parts.append(f"refining since iteration {self.refining_since}")
        if self._unsettled:
            est = ", ".join(f"{AXES[i]} {value / POSE_UNITS[i]:.3g}{' µm' if i < 3 else '°'}" for i, value in self._unsettled)
            parts.append(f"not settled on {', '.join(AXES[i] for i, _ in self._unsettled)} (estimated remaining {est})")
        if self.records and self.gradient.G_desired > 0:
            parts.append(self._G_status())
        ratio = self.residual_ratio
        if ratio is not None and ratio > self.config.stop.residual_ratio:
            parts.append(f"the intensity error is {ratio:.1f}x what the sensor noise explains: the image does "
                         "not match I*")
        return "; ".join(parts) or "the stop test's window was not yet full"

    def _G_status(self) -> str:
        """The last G against G* (eq. 18), saying so when the die is out of focus."""
        ratio = self.records[-1].G_per_pixel / self.gradient.G_desired
        pct = f"{100 * ratio:.0f}" if ratio >= 0.1 else f"{100 * ratio:.2g}"
        return f"G at {pct} % of G*" + (": the die is still out of focus" if ratio < 0.5 else "")

    def _refusal_context(self) -> str:
        """After a refused stage move, how the trial got there, from observables: where z went
        since the start (or the last light change) while G fell, and G against G*."""
        if len(self.records) < 10 or self.gradient.G_desired <= 0:
            return ""
        start = len(self.records) - 1
        while start > 0 and self.records[start - 1].light_level == self.records[-1].light_level:
            start -= 1
        run = self.records[start:]
        if len(run) < 10:
            return f" ({self._G_status()})"
        moved, before, after = _z_and_G_trend(run)
        trend = ""
        if abs(moved) >= self.config.stop.drift_min_um / 2 and before > 0 and after < 0.9 * before:
            trend = (f"over {len(run)} iterations z moved {abs(moved):.0f} µm {'up' if moved > 0 else 'down'} "
                     f"while G fell by {100 * (1 - after / before):.0f} %: the law drove the die away from focus; ")
        return f" ({trend}{self._G_status()})"

    def _command_base(self, q: Array) -> Array:
        """Where the next setpoint starts: the last unrounded setpoint while the stage sits on its
        rounding, so steps below the 1 nm / 1 µrad resolution accumulate instead of being rounded
        away (a sub-µrad rz residual would otherwise stay for ever with the sensor noise off);
        the measured pose once anything else has moved the stage."""
        sp = self._setpoint
        if sp is not None and np.all(np.abs(sp - q) <= np.asarray(self.stage.limits.resolution)):
            return sp
        return q

    def _photometric_terms(self, image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], Array, Array, Array | None]:
        """e_I (eq. 6), the LM law's normal equations L^T L, L^T e (eq. 5) for ``image``, and the
        focus-wobble term's B^T e where it applies (hybrid, level target, sharp reference)."""
        e = self.photometric.error(image)
        # Only with light compensation: B^T of a gain's (k - 1) I* in e flips with the dither
        # too, and rocked the tilt so that z never settled (a raw step to light 0.95).
        use = isinstance(self.law, HybridLaw) and self.config.focus_wobble and self.config.light_compensation
        Bte = self.photometric.wobble_Lte(e) if use else None
        return (e, *self.photometric.normal_equations(image, e), Bte)

    @staticmethod
    def _aligned(remaining: Array, unresolved: NDArray[np.bool_], tilt_rad: float = ALIGNED_ROTATION_RAD) -> bool:
        """The intensity axes' remaining-error estimates (averaged over 4 iterations to tame the
        noise) are within 1 µm, ``tilt_rad`` in rx, ry and 0.01° in rz (view-centred twist
        axes), ignoring the ``unresolved`` axes, those the law's observability gate left
        undriven: with a far perspective centre rx, ry are known to ~0.06° only, and so slight a
        tilt does not bias G."""
        tolerance = np.array([ALIGNED_SHIFT_M, ALIGNED_SHIFT_M, np.inf, tilt_rad, tilt_rad, ALIGNED_ROTATION_RAD])
        return bool(np.all((np.abs(remaining) < tolerance) | unresolved))

    def aligned_tilt_rad(self) -> float:
        """The rx, ry residual up to which focus-peak samples are kept (rad): a tilt theta
        spreads the die's depth across the view by theta h (h the view's larger half extent at
        the focal plane), which is kept to a quarter of the focus dither in z, and never below
        0.01°. At the defaults (3.2 µm, h = 1.65 mm) that is 0.028°."""
        o = self.microscope.config.optics
        h_m = 0.5 * max(o.width_px, o.height_px) * o.pixel_m
        return max(ALIGNED_ROTATION_RAD, 0.25 * self.focus_peak.dither_m / h_m)

    def _refine_scale(self, remaining: Array) -> None:
        """Coarse-to-fine: halve the smoothing once the estimated remaining image motion is
        well inside it (twice in a row), down to none."""
        if self._smoothing_px <= 0:
            return
        o = self.microscope.config.optics
        motion_px = max(float(np.hypot(remaining[0], remaining[1])) / o.pixel_m,
                        abs(float(remaining[5])) * 0.5 * float(np.hypot(o.width_px, o.height_px)))
        self._settled = self._settled + 1 if motion_px < 0.25 * self._smoothing_px else 0
        if self._settled >= 2:
            self._smoothing_px = 0.0 if self._smoothing_px < 1.0 else 0.5 * self._smoothing_px
            self._settled = 0

    def _settle_on_peak(self, q: Array) -> None:
        """Last move of a converged hybrid trial: z onto the fitted focus peak, without dither."""
        target = q.copy()
        target[2] += self._z_peak - self.focus_height(q)
        try:
            self.stage.move_to(target)
        except UnreachablePose:
            pass

    def focus_height(self, q: Array) -> float:
        """The focus coordinate of stage pose ``q`` (m, stage z units): the height in F of the
        platform point that the desired pose puts at the view centre, offset so that it equals
        q_z at the desired orientation. The focus-peak fit and the z step of eq. 28 use it rather
        than q_z: about a pivot away from the view centre (a target off home), a tilt moves the
        viewed point in depth by the lever arm times the angle (0.05 deg at 3 mm: 2.6 um)."""
        return self._focus_point_height(q) - self._focus_height_offset

    def _focus_point_height(self, q: Array) -> float:
        """Height in F (m) of the platform point the desired pose puts at the view centre."""
        T = self.stage.geometry.platform_transform(q)
        return float(T[2, :3] @ self._focus_point_P + T[2, 3])

    def _pivot_in_camera(self, q: Array) -> Array:
        T = self.microscope.T_cF
        return T[:3, :3] @ (np.asarray(self.stage.pivot, float) + q[:3]) + T[:3, 3]

    def _check_stop(self, out, eI: float) -> bool:
        """Converged when, over the last ``window`` iterations, the mean remaining-error estimate
        of every axis is within tolerance or within noise (std / sqrt(window)).

        While the hybrid dithers z about a fitted focus peak, the estimates scatter by more than
        the sensor noise predicts (the dither's image changes), and the window mean's std is
        taken as the larger of the two: at a 0.3 m perspective centre the x, y, rz means hovered
        at 1-2.5x a noise-only threshold for ~300 iterations (m = 10 px/mm, seed 0: 355
        iterations, now 216; m = 9, seed 1: the iteration limit, now 99)."""
        rule, k = self.config.stop, self.iteration
        std = out.remaining_std.copy()
        self._remaining.append(out.remaining)
        self._remaining_std.append(std)
        recent = np.array(self._remaining[-rule.window:])
        noise = np.array(self._remaining_std[-rule.window:]).mean(axis=0) / math.sqrt(rule.window)
        if isinstance(self.law, HybridLaw) and self._z_peak is not None and len(recent) > 1:
            noise = np.maximum(noise, recent.std(axis=0, ddof=1) / math.sqrt(len(recent)))
        within = np.abs(recent.mean(axis=0)) <= np.maximum(np.array(rule.tolerance), rule.noise_sigmas * noise)
        # An axis the law holds (its estimate's noise exceeds the observability gate) cannot be
        # resolved further; the stop reason names it. Its biased mean once kept a 0.6 m trial
        # hovering at 1.0-1.4x the threshold until the dither's scatter happened to widen it.
        within |= ~np.asarray(out.driven)
        if isinstance(self.law, HybridLaw) and not self._handed_over:
            # z is done only once the focus-peak fit is full and the stage sits on its peak.
            q_z = self.focus_height(self.stage.pose())
            within[2] = (self._z_peak is not None and self.focus_peak.full
                         and self._z_std * self.gradient.m <= rule.peak_converged_std_px
                         and abs(q_z - self._z_peak) <= self.focus_peak.dither_m + rule.noise_sigmas * self._z_std)
        self._unsettled = [(int(i), float(recent.mean(axis=0)[i])) for i in np.flatnonzero(~within)]
        if len(recent) == rule.window and np.all(within) and k >= rule.min_iterations:
            if self.refining_since is None and rule.refine_iterations > 0:
                self._begin_refinement()
            elif self.refining_since is None or k - self.refining_since >= rule.refine_iterations:
                ratio = self._residual_ratio(eI)
                if ratio > rule.residual_ratio:
                    self._stop(f"stalled: the steps settled, but the intensity error is {ratio:.1f}x what the "
                               "sensor noise explains: the image does not match I* (a light change with light "
                               "compensation off, an occlusion, another sample?)")
                    return True
                refined = f" after {rule.refine_iterations} refining iterations" if rule.refine_iterations else ""
                held = [AXES[i] for i in np.flatnonzero(~np.asarray(out.driven))]
                unresolved = f"; {', '.join(held)} not resolved by the image (held, not driven)" if held else ""
                self._stop(f"converged: remaining error within tolerance or noise on every axis{refined}{unresolved}",
                           converged=True)
                return True
        if self.photometric.reference_version != self._eI_reference:
            self._eI_reference, self._best_eI, self._diverging_streak = self.photometric.reference_version, math.inf, 0
        self._best_eI = min(self._best_eI, eI)
        self._diverging_streak = self._diverging_streak + 1 if eI > rule.divergence_ratio * max(self._best_eI, rule.divergence_floor_grey2) else 0
        if self._diverging_streak >= rule.divergence_window:
            self._stop(f"diverged: the intensity error grew above {rule.divergence_ratio:g}x its minimum")
            return True
        drift = self._defocus_drift()
        if drift:
            self._stop(f"diverged: {drift}")
            return True
        return False

    @property
    def residual_ratio(self) -> float | None:
        """The last iteration's e_I^2 per pixel over what the sensor noise explains (1 at a perfect
        match; :attr:`StopRule.residual_ratio`). None before the first iteration and while the
        error compares blurred or smoothed images, whose noise is not the sensor's."""
        if not self.records or self.last_image is None or self.photometric.blur_px > 0:
            return None
        return self._residual_ratio(self.records[-1].eI_per_pixel)

    def _residual_ratio(self, eI: float) -> float:
        """e_I^2 per pixel (eq. 6) over what the sensor noise alone leaves at a perfect match: the
        current frame's noise variance over the light gain squared plus I*'s over its frames."""
        image = self.last_image
        expected = (self._noise_variance(cv2.mean(image)[0]) / self.photometric.light_gain(image) ** 2
                    + self.gradient.desired_noise_variance)
        return eI / max(expected, QUANTISATION_VARIANCE_GREY2)

    def _defocus_drift(self) -> str:
        """Why the die is drifting out of focus (:attr:`StopRule.drift_window`), or ""."""
        rule = self.config.stop
        n = rule.drift_window
        if len(self.records) < n or self.records[-n].light_level != self.records[-1].light_level:
            return ""
        window = self.records[-n:]
        steps = np.diff([r.pose[2] for r in window])
        moved, before, after = _z_and_G_trend(window)
        if abs(moved) <= rule.drift_min_um or np.any(steps * np.sign(moved) < 0):
            return ""
        if not (before > 0 and after < (1.0 - rule.drift_G_drop) * before):
            return ""
        return (f"the die is drifting out of focus: over {n} iterations z moved {abs(moved):.0f} µm "
                f"{'up' if moved > 0 else 'down'} and G fell by {100 * (1 - after / before):.0f} %")

    def run(self) -> Iterator[IterationRecord]:
        while not self.done:
            rec = self.step()
            if rec is not None:
                yield rec

    def summary(self) -> dict:
        err = self.pose_error()
        keys = ("x_um", "y_um", "z_um", "rx_deg", "ry_deg", "rz_deg")
        return {
            "converged": self.converged,
            "iterations": self.iteration,
            "stop_reason": self.stop_reason,
            "method": self.config.method,
            "scenario": self.config.scenario,
            "final_error": dict(zip(keys, (float(v) for v in err))),
            "gains": asdict(self.gains),
        }
