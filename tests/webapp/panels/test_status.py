"""The status line."""

from __future__ import annotations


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
