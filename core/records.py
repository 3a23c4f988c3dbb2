"""Trial records on disk: the one writer of per-iteration records (CSV, Parquet, text), the
journal that puts each iteration on disk as soon as it has run, and their readers."""

from __future__ import annotations

import csv
import io
import json
import os
import socket
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, TextIO

from core.servo.config import TrialConfig
from core.servo.record import IterationRecord

TIMING_FIELDS = ("render_ms", "features_ms", "control_ms")
"""Wall-clock columns: they differ between runs of the same seeded trial."""
REPRODUCIBLE_FIELDS = tuple(f for f in IterationRecord.FIELDS if f not in TIMING_FIELDS)
"""Every column but the timings: the same seeded trial writes the same file."""
RECORD_SUFFIXES = (".csv", ".parquet")
MAX_ITERATION = 10**9
MAX_MAGNITUDE = 1e12
"""A saved value beyond this is not from a trial (µm, degrees, grey levels, ms, m/s): refused on reading."""


def _columns(fields: Sequence[str]) -> list[int]:
    unknown = [f for f in fields if f not in IterationRecord.FIELDS]
    if unknown:
        raise ValueError(f"{unknown[0]!r} is not a record field")
    return [IterationRecord.FIELDS.index(f) for f in fields]


def record_rows(records: Iterable[IterationRecord], fields: Sequence[str] = IterationRecord.FIELDS):
    """Each record's values in ``fields`` order (the iteration an int, the rest floats)."""
    keep = _columns(fields)
    for rec in records:
        row = rec.row()
        yield [row[i] for i in keep]


def write_csv(
    file: TextIO,
    records: Iterable[IterationRecord],
    fields: Sequence[str] = IterationRecord.FIELDS,
    lineterminator: str = "\r\n",
) -> Any:
    """Records as CSV into an open text file: a header of ``fields``, then one row per record.
    Returns the CSV writer, for rows appended later (:class:`TrialJournal`)."""
    w = csv.writer(file, lineterminator=lineterminator)
    w.writerow(fields)
    w.writerows(record_rows(records, fields))
    return w


def records_csv(records: Iterable[IterationRecord], fields: Sequence[str] = IterationRecord.FIELDS) -> str:
    """Records as CSV text with ``\\n`` line ends (the web lab's download)."""
    out = io.StringIO()
    write_csv(out, records, fields, lineterminator="\n")
    return out.getvalue()


def write_records(
    path: str | os.PathLike, records: Sequence[IterationRecord], fields: Sequence[str] = IterationRecord.FIELDS
) -> Path:
    """Records to ``path``: CSV for ``.csv``, Parquet for ``.parquet``; missing folders are made."""
    path = Path(path)
    if path.suffix.lower() not in RECORD_SUFFIXES:
        raise ValueError(f"{path.name!r} must end in .csv or .parquet")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        rows = list(record_rows(records, fields))
        cols: list[tuple[Any, ...]] = list(zip(*rows)) if rows else [() for _ in fields]
        pq.write_table(pa.table({k: list(c) for k, c in zip(fields, cols)}), path)
        return path
    with open(path, "w", newline="", encoding="utf-8") as f:
        write_csv(f, records, fields)
    return path


class TrialJournal:
    """One trial on disk: ``<stem>.csv`` (header :attr:`IterationRecord.FIELDS`, one row per
    iteration, handed to the OS after every row, and for a trial that stopped a last ``final``
    row) and ``<stem>.json`` (the trial's configuration,
    the changes :meth:`note` records, the writing process (``pid``, ``host``), and once it has
    ended its status and :meth:`core.servo.ServoRunner.summary`).

    A killed or crashed process leaves every finished iteration in the CSV and ``"status":
    "running"`` without ``ended`` in the JSON: :func:`journal_status` reads that as interrupted.
    Rows are not fsync'ed (that costs milliseconds per iteration), so a power cut may lose the
    last few. The JSON is replaced atomically, never left half written. An existing trial's files
    are never overwritten: a taken stem gets a numbered suffix.
    """

    def __init__(self, directory: str | os.PathLike, stem: str, config: TrialConfig, **meta: Any):
        folder = Path(directory)
        folder.mkdir(parents=True, exist_ok=True)
        n = 0
        while True:
            name = stem if n == 0 else f"{stem}-{n}"
            try:
                self._file: TextIO = open(folder / f"{name}.csv", "x", newline="", encoding="utf-8")
                break
            except FileExistsError:
                n += 1
        self.csv_path = folder / f"{name}.csv"
        self.meta_path = folder / f"{name}.json"
        self._meta: dict[str, Any] = {
            "config": asdict(config),
            "started": _now(),
            "status": "running",
            "pid": os.getpid(),
            "host": socket.gethostname(),
            **meta,
        }
        self._write_meta()
        self._rows = write_csv(self._file, ())
        self._file.flush()
        self.rows = 0

    @property
    def closed(self) -> bool:
        return self._file.closed

    def append(self, record: IterationRecord, final: bool = False) -> None:
        """One iteration's row; ``final``: the trial's last row, the pose after its last move
        (:meth:`core.trial.ServoRunner.final_record`), not counted in ``iterations_saved``."""
        self._rows.writerows(record_rows([record]))
        self._file.flush()
        if final:
            self._meta["final_row"] = True
        else:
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
        _replace_json(self.meta_path, self._meta)


def read_records(path: str | os.PathLike) -> list[IterationRecord]:
    """The records of a CSV that :func:`write_records` or :class:`TrialJournal` wrote.

    Raises ValueError for anything else: another header, a short or non-numeric row, an
    infinite value or one beyond :data:`MAX_MAGNITUDE`, a field too long for a CSV reader.
    """
    where = os.fspath(path)
    with open(path, newline="", encoding="utf-8") as f:
        rows = csv.reader(f)
        try:
            header = next(rows, None)
            body = [r for r in rows if r]
        except csv.Error as exc:
            raise ValueError(f"{where}: not a readable CSV ({exc})") from None
    if header is None or tuple(header) != IterationRecord.FIELDS:
        raise ValueError(f"{where}: not an hvslab records CSV (its header is not IterationRecord.FIELDS)")
    try:
        records = [IterationRecord.from_row(r) for r in body]
    except ValueError as exc:
        raise ValueError(f"{where}: a row is not a record ({str(exc)[:120]})") from None
    for rec in records:
        values = rec.row()
        if rec.iteration > MAX_ITERATION or any(abs(v) > MAX_MAGNITUDE for v in values[1:]):
            raise ValueError(
                f"{where}: iteration {rec.iteration:.6g} holds a value no trial writes "
                f"(an iteration above {MAX_ITERATION:g} or a number beyond ±{MAX_MAGNITUDE:g})"
            )
    return records


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """A journal's JSON, checked: an object whose ``status`` is text and whose ``summary``
    has a boolean ``converged`` and a whole ``iterations`` (ValueError otherwise)."""
    where = os.fspath(path)
    try:
        meta = json.loads(Path(path).read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{where}: not JSON ({str(exc)[:80]})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{where}: not a trial's JSON (a {type(meta).__name__}, not an object)")
    if "status" in meta and not isinstance(meta["status"], str):
        raise ValueError(f"{where}: its status is not text")
    summary = meta.get("summary")
    if summary is not None and not (
        isinstance(summary, dict)
        and isinstance(summary.get("converged"), bool)
        and type(summary.get("iterations")) is int
        and summary["iterations"] >= 0
    ):
        raise ValueError(f"{where}: its summary lacks converged (true/false) and iterations (a whole number)")
    return meta


def journal_status(meta: dict[str, Any], records: Sequence[IterationRecord]) -> str | None:
    """The journal's status; one still ``running`` without an end reads "interrupted at
    iteration N", N the iteration that was running (one past the last saved)."""
    status = meta.get("status")
    if status == "running" and "ended" not in meta:
        return f"interrupted at iteration {records[-1].iteration + 1 if records else 0}"
    return status


def _writer_may_run(meta: dict[str, Any]) -> bool:
    """Whether the process that wrote a journal may still be running it (on another host: yes)."""
    pid, host = meta.get("pid"), meta.get("host")
    if host is None or type(pid) is not int or pid <= 0 or pid == os.getpid():
        return host is not None and host != socket.gethostname()
    if host != socket.gethostname():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # it exists, owned by another user
        return True
    return True


def mark_interrupted(directory: str | os.PathLike) -> list[Path]:
    """Mark the journals in ``directory`` that say running but whose process is gone (killed
    mid-trial) as "interrupted at iteration N"; return the JSON files changed.

    Call it before this process journals a trial: a journal with this process's pid is stale.
    One whose writer still runs is left alone, and so is one from another host; journals from
    before ``pid`` was recorded count as stale. A reused pid keeps a stale journal unmarked.
    """
    changed = []
    for meta_path in sorted(Path(directory).glob("*.json")):
        csv_path = meta_path.with_suffix(".csv")
        try:
            meta = read_meta(meta_path)
            if meta.get("status") != "running" or "ended" in meta or not csv_path.is_file():
                continue
            if _writer_may_run(meta):
                continue
            try:
                records = read_records(csv_path)
            except ValueError:
                records = []
            meta.update(status=journal_status(meta, records), marked=_now(), iterations_saved=len(records))
            _replace_json(meta_path, meta)
        except (OSError, ValueError):
            continue  # not ours to judge: unreadable or not a journal
        changed.append(meta_path)
    return changed


def _replace_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
