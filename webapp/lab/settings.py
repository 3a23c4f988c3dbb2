"""How the lab starts (:class:`LabSettings`); everything in it can be changed later from the GUI."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from core.servo.stop import StopRule
from webapp.lab.commands import Method


@dataclass(frozen=True)
class RandomStartBox:
    """Half-widths (m, rad) of the box a "random start" offset is drawn from."""

    half_widths: tuple[float, ...] = (800e-6, 800e-6, 2000e-6, math.radians(0.5), math.radians(0.5), math.radians(3.0))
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
    trials_kept: int = 20
    """Past trials kept in memory for download (the Records folder lists them)."""
    records_dir: str | None = None
    """Where every trial's records are saved as they run (:class:`core.records.TrialJournal`, one
    CSV and one JSON per trial); None keeps them in memory only (the CSV download still works)."""
