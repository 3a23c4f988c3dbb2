"""The trials' records: as CSV text for a download, and saved to disk as each trial runs."""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable

from core.records import TrialJournal
from core.servo.config import TrialConfig
from core.servo.record import IterationRecord
from webapp.lab.notices import Noticeboard


def records_csv(records: tuple[IterationRecord, ...] | list[IterationRecord]) -> str:
    """The per-iteration records as CSV text (header = IterationRecord.FIELDS)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(IterationRecord.FIELDS)
    w.writerows(r.row() for r in records)
    return out.getvalue()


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
        self, rec: IterationRecord, config: TrialConfig, trial_id: int, light_steps: tuple[tuple[int, float], ...]
    ) -> None:
        """Save one iteration of trial ``trial_id`` (run with ``config`` and ``light_steps``)."""
        if self.folder is None:
            return
        try:
            if self._journal is None:
                stem = f"trial-{time.strftime('%Y%m%dT%H%M%S')}-{trial_id:03d}-{config.scenario.name}-{config.method}"
                self._journal = TrialJournal(self.folder, stem, config, trial_id=trial_id, light_steps=light_steps)
            self._journal.append(rec)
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
