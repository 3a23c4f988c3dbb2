"""Server-side GUI tests: set widgets and press buttons from Python, check the lab follows."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.units import POSE_UNITS
from webapp.lab import (
    LIGHT_RANGE,
    NOISE_RANGE,
    ClearLightSteps,
    SetDesiredPose,
    records_csv,
)
from webapp.panels import (
    GAIN_RANGES,
    LOG_ERROR_FLOOR,
    POSE_RANGES,
    SPEED,
    LabPanels,
    checked_number,
    error_rgb,
    images_png,
)

HYPO = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf,
                                                                                   1e300, -1e300, 0.0]))


@pytest.fixture
def panels(app, gui) -> LabPanels:
    """Paused at iteration 0 of paper-compare with the default widget values."""
    p = app.panels
    gui.click(p.pause_button)
    gui.set(p.preset, "paper-light")
    gui.set(p.preset, "paper-compare")
    gui.set(p.method, "hybrid")
    for h, v in ((p.lam, 20.0), (p.lam_z, 20.0), (p.mu, 0.01), (p.light, 1.0), (p.noise, 1.0)):
        gui.set(h, v)
    gui.set(p.as_fast, True)
    gui.set(p.compensation, True)
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    app.lab.post(ClearLightSteps())
    gui.click(p.reset_button)
    s = gui.settle()
    assert s.iteration == 0 and not s.running and s.desired_pose == (0.0,) * 6
    return p


def test_layout_exists(app):
    p = app.panels
    for h in (p.start_button, p.pause_button, p.step_button, p.reset_button, p.method, p.preset, p.random_start,
              p.lam, p.lam_z, p.mu, p.light, p.step_level, p.light_step_now, p.step_iteration, p.schedule_step,
              p.noise, p.speed, p.as_fast, p.download_csv, p.save_images, p.compensation, p.records_note,
              *p.desired):
        assert h.visible
    assert "memory only" in p.records_note.content  # the test app saves nothing to disk
    assert [h.label for h in p.desired] == ["x (µm)", "y (µm)", "z (µm)", "rx (°)", "ry (°)", "rz (°)"]
    assert [(h.min, h.max) for h in p.desired] == [(r.lo, r.hi) for r in POSE_RANGES]
    assert (p.light.min, p.light.max) == LIGHT_RANGE
    assert p.live_view.image.shape == (494, 659, 3)


def test_buttons_drive_the_trial(app, gui, panels):
    p = panels
    gui.click(p.start_button)
    s = app.lab.wait_for(lambda s: s.iteration >= 3)
    gui.click(p.pause_button)
    s = gui.settle()
    assert not s.running
    n = s.iteration
    if not s.done:
        s = gui.click(p.step_button)
        assert s.iteration == n + 1
    s = gui.click(p.reset_button)
    assert s.iteration == 0


def test_images_and_status_follow_the_trial(app, gui, panels):
    p = panels
    first = p.live_view._data
    gui.click(p.step_button)
    gui.click(p.step_button)
    s = gui.settle()
    assert p.live_view._data != first  # a new JPEG was pushed
    assert p.live_view.image.shape == (494, 659, 3)
    assert p.error_view.image.shape[0] > 494  # image + colour legend
    assert f"Iteration {s.iteration}" in p.status.content
    assert "error x" in p.status.content
    assert s.residual_ratio is None and "× the noise" not in p.status.content  # blurred references


def test_status_says_when_the_coarse_registration_drives_x_y(app, gui, panels):
    """From the paper-6dof start (1.1 mm off under ~95 px of blur) the first steps take x, y
    from the coarse registration, and the status line says so; later ones from intensity."""
    p = panels
    gui.set(p.preset, "paper-6dof")
    try:
        s = gui.click(p.step_button)
        assert s.xy_source == "coarse registration" and "x, y from coarse registration" in p.status.content
        while s.xy_source == "coarse registration" and s.iteration < 20:
            s = gui.click(p.step_button)
        assert s.xy_source == "intensity" and "coarse registration" not in p.status.content
    finally:
        gui.set(p.preset, "paper-compare")


def test_status_shows_the_refinement_phase(app, gui, panels):
    p = panels
    s = gui.settle()
    while s.refining_since is None and not s.done and s.iteration < 200:
        s = gui.click(p.step_button)
    assert s.refining_since is not None and not s.done, s.stop_reason
    assert f"refining since iteration {s.refining_since}" in p.status.content
    assert 0.8 < s.residual_ratio < 1.25 and f"({s.residual_ratio:.2f}× the noise)" in p.status.content


def test_light_compensation_toggle_rearms_the_trial_with_the_raw_errors(app, gui, panels):
    p = panels
    gui.click(p.step_button)
    assert "(raw errors)" not in p.status.content
    s = gui.set(p.compensation, False)
    assert not s.config.light_compensation and s.iteration == 0
    assert "(raw errors)" in p.status.content
    gui.set(p.light, 1.5)
    s = gui.click(p.step_button)
    assert s.iteration == 1 and not s.config.light_compensation  # stepping keeps the choice
    raw = float(np.mean(s.error_image))  # I - I* at 1.5x the taught light: about half of I*'s mean
    s = gui.set(p.compensation, True)
    assert s.config.light_compensation and s.iteration == 0 and "(raw errors)" not in p.status.content
    s = gui.click(p.step_button)
    compensated = float(np.mean(s.error_image))
    assert raw > 30.0 and abs(compensated) < 5.0, (raw, compensated)


def test_sliders_reach_the_servo(app, gui, panels):
    p = panels
    assert gui.set(p.lam, 12.5).gains.lam == 12.5
    assert gui.set(p.lam_z, 3.0).gains.lam_z == 3.0
    assert gui.set(p.mu, 0.2).gains.mu == 0.2
    assert gui.set(p.light, 1.7).light_level == 1.7
    assert gui.set(p.noise, 0.5).noise == 0.5
    assert gui.set(p.as_fast, False).iterations_per_s == pytest.approx(p.speed.value)
    assert gui.set(p.speed, 40.0).iterations_per_s == 40.0
    assert gui.set(p.as_fast, True).iterations_per_s is None
    s = gui.set(p.desired[2], 150.0)
    assert s.desired_pose[2] == pytest.approx(150e-6)
    s = gui.set(p.desired[5], 1.5)
    assert s.desired_pose[5] == pytest.approx(math.radians(1.5))
    assert gui.set(p.method, "intensity").config.method == "intensity"


def test_out_of_range_values_are_clamped(app, gui, panels, notes):
    p = panels
    s = gui.set(p.lam, 1e6)
    assert p.lam.value == GAIN_RANGES["lam"].hi and s.gains.lam == GAIN_RANGES["lam"].hi
    s = gui.set(p.light, -3.0)
    assert p.light.value == LIGHT_RANGE[0] and s.light_level == LIGHT_RANGE[0]
    s = gui.set(p.desired[0], 99999.0)
    assert p.desired[0].value <= POSE_RANGES[0].hi
    assert any("clamped" in t for t, _, _ in notes)


def test_non_finite_values_are_refused(app, gui, panels, notes):
    p = panels
    gui.set(p.light, 1.3)
    for bad in (math.nan, math.inf, -math.inf):
        s = gui.set(p.light, bad)
        assert p.light.value == 1.3 and s.light_level == 1.3
        s = gui.set(p.desired[1], bad)
        assert p.desired[1].value == 0.0 and s.desired_pose[1] == 0.0
    assert sum("refused" in t for t, _, _ in notes) == 6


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
    before = h.value
    try:
        h.value = value
    except (ValueError, OverflowError):  # int() of a non-finite value: refused by viser's own setter
        assert isinstance(before, int)
        return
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
    assert np.allclose(shown, s.desired_pose, atol=1e-9)  # the sliders show the target the lab uses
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


def test_gizmo_sets_the_target_and_the_sliders_follow(app, gui, panels):
    q = np.array([300e-6, -200e-6, 100e-6, math.radians(0.5), math.radians(-0.3), math.radians(2.0)])
    s = gui.drag_gizmo(q)
    assert np.allclose(s.desired_pose, q, atol=2e-9)
    assert s.desired_origin == "gizmo"
    shown = np.array([h.value for h in panels.desired]) * POSE_UNITS
    assert np.allclose(shown, q, atol=1e-9)
    assert np.allclose(app.scene.target_pose(), q, atol=1e-9)


def test_unreachable_gizmo_drag_is_clamped_and_the_gizmo_snaps_back(app, gui, panels, notes):
    q = np.array([0.0, 4e-3, 0.0, 0.0, 0.0, 0.0])  # the die would leave the field of view
    s = gui.drag_gizmo(q)
    assert s.desired_origin == "clamp" and 0 < s.desired_pose[1] < 4e-3
    assert np.allclose(app.scene.target_pose(), s.desired_pose, atol=1e-9)
    shown = np.array([h.value for h in panels.desired]) * POSE_UNITS
    assert np.allclose(shown, s.desired_pose, atol=1e-9)
    assert any(t == "Target clamped" for t, _, _ in notes)


def test_moving_the_target_mid_trial(app, gui, panels):
    p = panels
    gui.set(p.as_fast, False)
    gui.set(p.speed, 5.0)
    gui.click(p.start_button)
    app.lab.wait_for(lambda s: s.iteration >= 2)
    trial = app.lab.snapshot().trial_id
    s = gui.set(p.desired[0], 120.0)
    assert s.desired_pose[0] == pytest.approx(120e-6) and s.trial_id == trial
    s = gui.drag_gizmo(np.array([-150e-6, 0, 0, 0, 0, 0]))
    assert s.desired_pose[0] == pytest.approx(-150e-6, abs=2e-9)
    gui.click(p.pause_button)


def test_light_step_now_updates_the_slider_but_not_the_base_level(app, gui, panels):
    p = panels
    gui.set(p.light, 0.9)
    gui.set(p.step_level, 1.6)
    s = gui.click(p.light_step_now)
    assert s.light_level == 1.6 and p.light.value == 1.6
    assert s.config.light_level == 0.9
    s = gui.click(p.reset_button)
    assert s.light_level == 0.9 and p.light.value == 0.9


def test_schedule_a_light_step(app, gui, panels):
    p = panels
    gui.set(p.step_iteration, 1)
    gui.set(p.step_level, 0.6)
    s = gui.click(p.schedule_step)
    assert s.light_schedule == ((1, 0.6),)
    gui.click(p.step_button)
    s = gui.click(p.step_button)
    assert [r.light_level for r in s.records] == [1.0, 0.6]
    assert "0.6 at 1" in p.status.content
    s = gui.click(p.clear_steps)
    assert s.light_schedule == ()


def test_presets_and_random_start(app, gui, panels):
    p = panels
    s = gui.set(p.preset, "paper-6dof")
    assert s.config.scenario == "paper-6dof" and s.iteration == 0
    s = gui.click(p.random_start)
    assert s.config.scenario == "random"


def test_plots_follow_the_trial(app, gui, panels):
    p = panels
    for _ in range(3):
        gui.click(p.step_button)
    s = gui.settle()
    p._last_plot = 0.0
    app.presenter.tick()
    x, *ys = p.velocity_plot.data
    assert list(x) == [0.0, 1.0, 2.0] and len(ys) == 6
    x, eI, eG = p.feature_plot.data
    assert np.all(eI > 0) and np.all(eG > 0)
    assert list(p.light_plot.data[1]) == [r.light_level for r in s.records]
    x, *logs = p.log_error_plot.data
    e = np.array([r.error_um_deg for r in s.records])
    assert list(x) == [0.0, 1.0, 2.0] and np.all(np.array(logs) > 0)  # a log axis needs > 0
    np.testing.assert_array_equal(np.array(logs).T, np.maximum(np.abs(e), LOG_ERROR_FLOOR))
    assert abs(logs[2][0] - 2000.0) < 1.0  # |z| from the paper-compare start, in µm
    s = gui.click(p.reset_button)
    p._last_plot = 0.0
    app.presenter.tick()
    assert len(p.velocity_plot.data[0]) == 1 and np.isnan(p.velocity_plot.data[1][0])  # never empty


def test_downloads(app, gui, panels):
    gui.click(panels.step_button)
    s = gui.click(panels.step_button)
    text = records_csv(s.records)
    assert text.count("\n") == 3
    png = images_png(s, 100.0)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[1] == 3 * 659 and img.shape[0] > 494
    # Pressing the buttons with nobody connected is harmless.
    gui.click(panels.download_csv)
    gui.click(panels.save_images)


def test_the_records_panel_says_where_trials_are_saved(tmp_path):
    from tests.webapp.conftest import start_app

    server, app = start_app(records_dir=str(tmp_path))
    try:
        assert f"saved as it runs, in `{tmp_path}`" in app.panels.records_note.content
    finally:
        app.close()
        server.stop()


def test_checked_number():
    assert checked_number(0.5, 0, 1) == (0.5, "")
    assert checked_number(2, 0, 1)[0] == 1.0
    assert checked_number(-2, 0, 1)[0] == 0.0
    for bad in (math.nan, math.inf, "x", None):
        assert checked_number(bad, 0, 1)[0] is None


def test_error_colour_map_is_symmetric():
    e = np.array([[-100.0, 0.0, 100.0, -1e9, 1e9]], np.float32)
    rgb = error_rgb(e, 100.0)
    assert rgb.shape == (1, 5, 3)
    assert rgb[0, 0, 2] > rgb[0, 0, 0] and rgb[0, 2, 0] > rgb[0, 2, 2]  # blue below, red above
    assert np.all(rgb[0, 3] == rgb[0, 0]) and np.all(rgb[0, 4] == rgb[0, 2])  # fixed scale: saturates
    assert abs(int(rgb[0, 1, 0]) - int(rgb[0, 1, 2])) < 5  # zero is neutral


def test_scene_follows_the_stage(app, gui, panels):
    from webapp.scene import die_transform

    for _ in range(3):
        gui.click(panels.step_button)
    s = gui.settle()  # paused: the scene shows the exact state
    geometry, statics = app.lab.statics.geometry, app.lab.statics
    q = np.asarray(s.pose)
    T = geometry.platform_transform(q)
    assert np.allclose(app.scene.platform.position, T[:3, 3], atol=1e-9)
    legs = app.scene.legs.points
    assert np.allclose(legs[:, 0], geometry.base_joints, atol=1e-6)
    assert np.allclose(legs[:, 1], geometry.platform_joints_world(q), atol=1e-6)
    assert app.scene.trajectory.visible
    traj = app.scene.trajectory.points
    T_Fc = statics.T_Fc
    expected = s.trajectory_camera @ T_Fc[:3, :3].T + T_Fc[:3, 3]
    assert np.allclose(traj[:, 0], expected[:-1], atol=1e-6) and np.allclose(traj[-1, 1], expected[-1], atol=1e-6)
    target = die_transform(statics, np.asarray(s.desired_pose))
    assert np.allclose(app.scene.gizmo.position, target[:3, 3], atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
def test_gizmo_pose_round_trip(fractions):
    from core.hardware.stage import HexapodGeometry, StageLimits
    from webapp.scene import die_transform, stage_pose_from_die

    class Statics:  # what die_transform / stage_pose_from_die read
        geometry = HexapodGeometry()
        T_PD = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5e-3], [0, 0, 0, 1.0]])

    q = np.array(fractions) * np.array(StageLimits().upper)
    assert np.allclose(stage_pose_from_die(Statics, die_transform(Statics, q)), q, atol=1e-12)
