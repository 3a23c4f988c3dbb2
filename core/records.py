"""Trial records that survive a crash: each iteration reaches the disk as soon as it has run."""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, TextIO

from core.servo.config import TrialConfig
from core.servo.record import IterationRecord


class TrialJournal:
    """One trial on disk: ``<stem>.csv`` (header :attr:`IterationRecord.FIELDS`, one row per
    iteration, handed to the OS after every row) and ``<stem>.json`` (the trial's configuration,
    the changes :meth:`note` records, and once it has ended its status and
    :meth:`core.servo.ServoRunner.summary`).

    A killed or crashed process leaves every finished iteration in the CSV. Rows are not
    fsync'ed (that costs milliseconds per iteration), so a power cut may lose the last few.
    The JSON is replaced atomically, never left half written. An existing trial's files are
    never overwritten: a taken stem gets a numbered suffix.
    """

    def __init__(self, directory: str | os.PathLike, stem: str, config: TrialConfig, **meta: Any):
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        n = 0
        while True:
            name = stem if n == 0 else f"{stem}-{n}"
            try:
                self._file: TextIO = open(folder / f"{name}.csv", "x", newline="")
                break
            except FileExistsError:
                n += 1
        self.csv_path = folder / f"{name}.csv"
        self.meta_path = folder / f"{name}.json"
        self._meta: dict[str, Any] = {"config": asdict(config), "started": _now(), "status": "running", **meta}
        self._write_meta()
        self._rows = csv.writer(self._file)
        self._rows.writerow(IterationRecord.FIELDS)
        self._file.flush()
        self.rows = 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def append(self, record: IterationRecord) -> None:
        self._rows.writerow(record.row())
        self._file.flush()
        self.rows += 1

    def note(self, iteration: int, what: str, value: Any) -> None:
        """Record a change made while the trial runs (a new target, gains, ...) before ``iteration``."""
        self._meta.setdefault("changes", []).append({"before_iteration": iteration, what: value})
        self._write_meta()

    def close(self, status: str, summary: dict | None = None) -> None:
        """End the trial's files with ``status`` (why the journal ends) and its summary."""
        if self.closed:
            return
        self._file.close()
        self._meta.update(status=status, ended=_now(), iterations_saved=self.rows)
        if summary is not None:
            self._meta["summary"] = summary
        self._write_meta()

    def _write_meta(self) -> None:
        tmp = self.meta_path.with_name(self.meta_path.name + ".tmp")
        tmp.write_text(json.dumps(self._meta, indent=1, default=str))
        os.replace(tmp, self.meta_path)


def read_records(path: str | os.PathLike) -> list[IterationRecord]:
    """The records of a CSV that :class:`TrialJournal` or ``hvslab trial --out`` wrote."""
    with open(path, newline="") as f:
        rows = csv.reader(f)
        header = next(rows, None)
        if header is None or tuple(header) != IterationRecord.FIELDS:
            raise ValueError(f"{os.fspath(path)}: not an hvslab records CSV (its header is not IterationRecord.FIELDS)")
        try:
            return [IterationRecord.from_row(r) for r in rows if r]
        except ValueError as exc:
            raise ValueError(f"{os.fspath(path)}: a row is not a record ({exc})") from None


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
