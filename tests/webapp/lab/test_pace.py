"""The speed cap."""

from __future__ import annotations

from webapp.lab.commands import (
    Pause,
    SetGains,
    SetSpeed,
    Start,
)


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
