"""The window: every panel's widgets, under their names."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from webapp.lab.commands import LIGHT_RANGE
from webapp.panels.controls import POSE_RANGES
from webapp.panels.window import name_handles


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
    assert p.live_view.image.mean() > 20  # the frame at the start pose, not a black placeholder


def test_two_panels_cannot_name_a_widget_alike():
    owner = SimpleNamespace()
    name_handles(owner, (SimpleNamespace(lam=1, _private=2), SimpleNamespace(mu=3)))
    assert vars(owner) == {"lam": 1, "mu": 3}
    with pytest.raises(RuntimeError, match="'lam'"):
        name_handles(owner, (SimpleNamespace(lam=4),))
