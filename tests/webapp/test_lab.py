"""The lab and its servo thread, without viser: commands in, snapshots out."""

from __future__ import annotations

import csv
import json
import math
import shutil
import threading
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.hardware.stage import HexapodGeometry, StageLimits
from core.servo.record import IterationRecord
from core.studies.scenarios import SCENARIOS
from webapp.lab import (
    ChoosePreset,
    ClearLightSteps,
    LabSettings,
    LabState,
    LightStepNow,
    Pause,
    RandomStart,
    Reset,
    ScheduleLightStep,
    SetDesiredAxis,
    SetDesiredPose,
    SetGains,
    SetLight,
    SetLightCompensation,
    SetMethod,
    SetNoise,
    SetSpeed,
    Start,
    StepOnce,
    pose_in_reach,
    records_csv,
)

FAST = LabSettings(scenario="paper-compare", iterations_per_s=None, compute_z_sweep=False)


@pytest.fixture(scope="module")
def lab():
    with LabState(FAST) as lab:
        yield lab


@pytest.fixture
def fresh(lab):
    """The shared lab, re-armed: paused at iteration 0 of paper-compare, default settings."""
    lab.post(Pause())
    lab.post(ChoosePreset("paper-compare"))
    lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    lab.post(SetMethod("hybrid"))
    lab.post(SetGains(lam=20.0, lam_z=20.0, mu=0.01))
    lab.post(SetLight(1.0))
    lab.post(SetNoise(1.0))
    lab.post(SetSpeed(None))
    lab.post(ClearLightSteps())
    lab.post(Reset())
    s = lab.sync()
    assert s.iteration == 0 and not s.running
    return lab


def last_notice(snap):
    return snap.notices[-1] if snap.notices else None


def test_start_pause_step_reset(fresh):
    lab = fresh
    lab.post(Start())
    s = lab.wait_for(lambda s: s.iteration >= 3)
    assert s.running or s.done
    lab.post(Pause())
    paused = lab.sync()
    assert not paused.running
    assert lab.sync().iteration == paused.iteration  # nothing moves while paused
    if not paused.done:
        lab.post(StepOnce())
        assert lab.sync().iteration == paused.iteration + 1
    trial = lab.snapshot().trial_id
    lab.post(Reset())
    s = lab.sync()
    assert s.iteration == 0 and s.trial_id == trial + 1 and not s.records and not s.running


def test_start_twice_and_step_while_running_are_safe(fresh):
    lab = fresh
    lab.post(SetSpeed(20.0))
    lab.post(Start())
    lab.post(Start())
    lab.wait_for(lambda s: s.iteration >= 2)
    lab.post(StepOnce())  # pauses, then one more iteration
    s = lab.sync()
    assert not s.running
    n = s.iteration
    assert lab.sync().iteration == n
    assert lab.alive


def test_trial_runs_to_a_stop_and_says_why(fresh):
    lab = fresh
    lab.post(Reset())
    lab.sync()
    seq = lab.snapshot().notices[-1].seq if lab.snapshot().notices else 0
    lab.post(Start())
    s = lab.wait_for(lambda s: s.done, 120)
    assert s.stop_reason and not s.running
    told = [n for n in s.notices if n.seq > seq]
    assert any(s.stop_reason in n.body for n in told)
    # Start on a stopped trial starts a new one.
    lab.post(Start())
    s2 = lab.wait_for(lambda x: x.trial_id == s.trial_id + 1 and x.iteration > 0)
    assert s2.trial_id == s.trial_id + 1


def test_max_iterations_stop_is_reported():
    with LabState(LabSettings(scenario="paper-6dof", iterations_per_s=None, compute_z_sweep=False,
                              max_iterations=3)) as lab:
        lab.post(Start())
        s = lab.wait_for(lambda s: s.done, 60)
        assert s.iteration <= 3 and s.stop_reason
        assert s.notices[-1].body.endswith(s.stop_reason)


def test_desired_axis_moves_the_target_mid_trial(fresh):
    lab = fresh
    lab.post(SetSpeed(10.0))
    lab.post(Start())
    lab.wait_for(lambda s: s.iteration >= 2)
    before = lab.snapshot()
    lab.post(SetDesiredAxis(0, 200e-6))
    s = lab.sync()
    assert s.desired_pose[0] == pytest.approx(200e-6)
    assert s.desired_version > before.desired_version and s.desired_origin == "slider"
    assert s.trial_id == before.trial_id  # the same trial goes on towards the new target
    lab.post(Pause())


def test_desired_at_iteration_zero_rearms_from_the_new_start(fresh):
    lab = fresh
    lab.post(SetDesiredAxis(1, 300e-6))
    s = lab.sync()
    offset = SCENARIOS["paper-compare"].start_offset
    assert s.iteration == 0
    assert s.pose[1] == pytest.approx(300e-6 + offset[1], abs=2e-9)


def test_unreachable_target_is_clamped_with_a_notice(fresh):
    lab = fresh
    lab.post(SetDesiredAxis(1, 5e-3))  # the die would leave the field of view
    s = lab.sync()
    assert s.desired_origin == "clamp"
    assert 0 < s.desired_pose[1] < 5e-3
    assert last_notice(s).title == "Target clamped"
    lab.post(SetDesiredPose((0.0, 0.0, 3e-3, math.radians(10), math.radians(10), 0.0)))  # past the legs' reach
    s = lab.sync()
    g, lim = HexapodGeometry(), StageLimits()
    assert g.reachable(np.array(s.desired_pose), lim)[0]
    assert last_notice(s).title == "Target clamped"


def test_too_slanted_a_target_is_clamped_to_the_blur_limit(fresh):
    """rx 6° would blur the view's corners by 5.2 px with its centre in focus; the target stops
    where they blur by 4 px (about 4.6°, the 659x494 view's half height being 1.235 mm)."""
    lab = fresh
    lab.post(SetDesiredAxis(3, math.radians(6.0)))
    s = lab.sync()
    assert s.desired_origin == "clamp" and last_notice(s).title == "Target clamped"
    assert "blur by" in last_notice(s).body
    assert math.radians(4.5) < s.desired_pose[3] < math.radians(4.7)


def test_bad_values_are_refused_and_the_thread_survives(fresh):
    lab = fresh
    for cmd in (SetLight(math.nan), SetLight(5.0), SetNoise(-1.0), SetNoise(math.inf), SetSpeed(0.0),
                SetSpeed(math.nan), SetGains(lam=-1.0), SetGains(mu=math.nan), SetMethod("magic"),
                ChoosePreset("nope"), SetDesiredAxis(7, 0.0), SetDesiredPose((math.nan,) * 6),
                ScheduleLightStep(-1, 1.0), ScheduleLightStep(3, math.inf), LightStepNow(0.0),
                SetLightCompensation("off")):
        before = lab.snapshot()
        lab.post(cmd)
        s = lab.sync()
        assert lab.alive
        assert last_notice(s) is not None and last_notice(s).seq > (last_notice(before).seq if before.notices else 0)
        assert last_notice(s).level in ("warning", "error")
        assert s.light_level == before.light_level and s.noise == before.noise
        assert s.gains == before.gains and s.config.method == before.config.method
        assert np.all(np.isfinite(s.desired_pose))


def test_light_now_schedule_and_reset(fresh):
    lab = fresh
    lab.post(SetLight(0.8))
    lab.post(ScheduleLightStep(2, 1.6))
    lab.post(StepOnce())
    lab.post(StepOnce())
    lab.post(StepOnce())
    s = lab.sync()
    assert [round(r.light_level, 6) for r in s.records] == [0.8, 0.8, 1.6]
    v = s.light_version
    lab.post(LightStepNow(1.2))
    s = lab.sync()
    assert s.light_level == 1.2 and s.light_version > v  # the widgets are told
    lab.post(Reset())
    s = lab.sync()
    assert s.light_level == 0.8  # back to the base level; the schedule stays
    assert s.light_schedule == ((2, 1.6),)
    lab.post(ClearLightSteps())
    assert lab.sync().light_schedule == ()


def test_preset_method_gains_noise(fresh):
    lab = fresh
    lab.post(ChoosePreset("paper-light"))
    s = lab.sync()
    assert s.config.scenario == "paper-light" and s.light_schedule == SCENARIOS["paper-light"].light_steps
    assert s.config.start_offset == SCENARIOS["paper-light"].start_offset and s.iteration == 0
    lab.post(SetMethod("intensity"))
    s = lab.sync()
    assert s.config.method == "intensity" and s.iteration == 0
    lab.post(SetGains(lam=7.5))
    lab.post(SetNoise(0.0))
    s = lab.sync()
    assert s.gains.lam == 7.5 and s.gains.lam_z == 20.0 and s.config.gains.lam == 7.5
    assert s.noise == 0.0 and s.config.noise == 0.0
    lab.post(SetLightCompensation(False))
    s = lab.sync()
    assert not s.config.light_compensation and s.iteration == 0 and s.config.method == "intensity"


def test_random_start_is_reachable_and_deterministic():
    offsets = []
    for _ in range(2):
        with LabState(FAST) as lab:
            lab.post(RandomStart())
            lab.post(RandomStart())
            s = lab.sync()
            offsets.append(s.config.start_offset)
            assert s.config.scenario == "random" and s.iteration == 0
            half = np.array(lab.settings.random_start.half_widths)
            assert np.all(np.abs(s.config.start_offset) <= half)
    assert offsets[0] == offsets[1]


def test_speed_cap_limits_the_rate(fresh):
    lab = fresh
    lab.post(SetGains(lam=0.5, lam_z=0.5))  # a slow trial that keeps running
    lab.post(SetSpeed(10.0))
    lab.post(Start())
    s = lab.wait_for(lambda s: len(s.record_times) >= 8, 30)
    t = s.record_times
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert rate < 12.0
    lab.post(Pause())


def test_commands_from_many_threads(fresh):
    lab = fresh
    lab.post(SetSpeed(50.0))

    def hammer(k: int) -> None:
        for i in range(30):
            lab.post((Start(), Pause(), SetLight(0.5 + 0.01 * i), SetDesiredAxis(5, 1e-4 * k), StepOnce())[i % 5])

    threads = [threading.Thread(target=hammer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lab.post(Pause())
    s = lab.sync()
    assert lab.alive and not s.running


def test_records_csv(fresh):
    lab = fresh
    lab.post(StepOnce())
    lab.post(StepOnce())
    s = lab.sync()
    lines = records_csv(s.records).strip().split("\n")
    assert lines[0].split(",") == list(IterationRecord.FIELDS)
    assert len(lines) == 3
    assert [float(v) for v in lines[2].split(",")][0] == 1


def test_close_joins_the_thread():
    lab = LabState(FAST).start()
    lab.post(Start())
    lab.close()
    assert not lab.alive


_LIMITS, _GEOMETRY = StageLimits(), HexapodGeometry()


def _reachable(q):
    return _GEOMETRY.reachable(q, _LIMITS)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6))
def test_pose_in_reach_always_returns_a_reachable_pose(fractions):
    requested = np.array(fractions) * np.array(_LIMITS.upper)
    pose, why = pose_in_reach(requested, np.zeros(6), _reachable, _LIMITS)
    assert _reachable(pose)[0]
    if _reachable(requested)[0]:
        assert np.allclose(pose, requested) and why == ""
    else:
        assert why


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
    assert meta["config"]["scenario"] == "paper-compare" and meta["iterations_saved"] == 3
    meta = json.loads(second.read_text())
    assert meta["status"] == "stopped" and meta["summary"]["stop_reason"] == s.stop_reason
    assert meta["iterations_saved"] == s.iteration == 6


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
    counts, numbered from 0 without gaps, and the lab's shutdown closes the last one."""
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
            assert len(rows) == meta["iterations_saved"] >= 1
            iterations = [int(float(r[0])) for r in rows]
            assert iterations == list(range(len(rows)))
