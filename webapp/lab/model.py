"""What the servo thread owns: the core's runner, the trial's configuration and what commands change.

Single-threaded: only the servo thread (:class:`webapp.lab.state.LabState`) touches a
:class:`LabModel`; other threads read the :class:`~webapp.lab.snapshot.LabSnapshot` it makes.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from core.hardware.sample import Die
from core.servo.config import TrialConfig
from core.servo.record import IterationRecord
from core.studies.scenarios import SCENARIOS, scenario_config, z_sweep
from core.trial import ServoRunner
from webapp.lab.lighting import Lighting
from webapp.lab.notices import Noticeboard
from webapp.lab.pace import Pace
from webapp.lab.records import PastTrials, TrialRecorder
from webapp.lab.settings import LabSettings
from webapp.lab.snapshot import LabSnapshot, LabStatics
from webapp.lab.trail import Trail


def starting_config(settings: LabSettings) -> TrialConfig:
    """The first trial's configuration: the scenario's, with the settings' overrides (no light steps:
    the lab schedules those itself)."""
    if settings.scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {settings.scenario!r}; choose one of {', '.join(SCENARIOS)}")
    overrides: dict = {"method": settings.method, "seed": settings.seed, "light_steps": ()}
    if settings.max_iterations is not None:
        overrides["max_iterations"] = settings.max_iterations
    if settings.stop_rule is not None:
        overrides["stop"] = settings.stop_rule
    return scenario_config(settings.scenario, **overrides)


class LabModel:
    """The runner and the lab state around it: the configuration, whether it runs, the trial's
    number, the target's and the light's versions (for the widgets), notices and records."""

    def __init__(self, settings: LabSettings, die: Die | None = None):
        self.config = starting_config(settings)
        self.runner = ServoRunner(self.config, die)
        self.statics = LabStatics.of(self.runner)
        self.lighting = Lighting(self.runner, SCENARIOS[settings.scenario].light_steps)
        self.notices = Noticeboard(settings.notices_kept)
        self.recorder = TrialRecorder(settings.records_dir, self.notices)
        self.past_trials = PastTrials(settings.trials_kept)
        self.pace = Pace(settings.iterations_per_s)
        self.start_box = settings.random_start
        self.rng = np.random.default_rng(settings.seed)
        """Draws the random starts."""
        self.running = False
        self.trial_id = 0
        self.desired_version = 0
        self.desired_origin = "reset"
        self.die_version = 0
        """Bumped when the die changes (the scene redraws its mesh)."""
        self.sweep: tuple[NDArray, NDArray] | None = None
        self.busy: str | None = None
        self._version = 0
        self._record_times: list[float] = []
        self._trail = Trail()
        self.commands_applied = 0
        """How many posted commands the servo thread has applied (:meth:`LabState.post`'s tickets)."""
        self._final: IterationRecord | None = None
        self._start_frame: NDArray[np.uint8] | None = None
        self._shown_error: tuple[NDArray, NDArray, NDArray[np.float32] | None] | None = None
        self.on_desired_image: Callable[[NDArray[np.float32]], None] = lambda image: None
        """Called with a new target's I* as soon as it is grabbed, before its teaching ends
        (:meth:`LabState` shows it at once)."""
        self.show_start_frame()

    def compute_z_sweep(self) -> None:
        """The G-vs-z curve (Fig. 3), then the trial re-armed to re-seed the noise after its renders."""
        self.sweep = z_sweep(self.runner.microscope)
        self.busy = None
        self.runner.reset(self.config)
        self.show_start_frame()

    def reset(self, config: TrialConfig) -> None:
        """Re-arm: new trial with ``config`` (the current state is kept if it is refused)."""
        r = self.runner
        before = r.summary() if r.records else None
        old = (self.trial_id, self.config, list(r.records))
        r.reset(config)  # raises UnreachablePose before changing anything
        self.recorder.close("re-armed before it ended", r.summary if before is None else lambda: before)
        if before is not None:
            self.past_trials.keep(*old, before)
        self._final = None
        self.show_start_frame()
        self.config = config
        self.running = False
        self.trial_id += 1
        self.target_moved("reset")
        self.lighting.bump()
        self.pace.clear()
        self._record_times = []

    def change_die(self, die: Die, config: TrialConfig | None = None) -> None:
        """A new die (or microscope, by ``config``): the trial re-armed (kept among the past
        trials), then a runner on ``die`` with ``config`` (default the same) and the same light
        schedule; the G-vs-z curve is dropped."""
        config = config if config is not None else self.config
        runner = ServoRunner(config, die)  # raises before anything changes
        self.reset(self.config)
        self.runner, self.config = runner, config
        self.statics = LabStatics.of(runner)
        version = self.lighting.version
        self.lighting = Lighting(runner, self.lighting.schedule)
        self.lighting.version = version + 1
        self.sweep = None
        self.die_version += 1
        self.show_start_frame()

    def target_moved(self, origin: str) -> None:
        """Tell the widgets the desired pose changed; ``origin`` says what moved it."""
        self.desired_version += 1
        self.desired_origin = origin

    def iterate(self) -> None:
        """One servo iteration (the light steps due first); a trial that stops says why."""
        r = self.runner
        if r.done:
            self.running = False
            return
        self.lighting.apply_due(r.iteration)
        rec = r.step()
        now = time.monotonic()
        self.pace.ticked(now)
        if rec is not None:
            self._record_times.append(now)
            self.recorder.append(rec, self.config, self.trial_id, self.lighting.schedule)
        if r.done:
            self.running = False
            summary = r.summary()
            self._final = r.final_record()  # the pose after the last move
            if self._final is not None:
                self.recorder.append(self._final, self.config, self.trial_id, self.lighting.schedule, final=True)
            self.recorder.close("converged" if r.converged else "stopped", lambda: summary)
            self.past_trials.keep(self.trial_id, self.config, r.saved_records(), summary)
            self.notices.post(
                "Trial converged" if r.converged else "Trial stopped",
                f"iteration {r.iteration}: {r.stop_reason}",
                "info" if r.converged else "warning",
            )

    def show_start_frame(self) -> None:
        """The frame at the stage's pose before the first iteration grabs one, so that the images
        are current from the first load and after each reset. Rendered noiseless: the trial's
        noise draws stay those of a run without the lab (the CLI's, for the same seed)."""
        r = self.runner
        if r.iteration != 0:
            return
        mic = r.microscope
        scale = mic.noise_scale
        mic.noise_scale = 0.0
        try:
            self._start_frame = mic.render(r.stage.pose())
        finally:
            mic.noise_scale = scale
        self._shown_error = None

    def _shown_images(self) -> tuple[NDArray[np.uint8] | None, NDArray[np.float32] | None]:
        """(live image, I - I*): the last grabbed, or the start frame before the first iteration;
        I - I* is computed once per image and reference."""
        r = self.runner
        live = r.last_image if r.last_image is not None else self._start_frame
        if live is None:
            return None, None
        c = self._shown_error
        if c is None or c[0] is not live or c[1] is not r.desired_image:
            error = r.error_image() if live is r.last_image else r.loop.photometric.compensated(live) - r.desired_image
            c = (live, r.desired_image, None if error is None else np.asarray(error, np.float32))
            self._shown_error = c
        return live, c[2]

    def note(self, what: str, value) -> None:
        """A change made while the trial runs, in its saved records."""
        self.recorder.note(self.runner.iteration, what, value)

    def shut_down(self) -> None:
        self.recorder.close("the lab was shut down", self.runner.summary)

    def next_version(self) -> int:
        self._version += 1
        return self._version

    def snapshot(self) -> LabSnapshot:
        r = self.runner
        self.next_version()
        live, error = self._shown_images()
        return LabSnapshot(
            version=self._version,
            trial_id=self.trial_id,
            iteration=r.iteration,
            running=self.running,
            done=r.done,
            converged=r.converged,
            stop_reason=r.stop_reason,
            config=self.config,
            gains=r.gains,
            light_level=self.lighting.level,
            noise=float(r.microscope.noise_scale),
            iterations_per_s=self.pace.iterations_per_s,
            light_schedule=self.lighting.schedule,
            pose=tuple(float(v) for v in r.stage.pose()),
            desired_pose=tuple(float(v) for v in self.config.desired),
            desired_version=self.desired_version,
            desired_origin=self.desired_origin,
            light_version=self.lighting.version,
            records=tuple(r.records),
            record_times=tuple(self._record_times),
            live_image=live,
            desired_image=r.desired_image,
            error_image=error,
            trajectory_camera=self._trail.update(r.trajectory, self.trial_id),
            loop_rate_hz=self.pace.rate(),
            z_sweep=self.sweep,
            notices=self.notices.all(),
            busy=self.busy,
            refining_since=r.refining_since,
            z_source=r.z_source,
            xy_source=r.xy_source,
            residual_ratio=r.residual_ratio,
            final_record=self._final,
            past_trials=self.past_trials.all(),
            commands_applied=self.commands_applied,
            die_version=self.die_version,
        )
