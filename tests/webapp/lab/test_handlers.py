"""Commands that change the trial's configuration: preset, method, gains, noise, compensation."""

from __future__ import annotations

from core.studies.scenarios import SCENARIOS
from webapp.lab.commands import (
    ChoosePreset,
    SetGains,
    SetLightCompensation,
    SetMethod,
    SetNoise,
)


def test_preset_method_gains_noise(fresh):
    lab = fresh
    lab.post(ChoosePreset("paper-light"))
    s = lab.sync()
    assert s.config.scenario.name == "paper-light" and s.light_schedule == SCENARIOS["paper-light"].light_steps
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
