"""The light level, light steps now and scheduled, and what a reset does to them."""

from __future__ import annotations

from webapp.lab.commands import (
    ClearLightSteps,
    LightStepNow,
    Reset,
    ScheduleLightStep,
    SetLight,
    StepOnce,
)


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
