"""The light the lab sets on the microscope: its level and the scheduled light steps."""

from __future__ import annotations

from core.trial import ServoRunner


class Lighting:
    """The microscope's light level and the light steps scheduled for the trial.

    ``version`` is bumped when the lab itself changed the level (a step, a reset), so the
    widgets know to show it; a slider's own change does not bump it.
    """

    def __init__(self, runner: ServoRunner, schedule: tuple[tuple[int, float], ...]):
        self._runner = runner
        self.schedule = tuple(schedule)
        """(iteration, level) pairs: from that iteration on, the light is at that level."""
        self.version = 0

    @property
    def level(self) -> float:
        return float(self._runner.microscope.light_level)

    def set(self, level: float, by_lab: bool) -> None:
        if level != self._runner.microscope.light_level:
            self._runner.set_light(level)
            if by_lab:
                self.version += 1

    def apply_due(self, iteration: int) -> None:
        """The scheduled steps that start at ``iteration``."""
        for it, level in self.schedule:
            if it == iteration:
                self.set(level, by_lab=True)

    def add_step(self, iteration: int, level: float) -> None:
        self.schedule = tuple(sorted({*self.schedule, (iteration, level)}))

    def bump(self) -> None:
        """Tell the widgets to show the level again (the trial was re-armed)."""
        self.version += 1
