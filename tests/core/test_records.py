"""core.records: a trial's records are on disk as soon as each iteration has run."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from core.records import TrialJournal, read_records
from core.servo.config import TrialConfig
from core.servo.record import IterationRecord
from core.trial import ServoRunner

SMALL = dict(width_px=320, height_px=240, start_offset=(20e-6, -10e-6, 100e-6, 0.0, 0.0, 0.01), max_iterations=5)


def _rows(path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_every_iteration_is_on_disk_before_the_journal_is_closed(tmp_path):
    cfg = TrialConfig.build(**SMALL)
    runner = ServoRunner(cfg)
    journal = TrialJournal(tmp_path, "t", cfg, trial_id=3)
    for k, rec in enumerate(runner.run()):
        journal.append(rec)
        rows = _rows(journal.csv_path)  # read while the writer is still open, as after a crash
        assert rows[0] == list(IterationRecord.FIELDS) and len(rows) == k + 2
        np.testing.assert_allclose(np.array(rows[-1], float), rec.row(), rtol=1e-15)
    meta = json.loads(journal.meta_path.read_text())
    assert meta["status"] == "running" and meta["trial_id"] == 3 and "summary" not in meta
    assert meta["config"]["scenario"]["start_offset"] == list(cfg.start_offset)
    assert meta["config"]["law"]["gains"]["lam"] == cfg.gains.lam
    journal.note(5, "noise", 0.5)
    assert json.loads(journal.meta_path.read_text())["changes"] == [{"before_iteration": 5, "noise": 0.5}]
    journal.close("stopped", runner.summary())
    journal.close("again")  # a second close changes nothing
    meta = json.loads(journal.meta_path.read_text())
    assert meta["status"] == "stopped" and meta["iterations_saved"] == len(runner.records) == 5
    assert meta["summary"]["stop_reason"] == runner.stop_reason
    assert not list(tmp_path.glob("*.tmp"))


def test_saved_records_read_back_as_they_were(tmp_path):
    cfg = TrialConfig.build(**SMALL)
    runner = ServoRunner(cfg)
    journal = TrialJournal(tmp_path, "t", cfg)
    for rec in runner.run():
        journal.append(rec)
    back = read_records(journal.csv_path)  # before close: a crashed trial reads back too
    assert [r.row() for r in back] == [r.row() for r in runner.records]
    assert [type(r.iteration) for r in back] == [int] * 5
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not an hvslab records CSV"):
        read_records(bad)
    short = tmp_path / "short.csv"
    short.write_text(",".join(IterationRecord.FIELDS) + "\n1,2,3\n")
    with pytest.raises(ValueError, match="a row is not a record"):
        read_records(short)


def test_an_earlier_trial_is_never_overwritten(tmp_path):
    cfg = TrialConfig.build(**SMALL)
    first = TrialJournal(tmp_path, "t", cfg)
    second = TrialJournal(tmp_path / "new", "t", cfg)  # the folder is made
    third = TrialJournal(tmp_path, "t", cfg)
    assert first.csv_path.name == "t.csv" and third.csv_path.name == "t-1.csv"
    assert third.meta_path.name == "t-1.json" and second.csv_path.parent.name == "new"
    for j in (first, second, third):
        j.close("ended")


def test_an_unwritable_folder_fails_loudly(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        TrialJournal(blocker, "t", TrialConfig.build(**SMALL))
