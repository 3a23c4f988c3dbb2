"""The 3D view's framing: every point of a view in sight, and the camera no farther than needed."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from webapp.views import fit_view, frame, viewing_direction


def _screen(view, points, fov, aspect):
    """Normalised screen coordinates (-1..1 across the canvas) of the points."""
    position, look_at = np.asarray(view.position), np.asarray(view.look_at)
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, (0, 0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(points) - position
    depth = rel @ forward
    t = math.tan(fov / 2)
    return (rel @ right) / depth / (t * aspect), (rel @ up) / depth / t, depth


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(*[st.floats(-0.01, 0.01)] * 3), min_size=2, max_size=12),
    st.floats(-math.pi, math.pi),
    st.floats(0.2, 1.3),
    st.floats(0.3, 2.5),
)
def test_a_fitted_view_shows_every_point_and_touches_the_margin(points, azimuth, elevation, aspect):
    pts = np.array(points)
    if np.ptp(pts, axis=0).max() < 1e-4:
        return
    fov, margin = math.radians(40), 0.85
    view = fit_view(pts, viewing_direction(azimuth, elevation), fov, aspect, margin)
    u, v, depth = _screen(view, pts, fov, aspect)
    assert np.all(depth > 0)
    reach = np.maximum(np.abs(u), np.abs(v))
    assert reach.max() <= margin + 1e-9  # all in sight
    assert reach.max() >= margin - 1e-6  # and no farther than needed


def test_the_die_view_puts_the_long_side_along_the_canvas():
    die = np.array([[x, y, 0.0] for x in (-5e-3, 5e-3) for y in (-2.5e-3, 2.5e-3)])
    fov = math.radians(40)
    for aspect in (0.5, 1.8):
        u, v, _ = _screen(frame("Die", die, fov, aspect, 0.9), die, fov, aspect)
        across, along = np.ptp(u) * aspect, np.ptp(v)  # in canvas-height units
        assert (along > across) == (aspect < 1), (aspect, across, along)
