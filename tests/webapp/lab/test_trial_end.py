"""What a trial leaves behind: its true final error, its start frame, and the last trials in memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.studies.scenarios import scenario_config
from core.trial import ServoRunner
from webapp.lab.commands import ChoosePreset, LightStepNow, RandomStart, Reset, SetDesiredPose, SetMethod, StepOnce
from webapp.lab.records import PastTrials
from webapp.lab.settings import LabSettings
from webapp.lab.state import LabState


def test_the_final_error_is_the_pose_after_the_last_move_as_the_cli_reports_it():
    """The lab runs paper-6dof as ``hvslab trial --scenario paper-6dof`` does (same seed, same
    noise draws: the start frame the lab shows is rendered noiseless); its final error is the
    summary's, not the last record's (taken where that iteration grabbed, one move earlier)."""
    settings = LabSettings(scenario="paper-6dof", iterations_per_s=None, compute_z_sweep=False)
    with LabState(settings) as lab:
        lab.post(LightStepNow(1.0))  # a light change at iteration 0 re-renders the start frame only
        lab.post(StepOnce())
        s = lab.sync()
        while not s.done:
            lab.post(StepOnce())
            s = lab.sync()
    cli = ServoRunner(scenario_config("paper-6dof", method="hybrid", noise=1.0, seed=0))
    for _ in cli.run():
        pass
    want = cli.summary()
    assert s.iteration == want["iterations"] and s.converged == want["converged"]
    assert s.final_error == pytest.approx(tuple(want["final_error"].values()), abs=1e-9)
    assert [r.error_um_deg for r in s.records] == [r.error_um_deg for r in cli.records]
    assert abs(s.records[-1].error_um_deg[2] - s.final_error[2]) > 0.1  # what the status showed before
    # its CSV (the download, the past trial, the journal) ends with that pose, as the CLI's --out does
    final = s.saved_records[-1]
    assert s.saved_records[:-1] == s.records and final.iteration == s.iteration and final.v == (0.0,) * 6
    assert final.error_um_deg == pytest.approx(s.final_error, abs=1e-9)
    assert final.stage_error_um_deg == pytest.approx(s.final_stage_error, abs=1e-9)
    np.testing.assert_array_equal(final.row(), cli.saved_records()[-1].row())  # NaN where no image was taken
    assert s.past_trials[0].trial_id == s.trial_id
    np.testing.assert_array_equal(s.past_trials[0].records[-1].row(), final.row())


def test_after_reset_the_images_show_the_start_pose(fresh):
    lab = fresh
    s0 = lab.snapshot()
    assert s0.live_image is not None and s0.live_image.mean() > 20 and s0.error_image is not None
    for _ in range(5):
        lab.post(StepOnce())
    moved = lab.sync().live_image
    lab.post(Reset())
    s = lab.sync()
    assert s.iteration == 0 and s.live_image is not moved
    assert np.array_equal(s.live_image, s0.live_image)  # the same start pose, rendered noiseless
    assert s.error_image.shape == s.desired_image.shape


def test_a_refused_method_leaves_the_config_unchanged(fresh):
    lab = fresh
    lab.post(SetDesiredPose((0.0, 0.0, 0.0, 0.0, math.radians(3.0), 0.0), origin="test"))
    lab.post(SetMethod("intensity"))
    s = lab.sync()
    assert s.config.method == "hybrid" and s.notices[-1].title == "Refused"
    lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    lab.sync()


def test_a_random_start_drops_the_presets_light_steps(fresh):
    lab = fresh
    lab.post(ChoosePreset("paper-light"))
    assert lab.sync().light_schedule
    lab.post(RandomStart())
    s = lab.sync()
    assert s.config.scenario.name == "random" and s.light_schedule == ()


def test_the_last_trials_stay_in_memory(fresh):
    lab = fresh
    first = lab.snapshot().trial_id
    for n in (2, 3):
        for _ in range(n):
            lab.post(StepOnce())
        lab.post(Reset())
    s = lab.sync()
    mine = [t for t in s.past_trials if t.trial_id >= first]
    assert [len(t.records) for t in mine] == [3, 2]  # newest first
    assert mine[0].name.startswith(f"hvslab-trial{first + 1}-paper-compare-hybrid")
    assert "final_error" in mine[0].summary


def test_past_trials_keep_the_last_ones_once_each():
    config = scenario_config("paper-compare")
    kept = PastTrials(3)
    for i in range(5):
        kept.keep(i, config, [object()] * (i + 1), {})  # type: ignore[list-item]
    kept.keep(4, config, [object()], {})  # type: ignore[list-item]
    kept.keep(9, config, [], {})
    assert [t.trial_id for t in kept.all()] == [4, 3, 2]
