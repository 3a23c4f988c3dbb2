"""The plots."""

from __future__ import annotations

import numpy as np
import pytest

from webapp.panels.plots import LOG_ERROR_FLOOR, LogTicks, decades, power_of_ten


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


def test_log_ticks_are_powers_of_ten_around_the_data_as_many_as_fit():
    assert [power_of_ten(e) for e in (-6, -4, -2, 0, 1, 2, 3)] == ["1e-6", "1e-4", "0.01", "1", "10", "100", "1e3"]
    assert decades(np.array([np.nan, 0.0, 3e-3, 2000.0]), floor=1e-4) == (-4, 4)
    assert decades(np.array([np.nan])) == (0, 1) and decades(np.array([1.0])) == (0, 1)
    ticks = LogTicks.around((-6, 1), labels_at_most=5)  # 8 powers of ten: every second labelled
    assert (ticks.lo, ticks.hi, ticks.step) == (-6, 2, 2)
    axis = ticks.axis()
    assert axis["values"] == ("1e-6", "", "1e-4", "", "0.01", "", "1", "", "100")
    assert axis["splits"] == pytest.approx([10.0**e for e in range(-6, 3)])
    assert ticks.scale()["range"] == pytest.approx((1e-6, 100.0))
    assert LogTicks.around((0, 3), labels_at_most=5).step == 1


def test_the_log_plots_range_over_the_records_decades(app, gui, panels):
    p = panels
    for _ in range(3):
        gui.click(p.step_button)
    gui.settle()
    p._last_plot = 0.0
    app.presenter.tick()
    t, r = p._plots._log_error.ticks["t"], p._plots._log_error.ticks["r"]
    assert t.lo == -4 and r.lo == -6  # the floors: where exact zeros are drawn
    assert 10.0**t.hi >= 2000.0  # |z| from the paper-compare start, in µm
    assert p.log_error_plot.scales["t"]["range"] == pytest.approx((10.0**t.lo, 10.0**t.hi))
    assert "0" not in p.log_error_plot.axes[1]["values"]
