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


# -- one writer (issue 16 item 7) and interrupted journals (issue 18 item 7) ----------------

_ROWS = [[0, -0.1, 0.2, 0.0, 1e-05, -0.0, 0.0, 298.148, -600.0000000000001, -1800.0, 0.1, -0.002, -2.0,
          515.6489164706471, 145.5, 0.149, 58.7, 1.0, 1.0, 3.3, 1.8, 4.1, 0.0003, 0.0006, 0.0018, 0.0017, 0.0, 0.03],
         [1, 2.4e-06, -1.2e-05, 0.00036, 0.0, -0.0, -0.0059, 500.191, -998.966, -2029.27, 0.09997, -0.00172, -1.97,
          4565.4, 145.6, 0.1146, 69.79, -1.0, 1.5, 1.9, 1.4, 0.5, 0.0005, 0.00099, 0.002, 0.0017, 0.0, 0.034]]
_LINES = ["iteration,vx,vy,vz,wx,wy,wz,x_um,y_um,z_um,rx_deg,ry_deg,rz_deg,eI_per_pixel,eG_per_pixel,G_per_pixel,"
          "sigma_px,focus_side,light_level,render_ms,features_ms,control_ms,q_x,q_y,q_z,q_rx,q_ry,q_rz",
          "0,-0.1,0.2,0.0,1e-05,-0.0,0.0,298.148,-600.0000000000001,-1800.0,0.1,-0.002,-2.0,515.6489164706471,145.5,"
          "0.149,58.7,1.0,1.0,3.3,1.8,4.1,0.0003,0.0006,0.0018,0.0017,0.0,0.03",
          "1,2.4e-06,-1.2e-05,0.00036,0.0,-0.0,-0.0059,500.191,-998.966,-2029.27,0.09997,-0.00172,-1.97,4565.4,145.6,"
          "0.1146,69.79,-1.0,1.5,1.9,1.4,0.5,0.0005,0.00099,0.002,0.0017,0.0,0.034"]
"""The bytes the four writers wrote before there was one (a5170b0), for _ROWS."""
_STAGE = [[300.0, 600.0, 1800.0, 0.1, 0.0, 2.0], [500.25, 1000.5, 2029.0, 0.1, 0.0, 1.97]]
"""The stage sensors' error columns added since (issue 17 item 4), one list per row."""
_ROWS = [r + e for r, e in zip(_ROWS, _STAGE)]
_LINES = [_LINES[0] + ",stage_x_um,stage_y_um,stage_z_um,stage_rx_deg,stage_ry_deg,stage_rz_deg"] + [
    line + "," + ",".join(repr(v) for v in e) for line, e in zip(_LINES[1:], _STAGE)
]


def _records():
    import numpy as np

    def np64(values):
        return tuple(np.float64(v) for v in values)

    recs = [IterationRecord.from_row(r) for r in _ROWS]
    # the runner's records hold numpy floats in the vectors: the text must not show it
    return [
        IterationRecord(
            r.iteration, np64(r.v), np64(r.error_um_deg), *r.row()[13:22], np64(r.pose), np64(r.stage_error_um_deg)
        )
        for r in recs
    ]


def _without_timing(line: str) -> str:
    cells = line.split(",")
    return ",".join(c for i, c in enumerate(cells) if IterationRecord.FIELDS[i] not in ("render_ms", "features_ms",
                                                                                      "control_ms"))


def test_the_one_writer_writes_what_the_four_wrote(tmp_path):
    from core.studies.reproduce import TrialResult, _write_records_csv
    from hvslab.cli import write_records as cli_write
    from webapp.panels.downloads import records_csv as web_csv

    recs = _records()
    crlf = "".join(line + "\r\n" for line in _LINES).encode()

    class Runner:
        def saved_records(self):
            return recs

    cli_write(tmp_path / "cli.csv", Runner())
    assert (tmp_path / "cli.csv").read_bytes() == crlf
    journal = TrialJournal(tmp_path, "journal", TrialConfig.build(**SMALL))
    for rec in recs:
        journal.append(rec)
    journal.close("ended")
    assert journal.csv_path.read_bytes() == crlf
    assert web_csv(recs) == "".join(line + "\n" for line in _LINES)
    _write_records_csv(tmp_path / "reproduce.csv", TrialResult("k", "w", TrialConfig(), {}, recs, None, None, None))
    assert (tmp_path / "reproduce.csv").read_bytes() == "".join(_without_timing(x) + "\r\n" for x in _LINES).encode()
    assert [r.row() for r in read_records(tmp_path / "cli.csv")] == [r.row() for r in recs]


def test_parquet_records_hold_the_same_values(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    from core.records import write_records

    write_records(tmp_path / "deeper" / "r.parquet", _records())  # the folder is made
    table = pq.read_table(tmp_path / "deeper" / "r.parquet")
    assert tuple(table.column_names) == IterationRecord.FIELDS
    assert [list(r.values()) for r in table.to_pylist()] == _ROWS


def test_a_journal_that_never_ended_reads_as_interrupted(tmp_path):
    from core.records import journal_status

    recs = _records()
    assert journal_status({"status": "running"}, recs) == "interrupted at iteration 2"
    assert journal_status({"status": "running"}, []) == "interrupted at iteration 0"
    assert journal_status({"status": "stopped", "ended": "x"}, recs) == "stopped"
    assert journal_status({}, recs) is None


def _journal(folder, stem, **meta):
    j = TrialJournal(folder, stem, TrialConfig.build(**SMALL))
    for rec in _records():
        j.append(rec)
    if meta:
        data = json.loads(j.meta_path.read_text())
        data.update(meta)
        j.meta_path.write_text(json.dumps(data))
    return j


def test_stale_journals_are_marked_and_live_ones_left_alone(tmp_path):
    import os
    import socket
    import subprocess
    import sys

    from core.records import mark_interrupted, read_meta

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    killed = _journal(tmp_path, "killed", pid=int(dead.stdout))      # its process is gone
    old = _journal(tmp_path, "old", pid=None, host=None)             # written before pid was recorded
    live = _journal(tmp_path, "live", pid=os.getppid())              # its process still runs
    remote = _journal(tmp_path, "remote", pid=1, host=socket.gethostname() + "-other")
    ended = _journal(tmp_path, "ended")
    ended.close("stopped")
    (tmp_path / "notes.json").write_text("[1]")                       # not a journal: ignored
    changed = mark_interrupted(tmp_path)
    assert changed == [killed.meta_path, old.meta_path]
    for j in (killed, old):
        meta = read_meta(j.meta_path)
        assert meta["status"] == "interrupted at iteration 2" and meta["iterations_saved"] == 2
    assert read_meta(live.meta_path)["status"] == read_meta(remote.meta_path)["status"] == "running"
    assert read_meta(ended.meta_path)["status"] == "stopped"
    assert mark_interrupted(tmp_path) == []  # once
