"""The lab and its servo thread, without viser: commands in, snapshots out."""

from __future__ import annotations

import math
import threading

import numpy as np

from tests.webapp.lab.conftest import FAST, last_notice
from webapp.lab.commands import (
    ChoosePreset,
    LightStepNow,
    Pause,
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
)
from webapp.lab.settings import LabSettings
from webapp.lab.state import LabState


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


def test_close_joins_the_thread():
    lab = LabState(FAST).start()
    lab.post(Start())
    lab.close()
    assert not lab.alive
