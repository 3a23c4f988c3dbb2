"""The speed cap."""

from __future__ import annotations

import pytest

from webapp.lab.commands import Pause, SetGains, SetSpeed, Start
from webapp.lab.pace import Pace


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


def test_the_next_iteration_is_due_one_period_later_or_now_when_late():
    pace = Pace(10.0)
    pace.next_due = 100.0
    pace.ticked(100.0)
    assert pace.next_due == pytest.approx(100.1)
    pace.ticked(100.5)  # late: due at once, not in a burst to catch up
    assert pace.next_due == 100.5
    assert pace.rate() == pytest.approx(2.0)
    pace.iterations_per_s = None
    pace.ticked(100.6)
    assert pace.next_due == 100.6
    pace.clear()
    assert pace.rate() == 0.0
