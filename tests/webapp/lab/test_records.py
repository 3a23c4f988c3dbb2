"""The records: CSV text, and every trial saved to disk as it runs."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.records import read_records, records_csv
from core.servo.record import IterationRecord
from tests.webapp.lab.conftest import FAST
from webapp.lab.commands import (
    Pause,
    RandomStart,
    Reset,
    SetDesiredPose,
    SetGains,
    SetLight,
    SetLightCompensation,
    SetMethod,
    SetNoise,
    Start,
    StepOnce,
)
from webapp.lab.state import LabState


def test_records_csv(fresh):
    lab = fresh
    lab.post(StepOnce())
    lab.post(StepOnce())
    s = lab.sync()
    lines = records_csv(s.records).strip().split("\n")
    assert lines[0].split(",") == list(IterationRecord.FIELDS)
    assert len(lines) == 3
    assert [float(v) for v in lines[2].split(",")][0] == 1


def test_every_trial_is_saved_as_it_runs_and_ends_with_its_summary(tmp_path):
    settings = replace(FAST, records_dir=str(tmp_path), max_iterations=6)
    with LabState(settings) as lab:
        for _ in range(3):
            lab.post(StepOnce())
        s = lab.sync()
        (csv_path,) = tmp_path.glob("*.csv")  # written while the trial runs, not at its end
        with open(csv_path, newline="") as f:
            rows = list(csv.reader(f))
        assert rows[0] == list(IterationRecord.FIELDS) and len(rows) == 1 + s.iteration == 4
        assert [float(v) for v in rows[-1]] == pytest.approx(s.records[-1].row(), rel=1e-12)
        assert json.loads(csv_path.with_suffix(".json").read_text())["status"] == "running"
        lab.post(SetGains(lam=10.0))  # changes while the trial runs are noted with the iteration
        lab.post(SetNoise(0.5))
        lab.post(SetDesiredPose((0.0, 0.0, 50e-6, 0.0, 0.0, 0.0), origin="test"))
        lab.sync()
        changes = json.loads(csv_path.with_suffix(".json").read_text())["changes"]
        assert changes == [{"before_iteration": 3, "gains": {"lam": 10.0, "lam_z": 20.0, "mu": 0.01}},
                           {"before_iteration": 3, "noise": 0.5},
                           {"before_iteration": 3, "desired_pose_m_rad": [0.0, 0.0, 50e-6, 0.0, 0.0, 0.0]}]
        lab.post(Reset())  # re-armed before it ended: the trial's files are closed with its summary
        lab.post(Start())
        s = lab.wait_for(lambda s: s.done)
    first, second = sorted(tmp_path.glob("*.json"), key=lambda p: json.loads(p.read_text())["trial_id"])
    meta = json.loads(first.read_text())
    assert meta["status"] == "re-armed before it ended" and meta["summary"]["iterations"] == 3
    assert meta["config"]["scenario"]["name"] == "paper-compare" and meta["iterations_saved"] == 3
    meta = json.loads(second.read_text())
    assert meta["status"] == "stopped" and meta["summary"]["stop_reason"] == s.stop_reason
    assert meta["iterations_saved"] == s.iteration == 6
    assert meta["final_row"] is True and "final_row" not in json.loads(first.read_text())  # re-armed: no final pose
    last = read_records(second.with_suffix(".csv"))  # the iterations, then the pose after the last move
    assert len(last) == 7 and last[:-1] == list(s.records) and last[-1].v == (0.0,) * 6
    assert last[-1].error_um_deg == pytest.approx(s.final_error, abs=1e-9)


def test_a_records_folder_that_cannot_be_written_is_reported_and_the_lab_goes_on(tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    with LabState(replace(FAST, records_dir=str(blocker))) as lab:
        lab.post(StepOnce())
        lab.post(StepOnce())
        s = lab.sync()
        assert lab.alive and s.iteration == 2
        assert [n.title for n in s.notices].count("Records not saved") == 1


def test_a_records_folder_lost_mid_trial_is_reported_once(tmp_path):
    folder = tmp_path / "records"
    with LabState(replace(FAST, records_dir=str(folder))) as lab:
        lab.post(StepOnce())
        lab.sync()
        shutil.rmtree(folder)  # the JSON's next atomic rewrite fails
        lab.post(SetGains(lam=10.0))
        lab.post(SetNoise(0.5))
        lab.post(SetGains(lam=12.0))
        lab.post(StepOnce())
        s = lab.sync()
        assert lab.alive and s.iteration == 2
        assert [n.title for n in s.notices].count("Records not saved") == 1
        assert not folder.exists()


_ANY_COMMAND = st.sampled_from([Start(), Pause(), StepOnce(), StepOnce(), StepOnce(), Reset(), SetGains(lam=12.0),
                                SetNoise(0.5), SetLight(1.3), SetMethod("intensity"), SetMethod("hybrid"),
                                SetLightCompensation(False), SetLightCompensation(True),
                                SetDesiredPose((1e-4, 0.0, 0.0, 0.0, 0.0, 0.0), origin="test"), RandomStart()])


@settings(max_examples=8, deadline=None)
@given(st.lists(_ANY_COMMAND, min_size=1, max_size=12))
def test_saved_trials_match_what_ran_whatever_the_commands(commands):
    """Any sequence of commands: every saved trial's CSV holds exactly the iterations its JSON
    counts, numbered from 0 without gaps (a trial that stopped, then its final pose), and the
    lab's shutdown closes the last one."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        with LabState(replace(FAST, records_dir=d, max_iterations=5)) as lab:
            for cmd in commands:
                lab.post(cmd)
                lab.sync()
            assert lab.alive
        for meta_path in Path(d).glob("*.json"):
            meta = json.loads(meta_path.read_text())
            with open(meta_path.with_suffix(".csv"), newline="") as f:
                rows = list(csv.reader(f))[1:]
            assert meta["status"] != "running"  # closed when the lab shut down at the latest
            final = meta.get("final_row", False)  # a trial that stopped ends with the pose after its last move
            assert len(rows) == meta["iterations_saved"] + final and meta["iterations_saved"] >= 1
            iterations = [int(float(r[0])) for r in rows]
            assert iterations == list(range(len(rows)))
            assert final == (meta["status"] in ("converged", "stopped"))
