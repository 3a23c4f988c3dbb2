"""The lab: one servo trial owned by one background thread, driven by commands, read as snapshots.

Every browser shares this one lab. GUI callbacks never touch the :class:`core.servo.ServoRunner`:
they :meth:`LabState.post` a command; the servo thread applies queued commands between
iterations, steps the runner at the chosen rate and publishes an immutable
:class:`LabSnapshot` (at most ``publish_hz`` times a second, and after every command).

Units: commands and snapshots carry SI poses (m, rad) like the core. No viser here, and nothing
scientific either: the servo, the stage, the microscope and the scenarios are the core's.
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable, Literal, Union

import numpy as np
from numpy.typing import NDArray

from core.hardware.sample import Die
from core.hardware.stage import AXES, UnreachablePose
from core.records import TrialJournal, records_csv  # noqa: F401 - the download, re-exported
from core.servo.control import Gains
from core.servo.loop import IterationRecord, ServoRunner, StopRule, TrialConfig
from core.studies.scenarios import SCENARIOS, scenario_config, z_sweep

Method = Literal["hybrid", "intensity"]
METHODS: tuple[str, ...] = ("hybrid", "intensity")
LIGHT_RANGE = (0.2, 2.0)
"""Light levels the lab accepts (the issue's slider range)."""
NOISE_RANGE = (0.0, 3.0)
SPEED_RANGE = (1.0, 200.0)
"""Iterations per second of the speed cap (None = as fast as possible)."""


# -- commands ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Start:
    """Run the trial (a stopped trial is reset first)."""


@dataclass(frozen=True)
class Pause:
    pass


@dataclass(frozen=True)
class StepOnce:
    """Pause, then run exactly one iteration."""


@dataclass(frozen=True)
class Reset:
    """New trial from the configured start; paused at iteration 0."""


@dataclass(frozen=True)
class SetMethod:
    method: str


@dataclass(frozen=True)
class SetGains:
    """Change some gains live; None keeps a gain."""

    lam: float | None = None
    lam_z: float | None = None
    mu: float | None = None


@dataclass(frozen=True)
class SetDesiredAxis:
    """One axis of the desired stage pose (m or rad)."""

    axis: int
    value: float


@dataclass(frozen=True)
class SetDesiredPose:
    """The whole desired stage pose (m, rad), e.g. from the gizmo."""

    pose: tuple[float, ...]
    origin: str = "gizmo"


@dataclass(frozen=True)
class ChoosePreset:
    name: str


@dataclass(frozen=True)
class RandomStart:
    pass


@dataclass(frozen=True)
class SetLight:
    level: float


@dataclass(frozen=True)
class LightStepNow:
    level: float


@dataclass(frozen=True)
class ScheduleLightStep:
    iteration: int
    level: float


@dataclass(frozen=True)
class ClearLightSteps:
    pass


@dataclass(frozen=True)
class SetLightCompensation:
    """Light compensation on (beyond the paper) or the paper's raw e_I and e_G (eqs. 6, 18); re-arms the trial."""

    enabled: bool


@dataclass(frozen=True)
class SetNoise:
    scale: float


@dataclass(frozen=True)
class SetSpeed:
    iterations_per_s: float | None
    """None: as fast as possible."""


Command = Union[Start, Pause, StepOnce, Reset, SetMethod, SetGains, SetDesiredAxis, SetDesiredPose,
                ChoosePreset, RandomStart, SetLight, LightStepNow, ScheduleLightStep, ClearLightSteps,
                SetLightCompensation, SetNoise, SetSpeed]


class _Stop:
    pass


# -- configuration and published state ---------------------------------------------------------
@dataclass(frozen=True)
class RandomStartBox:
    """Half-widths (m, rad) of the box a "random start" offset is drawn from."""

    half_widths: tuple[float, ...] = (800e-6, 800e-6, 2000e-6, math.radians(0.5), math.radians(0.5),
                                      math.radians(3.0))
    attempts: int = 100


@dataclass(frozen=True)
class LabSettings:
    """How the lab starts; everything here can be changed later from the GUI."""

    scenario: str = "paper-6dof"
    method: Method = "hybrid"
    iterations_per_s: float | None = 25.0
    """Speed cap; None = as fast as possible. 25/s is real time for the core's dt = 40 ms."""
    publish_hz: float = 60.0
    """Most snapshots per second while servoing (above the presenter's 30 Hz so it always has a new one)."""
    compute_z_sweep: bool = True
    """Compute the G-vs-z curve (Fig. 3) when the lab starts (~0.5 s)."""
    max_iterations: int | None = None
    """Override of the trial's iteration budget (None: the core's default)."""
    stop_rule: StopRule | None = None
    """Override of the core's convergence/divergence tests (None: the core's default), e.g. a rule
    that never fires to keep servoing on the target."""
    random_start: RandomStartBox = field(default_factory=RandomStartBox)
    seed: int = 0
    notices_kept: int = 50
    records_dir: str | None = None
    """Where every trial's records are saved as they run (:class:`core.records.TrialJournal`, one
    CSV and one JSON per trial); None keeps them in memory only (the CSV download still works)."""


@dataclass(frozen=True)
class Notice:
    """Something every browser should be told (shown as a notification)."""

    seq: int
    title: str
    body: str
    level: Literal["info", "warning", "error"] = "info"


@dataclass(frozen=True)
class LabStatics:
    """What never changes while the lab runs: the stage model and the microscope's geometry."""

    geometry: object
    """core.hardware.stage.HexapodGeometry (frozen, read-only arrays)."""
    limits: object
    """core.hardware.stage.StageLimits."""
    T_Fc: NDArray[np.float64]
    """Camera pose in the stage base frame F."""
    T_PD: NDArray[np.float64]
    """Die top-face frame in the platform frame."""
    die: Die
    image_size: tuple[int, int]
    """(width, height) in pixels."""
    pixel_m: float
    projection_distance_m: float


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


def pose_in_reach(requested: NDArray, anchor: NDArray, acceptable: Callable[[NDArray], tuple[bool, str]],
                  limits, steps: int = 40) -> tuple[NDArray, str]:
    """The requested pose, or the closest acceptable pose towards it from ``anchor``.

    First clipped to the travel box, then (if a leg or the view objects) bisected along the
    segment from the acceptable ``anchor``. Returns (pose, reason it was clamped or "").
    """
    requested = np.asarray(requested, float)
    anchor = np.asarray(anchor, float)
    reason = limits.violation(requested)
    boxed = limits.clamp(requested)
    ok, why = acceptable(boxed)
    if ok:
        return boxed, reason
    lo, hi = 0.0, 1.0
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if acceptable(anchor + mid * (boxed - anchor))[0]:
            lo = mid
        else:
            hi = mid
    return anchor + lo * (boxed - anchor), why


class _Trail:
    """The runner's trajectory (a list of 3-vectors) as an (N, 3) array, grown incrementally.

    Rows are written once, so the views handed to snapshots never change; a new trial or a
    larger buffer gets a new array (old views stay valid).
    """

    def __init__(self) -> None:
        self._buf = np.zeros((256, 3))
        self._n = 0
        self._trial: int | None = None

    def update(self, points: list, trial_id: int) -> NDArray[np.float64]:
        n = len(points)
        if trial_id != self._trial or n < self._n:
            self._buf, self._n, self._trial = np.zeros((max(256, 2 * n), 3)), 0, trial_id
        if n > len(self._buf):
            grown = np.zeros((2 * n, 3))
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        if n > self._n:
            self._buf[self._n:n] = np.asarray(points[self._n:n], float).reshape(-1, 3)
            self._n = n
        view = self._buf[:n]
        view.flags.writeable = False
        return view


def _finite(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


class LabState:
    """The shared lab: a command queue consumed by one servo thread that owns the runner."""

    def __init__(self, settings: LabSettings = LabSettings(), die: Die | None = None):
        if settings.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {settings.scenario!r}; choose one of {', '.join(SCENARIOS)}")
        self.settings = settings
        overrides: dict = {"method": settings.method, "seed": settings.seed, "light_steps": ()}
        if settings.max_iterations is not None:
            overrides["max_iterations"] = settings.max_iterations
        if settings.stop_rule is not None:
            overrides["stop"] = settings.stop_rule
        self._config: TrialConfig = scenario_config(settings.scenario, **overrides)
        self._schedule: tuple[tuple[int, float], ...] = tuple(SCENARIOS[settings.scenario].light_steps)
        self._runner = ServoRunner(self._config, die)
        m, stage = self._runner.microscope, self._runner.stage
        o = m.config.optics
        self.statics = LabStatics(stage.geometry, stage.limits, m.T_Fc.copy(), m.T_PD.copy(), m.die,
                                  (o.width_px, o.height_px), o.pixel_m, o.projection_distance_m)
        self._speed = settings.iterations_per_s
        self._running = False
        self._trial_id = 0
        self._desired_version = 0
        self._desired_origin = "reset"
        self._light_version = 0
        self._version = 0
        self._sweep: tuple[NDArray, NDArray] | None = None
        self._busy: str | None = None
        self._notices: deque[Notice] = deque(maxlen=settings.notices_kept)
        self._notice_seq = 0
        self._step_times: deque[float] = deque(maxlen=30)
        self._record_times: list[float] = []
        self._trail = _Trail()
        self._journal: TrialJournal | None = None
        self._next_due = 0.0
        self._last_publish = -math.inf
        self._rng = np.random.default_rng(settings.seed)
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._cond = threading.Condition()
        self._snapshot = self._make_snapshot()
        self._thread = threading.Thread(target=self._run, name="hvslab-servo", daemon=True)
        self._started = False

    # -- public, any thread -------------------------------------------------------------------
    def start(self) -> LabState:
        if not self._started:
            self._started = True
            self._thread.start()
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop the servo thread and wait for it."""
        if self._started and self._thread.is_alive():
            self._commands.put(_Stop())
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def __enter__(self) -> LabState:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def post(self, command: Command) -> None:
        """Queue a command for the servo thread (never blocks)."""
        self._commands.put(command)

    def snapshot(self) -> LabSnapshot:
        with self._cond:
            return self._snapshot

    def wait_for(self, predicate: Callable[[LabSnapshot], bool], timeout: float = 10.0) -> LabSnapshot:
        """Block until a published snapshot satisfies ``predicate``; TimeoutError otherwise."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not predicate(self._snapshot):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"lab state did not reach the expected condition in {timeout:g} s "
                                       f"(iteration {self._snapshot.iteration}, stop: {self._snapshot.stop_reason})")
                self._cond.wait(left)
            return self._snapshot

    def sync(self, timeout: float = 10.0) -> LabSnapshot:
        """Wait until every command posted before this call has been applied."""
        marker = threading.Event()
        self._commands.put(marker)
        if not marker.wait(timeout):
            raise TimeoutError("the servo thread did not answer")
        return self.snapshot()

    # -- the servo thread ---------------------------------------------------------------------
    def _run(self) -> None:
        try:
            if self.settings.compute_z_sweep:
                self._busy = "computing the G-vs-z curve"
                self._publish(force=True)
                self._sweep = z_sweep(self._runner.microscope)
                self._busy = None
                self._runner.reset(self._config)  # re-seed the noise after the sweep's renders
            self._publish(force=True)
        except Exception as exc:  # the lab keeps running without the curve
            self._busy = None
            self._report_crash("z sweep", exc)
        while True:
            commands = self._next_commands()
            if any(isinstance(c, _Stop) for c in commands):
                self._end_journal("the lab was shut down")
                return
            try:
                self._cycle(commands)
            except Exception as exc:  # never let the servo thread die
                self._running = False
                self._report_crash("servo loop", exc)
                time.sleep(0.05)
            finally:
                for cmd in commands:
                    if isinstance(cmd, threading.Event):
                        cmd.set()

    def _cycle(self, commands: list) -> None:
        """Apply the queued commands, run at most one iteration, publish."""
        changed = False
        for cmd in commands:
            changed = True  # a sync marker also asks for a fresh snapshot
            if isinstance(cmd, threading.Event):
                continue
            try:
                self._apply(cmd)
            except (UnreachablePose, ValueError) as exc:
                self._notice("Refused", str(exc), "warning")
            except Exception as exc:
                self._report_crash(type(cmd).__name__, exc)
        stepped = False
        if self._running and time.monotonic() >= self._next_due:
            try:
                self._iterate()
            except Exception as exc:
                self._running = False
                self._report_crash("servo iteration", exc)
            stepped = True
        if changed or stepped:
            self._publish(force=changed or not self._running)

    def _next_commands(self) -> list:
        if self._running:
            timeout = max(0.0, self._next_due - time.monotonic())
        else:
            timeout = None
        out = []
        try:
            out.append(self._commands.get(timeout=timeout) if timeout != 0.0 else self._commands.get_nowait())
        except queue.Empty:
            return out
        while True:
            try:
                out.append(self._commands.get_nowait())
            except queue.Empty:
                return out

    def _report_crash(self, what: str, exc: Exception) -> None:
        traceback.print_exception(exc, file=sys.stderr)
        self._notice("Internal error", f"{what}: {type(exc).__name__}: {exc}", "error")

    def _notice(self, title: str, body: str, level: Literal["info", "warning", "error"] = "info") -> None:
        self._notice_seq += 1
        self._notices.append(Notice(self._notice_seq, title, body, level))

    # -- iterations ---------------------------------------------------------------------------
    def _iterate(self) -> None:
        r = self._runner
        if r.done:
            self._running = False
            return
        for it, level in self._schedule:
            if it == r.iteration:
                self._set_light(level, by_lab=True)
        rec = r.step()
        now = time.monotonic()
        self._step_times.append(now)
        if rec is not None:
            self._record_times.append(now)
            self._journal_append(rec)
        period = 0.0 if self._speed is None else 1.0 / self._speed
        self._next_due = max(self._next_due + period, now) if period else now
        if r.done:
            self._running = False
            self._end_journal("converged" if r.converged else "stopped")
            kind = "info" if r.converged else "warning"
            self._notice("Trial converged" if r.converged else "Trial stopped",
                         f"iteration {r.iteration}: {r.stop_reason}", kind)

    def _loop_rate(self) -> float:
        """Iterations per second over the last (up to 30) iterations of this trial."""
        t = self._step_times
        if len(t) < 2:
            return 0.0
        return (len(t) - 1) / max(t[-1] - t[0], 1e-9)

    # -- commands -----------------------------------------------------------------------------
    def _apply(self, cmd: Command) -> None:
        r = self._runner
        if isinstance(cmd, Start):
            if r.done:
                self._reset(self._config)
            self._running = True
            self._next_due = time.monotonic()
        elif isinstance(cmd, Pause):
            self._running = False
        elif isinstance(cmd, StepOnce):
            self._running = False
            if r.done:
                self._notice("Trial has stopped", f"{r.stop_reason}. Press Reset or Start for a new trial.")
            else:
                self._iterate()
        elif isinstance(cmd, Reset):
            self._reset(self._config)
        elif isinstance(cmd, SetMethod):
            if cmd.method not in METHODS:
                raise ValueError(f"method must be one of {', '.join(METHODS)}, not {cmd.method!r}")
            if cmd.method != self._config.method:
                self._reset(replace(self._config, method=cmd.method))
        elif isinstance(cmd, SetGains):
            changes = {k: float(v) for k, v in (("lam", cmd.lam), ("lam_z", cmd.lam_z), ("mu", cmd.mu))
                       if v is not None}
            gains = replace(r.gains, **changes)  # Gains validates
            if gains != r.gains:
                r.set_gains(gains)
                self._config = replace(self._config, gains=gains)
                self._journal_note("gains", {"lam": gains.lam, "lam_z": gains.lam_z, "mu": gains.mu})
        elif isinstance(cmd, SetDesiredAxis):
            if not (0 <= cmd.axis < 6):
                raise ValueError(f"axis must be 0-5, not {cmd.axis}")
            pose = np.array(self._config.desired, float)
            pose[cmd.axis] = cmd.value
            self._set_desired(pose, "slider")
        elif isinstance(cmd, SetDesiredPose):
            self._set_desired(np.asarray(cmd.pose, float), cmd.origin)
        elif isinstance(cmd, ChoosePreset):
            if cmd.name not in SCENARIOS:
                raise ValueError(f"unknown preset {cmd.name!r}; choose one of {', '.join(SCENARIOS)}")
            s = SCENARIOS[cmd.name]
            config = replace(self._config, start_offset=s.start_offset, scenario=s.name)
            self._reset(config)
            self._schedule = tuple(s.light_steps)
        elif isinstance(cmd, RandomStart):
            self._random_start()
        elif isinstance(cmd, SetLight):
            level = self._light_value(cmd.level)
            self._set_light(level, by_lab=False)
            self._config = replace(self._config, light_level=level)
        elif isinstance(cmd, LightStepNow):
            self._set_light(self._light_value(cmd.level), by_lab=True)
            self._notice("Light step", f"light level {r.microscope.light_level:.2f} from iteration {r.iteration}")
        elif isinstance(cmd, ScheduleLightStep):
            level = self._light_value(cmd.level)
            it = int(cmd.iteration)
            if it < 0:
                raise ValueError("a light step needs an iteration >= 0")
            self._schedule = tuple(sorted({*self._schedule, (it, level)}))
            if it < r.iteration:
                self._notice("Light step scheduled", f"iteration {it} has passed in this trial; "
                             "the step applies from the next Reset")
        elif isinstance(cmd, ClearLightSteps):
            self._schedule = ()
        elif isinstance(cmd, SetLightCompensation):
            if not isinstance(cmd.enabled, bool):
                raise ValueError(f"light compensation must be on or off (True or False), not {cmd.enabled!r}")
            if cmd.enabled != self._config.light_compensation:
                self._reset(replace(self._config, light_compensation=cmd.enabled))
        elif isinstance(cmd, SetNoise):
            lo, hi = NOISE_RANGE
            if not (_finite(cmd.scale) and lo <= cmd.scale <= hi):
                raise ValueError(f"noise must be a number in [{lo:g}, {hi:g}], not {cmd.scale!r}")
            r.microscope.noise_scale = float(cmd.scale)
            self._config = replace(self._config, noise=float(cmd.scale))
            self._journal_note("noise", float(cmd.scale))
        elif isinstance(cmd, SetSpeed):
            v = cmd.iterations_per_s
            if v is not None:
                lo, hi = SPEED_RANGE
                if not (_finite(v) and lo <= v <= hi):
                    raise ValueError(f"speed must be in [{lo:g}, {hi:g}] iterations/s, not {v!r}")
                v = float(v)
            self._speed = v
            self._next_due = time.monotonic()
        else:
            raise ValueError(f"unknown command {cmd!r}")

    @staticmethod
    def _light_value(level: float) -> float:
        lo, hi = LIGHT_RANGE
        if not (_finite(level) and lo <= level <= hi):
            raise ValueError(f"light level must be a number in [{lo:g}, {hi:g}], not {level!r}")
        return float(level)

    def _set_light(self, level: float, by_lab: bool) -> None:
        m = self._runner.microscope
        if level != m.light_level:
            self._runner.set_light(level)
            if by_lab:
                self._light_version += 1

    def _reset(self, config: TrialConfig) -> None:
        """Re-arm: new trial with ``config`` (the current state is kept if it is refused)."""
        summary = self._runner.summary() if self._runner.records else None
        self._runner.reset(config)  # raises UnreachablePose before changing anything
        self._end_journal("re-armed before it ended", summary)
        self._config = config
        self._running = False
        self._trial_id += 1
        self._desired_version += 1
        self._desired_origin = "reset"
        self._light_version += 1
        self._step_times.clear()
        self._record_times = []

    # -- records on disk ------------------------------------------------------------------------
    def _journal_append(self, rec: IterationRecord) -> None:
        folder = self.settings.records_dir
        if folder is None:
            return
        try:
            if self._journal is None:
                c = self._config
                stem = f"trial-{time.strftime('%Y%m%dT%H%M%S')}-{self._trial_id:03d}-{c.scenario}-{c.method}"
                self._journal = TrialJournal(folder, stem, c, trial_id=self._trial_id, light_steps=self._schedule)
            self._journal.append(rec)
        except OSError as exc:  # a full or read-only disk must not stop the servo
            self._stop_records(exc)

    def _journal_note(self, what: str, value) -> None:
        """A change to the running trial, in its JSON (light levels are in every CSV row)."""
        if self._journal is None:
            return  # no iteration saved yet: the journal will open with the changed config
        try:
            self._journal.note(self._runner.iteration, what, value)
        except OSError as exc:
            self._stop_records(exc)

    def _stop_records(self, exc: OSError) -> None:
        """After a failed write, keep this session's records in memory only, saying so once."""
        self._journal = None
        self.settings = replace(self.settings, records_dir=None)
        self._notice("Records not saved", f"{exc}; from now on this session keeps them in memory only "
                     "(Download CSV still works)", "error")

    def _end_journal(self, status: str, summary: dict | None = None) -> None:
        """Close this trial's files, with the runner's summary unless one is given."""
        j, self._journal = self._journal, None
        if j is None:
            return
        try:
            j.close(status, summary if summary is not None else self._runner.summary())
        except OSError as exc:
            self._notice("Records not finished", f"{j.meta_path}: {exc}", "error")

    def _acceptable(self, q: NDArray, role: str = "desired") -> tuple[bool, str]:
        why = self._runner.pose_problem(q, role)
        return not why, why

    def _set_desired(self, requested: NDArray, origin: str) -> None:
        if requested.shape != (6,) or not np.all(np.isfinite(requested)):
            raise ValueError("a desired pose needs 6 finite numbers")
        r = self._runner
        current = np.asarray(self._config.desired, float)
        pose, why = pose_in_reach(requested, current, self._acceptable, r.stage.limits)
        if why:
            self._notice("Target clamped", f"moved to the nearest pose the stage can servo to ({why})", "warning")
            origin = "clamp"
        if np.allclose(pose, current, rtol=0.0, atol=1e-12):
            if origin == "clamp":  # the widgets asked for more: show them where the target is
                self._desired_version += 1
                self._desired_origin = origin
            return
        config = replace(self._config, desired=tuple(float(v) for v in pose))
        if r.done:  # a new trial from where the stage is now
            here = r.stage.pose()
            self._reset(replace(config, start_offset=tuple(float(v) for v in here - pose)))
            self._config = config
            self._notice("New target", "a new trial from the current pose is ready: press Start")
        elif r.iteration == 0:
            try:
                self._reset(config)
            except UnreachablePose:
                r.set_desired(pose)
                self._config = config
        else:
            r.set_desired(pose)
            self._config = config
            self._journal_note("desired_pose_m_rad", list(config.desired))
        self._desired_version += 1
        self._desired_origin = origin

    def _random_start(self) -> None:
        half = np.asarray(self.settings.random_start.half_widths, float)
        desired = np.asarray(self._config.desired, float)
        for _ in range(self.settings.random_start.attempts):
            offset = self._rng.uniform(-half, half)
            if self._acceptable(desired + offset, "start")[0]:
                self._reset(replace(self._config, start_offset=tuple(float(v) for v in offset), scenario="random"))
                return
        raise ValueError("no random start within reach of this target; move the target towards home")

    # -- publishing ---------------------------------------------------------------------------
    def _publish(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_publish < 1.0 / self.settings.publish_hz:
            return
        self._last_publish = now
        snap = self._make_snapshot()
        with self._cond:
            self._snapshot = snap
            self._cond.notify_all()

    def _make_snapshot(self) -> LabSnapshot:
        r = self._runner
        self._version += 1
        traj = self._trail.update(r.trajectory, self._trial_id)
        return LabSnapshot(
            version=self._version, trial_id=self._trial_id, iteration=r.iteration, running=self._running,
            done=r.done, converged=r.converged, stop_reason=r.stop_reason, config=self._config,
            gains=r.gains, light_level=float(r.microscope.light_level), noise=float(r.microscope.noise_scale),
            iterations_per_s=self._speed, light_schedule=self._schedule,
            pose=tuple(float(v) for v in r.stage.pose()),
            desired_pose=tuple(float(v) for v in self._config.desired),
            desired_version=self._desired_version, desired_origin=self._desired_origin,
            light_version=self._light_version, records=tuple(r.records),
            record_times=tuple(self._record_times), live_image=r.last_image,
            desired_image=r.desired_image, error_image=r.error_image(), trajectory_camera=traj,
            loop_rate_hz=self._loop_rate(), z_sweep=self._sweep, notices=tuple(self._notices),
            busy=self._busy, refining_since=r.refining_since, z_source=r.z_source, xy_source=r.xy_source,
            residual_ratio=r.residual_ratio,
        )


def axis_label(axis: int) -> str:
    """'x (µm)' ... 'rz (°)': the GUI's name of a pose axis."""
    return f"{AXES[axis]} ({'µm' if axis < 3 else '°'})"
