"""Checked values: any value in any widget is applied as typed or refused, with a notification, never a crash."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.units import POSE_UNITS
from webapp.lab.commands import LIGHT_RANGE, NOISE_RANGE
from webapp.panels.controls import SPEED
from webapp.panels.number_box import parsed_number
from webapp.panels.widgets import Changes

HYPO = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf,
                                                                                   1e300, -1e300, 0.0]))


def test_out_of_range_values_are_refused_and_the_box_shows_the_value_in_force(app, gui, panels, notes):
    p = panels
    s = gui.set(p.lam, 1e6)
    assert p.lam.value == 20.0 and p.lam.text == "20" and s.gains.lam == 20.0
    s = gui.set(p.light, -3.0)
    assert p.light.value == 1.0 and p.light.text == "1" and s.light_level == 1.0
    s = gui.set(p.desired[0], 99999.0)
    assert p.desired[0].value == 0.0 and s.desired_pose[0] == 0.0
    assert [t for t, _, _ in notes] == ["λ: refused", "Light level: refused", "x (µm): refused"]


def test_text_that_is_not_a_number_is_refused(app, gui, panels, notes):
    p = panels
    gui.set(p.light, 1.3)
    for bad in ("nan", "inf", "-inf", "abc", "", "1e309", "0.5.1"):
        s = gui.set(p.light, bad)
        assert p.light.value == 1.3 and p.light.text == "1.3" and s.light_level == 1.3
        s = gui.set(p.desired[1], bad)
        assert p.desired[1].value == 0.0 and s.desired_pose[1] == 0.0
    assert sum("refused" in t for t, _, _ in notes) == 14
    s = gui.set(p.step_iteration, "2.5")
    assert p.step_iteration.value == 8 and notes[-1][0] == "Step at iteration: refused"


def test_bad_choices_are_refused(app, gui, panels, notes):
    p = panels
    s = gui.set(p.method, "magic")
    assert p.method.value == "hybrid" and s.config.method == "hybrid"
    s = gui.set(p.preset, "nope")
    assert p.preset.value == "paper-compare"
    assert len([t for t, _, _ in notes if "refused" in t]) == 2


WIDGETS = ("lam", "lam_z", "mu", "light", "step_level", "noise", "speed", "step_iteration")


@HYPO
@given(name=st.sampled_from(WIDGETS), value=WILD)
def test_any_value_in_any_numeric_widget_is_safe(app, gui, panels, capfd, name, value):
    h = getattr(panels, name)
    h.value = value
    s = gui.settle()
    assert math.isfinite(h.value) and h.min <= h.value <= h.max
    assert app.lab.alive
    assert LIGHT_RANGE[0] <= s.light_level <= LIGHT_RANGE[1]
    assert NOISE_RANGE[0] <= s.noise <= NOISE_RANGE[1]
    assert s.iterations_per_s is None or SPEED.lo <= s.iterations_per_s <= SPEED.hi
    assert all(math.isfinite(getattr(s.gains, k)) for k in ("lam", "lam_z", "mu"))
    assert "Traceback" not in capfd.readouterr().err


@HYPO
@given(axis=st.integers(0, 5), value=WILD)
def test_any_value_in_a_pose_slider_keeps_the_target_reachable(app, gui, panels, capfd, axis, value):
    s = gui.set(panels.desired[axis], value)
    assert np.all(np.isfinite(s.desired_pose))
    ok, _ = app.lab.statics.geometry.reachable(np.array(s.desired_pose), app.lab.statics.limits)
    assert ok
    shown = np.array([h.value for h in panels.desired]) * POSE_UNITS
    assert np.allclose(shown, s.desired_pose, atol=1e-9)  # the boxes show the target the lab uses
    assert "Traceback" not in capfd.readouterr().err


@HYPO
@given(st.lists(st.sampled_from(["start", "pause", "step", "reset", "light_step_now", "schedule_step",
                                 "clear_steps", "random_start"]), min_size=1, max_size=8))
def test_buttons_in_any_order_are_safe(app, gui, panels, capfd, presses):
    for name in presses:
        getattr(panels, f"{name}_button" if name in ("start", "pause", "step", "reset") else name).value = True
    gui.click(panels.pause_button)
    s = gui.settle()
    assert app.lab.alive and not s.running
    assert "Traceback" not in capfd.readouterr().err


def test_parsed_number():
    assert parsed_number("0.5", 0, 1) == (0.5, "")
    assert parsed_number(" 1e-1 ", 0, 1) == (0.1, "")
    assert parsed_number("7", 0, 10, integer=True) == (7.0, "")
    for bad in ("2", "-2", "nan", "inf", "1e309", "x", "", None):
        assert parsed_number(bad, 0, 1)[0] is None
    assert parsed_number("2.5", 0, 10, integer=True)[0] is None


def test_changes_tell_what_was_not_shown_yet():
    shown = Changes()
    assert shown.new("light", 1) and not shown.new("light", 1)
    assert shown.new("light", 2) and shown.new("method", 2)
