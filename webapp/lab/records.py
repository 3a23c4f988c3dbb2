"""The trials' records kept for download and saved to disk as each trial runs (the text itself
is written by :mod:`core.records`, the one writer)."""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from core.records import TrialJournal
from core.servo.config import TrialConfig
from core.servo.record import IterationRecord
from webapp.lab.notices import Noticeboard


@dataclass(frozen=True)
class PastTrial:
    """A finished or re-armed trial, kept in memory for download."""

    trial_id: int
    name: str
    """File name of its CSV."""
    records: tuple[IterationRecord, ...]
    summary: dict
    """:meth:`core.trial.ServoRunner.summary` when it ended (the pose error after the last move)."""


def trial_name(trial_id: int, config: TrialConfig) -> str:
    """A trial's CSV name: its number, scenario and method."""
    return f"hvslab-trial{trial_id}-{config.scenario.name}-{config.method}.csv"


class PastTrials:
    """The last ``kept`` trials that ran at least one iteration, newest first (with or without a
    records folder on disk, so ``--no-records`` still lets one download them)."""

    def __init__(self, kept: int = 20):
        self._trials: deque[PastTrial] = deque(maxlen=kept)

    def keep(self, trial_id: int, config: TrialConfig, records: list[IterationRecord], summary: dict) -> None:
        if records and all(t.trial_id != trial_id for t in self._trials):
            self._trials.appendleft(PastTrial(trial_id, trial_name(trial_id, config), tuple(records), summary))

    def all(self) -> tuple[PastTrial, ...]:
        return tuple(self._trials)


class TrialRecorder:
    """Saves the running trial to ``folder`` as it runs (one :class:`core.records.TrialJournal`
    per trial), or nothing when ``folder`` is None.

    A trial's journal opens with its first iteration, notes the changes made while it runs and
    closes with its summary. A full or read-only disk must not stop the servo: after a failed
    write the session keeps its records in memory only, and says so once.
    """

    def __init__(self, folder: str | None, notices: Noticeboard):
        self.folder = folder
        self._notices = notices
        self._journal: TrialJournal | None = None

    def append(
        self,
        rec: IterationRecord,
        config: TrialConfig,
        trial_id: int,
        light_steps: tuple[tuple[int, float], ...],
        final: bool = False,
    ) -> None:
        """Save one iteration of trial ``trial_id`` (run with ``config`` and ``light_steps``), or
        with ``final`` its last row (:meth:`core.records.TrialJournal.append`)."""
        if self.folder is None:
            return
        try:
            if self._journal is None:
                stem = f"trial-{time.strftime('%Y%m%dT%H%M%S')}-{trial_id:03d}-{config.scenario.name}-{config.method}"
                self._journal = TrialJournal(self.folder, stem, config, trial_id=trial_id, light_steps=light_steps)
            self._journal.append(rec, final)
        except OSError as exc:
            self._stop(exc)

    def note(self, iteration: int, what: str, value) -> None:
        """A change to the running trial, in its JSON (light levels are in every CSV row)."""
        if self._journal is None:
            return  # no iteration saved yet: the journal will open with the changed config
        try:
            self._journal.note(iteration, what, value)
        except OSError as exc:
            self._stop(exc)

    def close(self, status: str, summary: Callable[[], dict]) -> None:
        """Close this trial's files (if any) with ``status`` and ``summary()``."""
        j, self._journal = self._journal, None
        if j is None:
            return
        try:
            j.close(status, summary())
        except OSError as exc:
            self._notices.post("Records not finished", f"{j.meta_path}: {exc}", "error")

    def _stop(self, exc: OSError) -> None:
        self._journal = None
        self.folder = None
        self._notices.post(
            "Records not saved",
            f"{exc}; from now on this session keeps them in memory only (Download CSV still works)",
            "error",
        )
