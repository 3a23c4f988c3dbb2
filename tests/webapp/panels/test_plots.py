"""The plots."""

from __future__ import annotations

import numpy as np

from webapp.panels.plots import LOG_ERROR_FLOOR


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
