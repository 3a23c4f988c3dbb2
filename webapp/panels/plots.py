"""The uPlot charts, two per tab: stage velocities and pose error (Fig. 4a, b); |error| on a log
axis and e_I, e_G (Fig. 4c); the light level and G against z (Fig. 3) with a marker at the current z."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import viser
from numpy.typing import NDArray
from viser import uplot

from core.units import POSE_UNITS
from webapp.lab.snapshot import LabSnapshot
from webapp.panels.layout import PanelLayout

_XYZ = ("#d62728", "#2ca02c", "#1f77b4")
_X_LINEAR: dict[str, uplot.Scale] = {"x": {"time": False}}  # uPlot takes x for time otherwise
_QUIET: uplot.Legend = {"show": False}

LOG_ERROR_FLOOR = np.array([1e-4] * 3 + [1e-6] * 3)
"""Least |pose error| the log plot shows (µm, °): a tenth of the stage's 1 nm step and below its
1 µrad (6e-5°); the records' rounding gives exact zeros, which a log axis cannot show."""

_TICK_SPACE = 36
"""Least pixels between two tick labels on a y axis (uPlot's default crowds the log axes)."""
_TOP_PX = 8
"""Room above the plot area for the upper half of its top tick label (viser's default: none)."""
_X_AXIS_PX, _AXIS_LABEL_PX, _TICK_PX = 22, 16, 4
"""Height of the x tick labels with their ticks; width of an axis' name; tick length (uPlot's
defaults, 50, 30 and 10 px, left the plot area 96 x 150 px of a 282 x 230 px canvas)."""
_LINEAR_AXIS_PX, _LOG_AXIS_PX = 46, 34
"""Width of a y axis' tick labels: "-4,000" on a linear axis, "1e-4" on a log one."""
_END_PX = 16
"""Right padding of a plot without a right axis, for the half of its last x tick label."""


def power_of_ten(exponent: int) -> str:
    """A log axis' tick label: 0.01 to 100 as written, other powers as 1e-4, 1e3."""
    return f"{10.0**exponent:g}" if abs(exponent) <= 2 else f"1e{exponent}"


def decades(values: NDArray[np.float64], floor: float | None = None) -> tuple[int, int]:
    """Exponents (lo, hi), hi > lo, of the powers of ten just around the positive finite
    ``values`` and ``floor``; (0, 1) when there are none."""
    v = values[np.isfinite(values) & (values > 0)]
    if floor is not None:
        v = np.append(v, floor)
    if not v.size:
        return 0, 1
    lo = math.floor(math.log10(float(v.min())) + 1e-9)
    return lo, max(math.ceil(math.log10(float(v.max())) - 1e-9), lo + 1)


@dataclass(frozen=True)
class LogTicks:
    """A log axis' range and ticks: a grid line at every power of ten in [10^lo, 10^hi], a label
    every ``step`` of them from the bottom one, as many as fit ``_TICK_SPACE`` apart.

    uPlot's own labels format 1e-4 as "0" (its number format keeps three decimals) and only a JS
    callback, which viser cannot send, would change that: the server sets the range and labels."""

    lo: int
    hi: int
    step: int

    @classmethod
    def around(cls, span: tuple[int, int], labels_at_most: int) -> LogTicks:
        lo, hi = span
        step = 1
        while step < hi - lo and math.ceil((hi - lo) / step) + 1 > labels_at_most:
            step += 1
        return cls(lo, lo + math.ceil((hi - lo) / step) * step, step)

    def scale(self) -> uplot.Scale:
        return {"distr": 3, "log": 10, "range": (10.0**self.lo, 10.0**self.hi)}

    def axis(self) -> uplot.Axis:
        exps = range(self.lo, self.hi + 1)
        return {
            "size": _LOG_AXIS_PX,
            "splits": tuple(10.0**e for e in exps),
            "values": tuple(power_of_ten(e) if (e - self.lo) % self.step == 0 else "" for e in exps),
            "ticks": {"show": False},  # uPlot's ticks per minor step drew a dark bar beside the labels
            "grid": {"stroke": "#eeeeee"},
        }


def _six_series(unit_t: str, unit_r: str, names: tuple[str, ...]) -> tuple[uplot.Series, ...]:
    out: list[uplot.Series] = [{"label": "iteration"}]
    for i, n in enumerate(names):
        rot = i >= 3
        out.append(
            {
                "label": f"{n} ({unit_r if rot else unit_t})",
                "stroke": _XYZ[i % 3],
                "width": 1.5,
                "scale": "r" if rot else "t",
                **({"dash": (6, 3)} if rot else {}),
            }
        )
    return tuple(out)


def _x_axis(label: str) -> uplot.Axis:
    return {
        "label": label,
        "space": 50,
        "size": _X_AXIS_PX,
        "gap": 2,
        "ticks": {"size": _TICK_PX},
        "labelSize": _AXIS_LABEL_PX,
        "labelGap": 0,
    }


def _y_axis(scale: str, label: str, right: bool = False, log: LogTicks | None = None) -> uplot.Axis:
    """A y axis whose tick labels keep apart; ``log``: its powers of ten."""
    axis: uplot.Axis = {"scale": scale, "label": label, "space": _TICK_SPACE, "gap": 3}
    axis.update({"labelSize": _AXIS_LABEL_PX, "labelGap": 0, "size": _LINEAR_AXIS_PX, "ticks": {"size": _TICK_PX}})
    if log is not None:
        axis.update(log.axis())
    if right:
        axis.update({"side": 1, "grid": {"show": False}})
    return axis


def _padding(right_axis: bool) -> tuple[int, int, int, int]:
    return (_TOP_PX, 0 if right_axis else _END_PX, 0, 0)


class LogPlot:
    """A plot whose y axes are log ones over the powers of ten around its data (:class:`LogTicks`)."""

    def __init__(self, plot: viser.GuiUplotHandle, labels_at_most: int, floors: dict[str, float] | None = None):
        """``plot``: its y axes as made by :func:`_y_axis`, each series on a scale of one;
        ``floors``: per scale, a value always in range (the log of exact zeros' stand-in)."""
        assert plot.axes is not None
        self.plot, self._most, self._floors = plot, labels_at_most, floors or {}
        self._x_axis, *y_axes = plot.axes
        self._axes = tuple((a.get("scale", "y"), a.get("label", ""), a.get("side") == 1) for a in y_axes)
        self._series_scales = tuple(sr.get("scale", "y") for sr in plot.series[1:])
        self.ticks: dict[str, LogTicks] = {}
        self.show(plot.data)

    def show(self, data: tuple[NDArray[np.float64], ...]) -> None:
        """New data; new scales and axes (which rebuild the chart) only when its decades change."""
        ticks = {}
        for scale, _, _ in self._axes:
            ys = [y for y, s in zip(data[1:], self._series_scales) if s == scale]
            ticks[scale] = LogTicks.around(decades(np.concatenate(ys), self._floors.get(scale)), self._most)
        if ticks != self.ticks:
            self.ticks = ticks
            self.plot.scales = {**_X_LINEAR, **{s: t.scale() for s, t in ticks.items()}}
            self.plot.axes = (self._x_axis, *(_y_axis(s, name, right, ticks[s]) for s, name, right in self._axes))
        self.plot.data = data


def _empty(n: int) -> tuple[NDArray[np.float64], ...]:
    """One blank point: viser's uPlot keeps the x range relative to the data, and an empty
    x array would poison that range with NaN for good. uPlot skips NaN when auto-ranging."""
    return (np.zeros(1), *(np.full(1, np.nan) for _ in range(n - 1)))


def _pose_plot(
    gui: viser.GuiApi,
    title: str,
    names: tuple[str, ...],
    units: tuple[str, str],
    axis_labels: tuple[str, str],
    height: int,
) -> viser.GuiUplotHandle:
    """Six series, translations (solid, left axis) and rotations (dashed, right axis)."""
    return gui.add_uplot(
        _empty(7),
        _six_series(*units, names),
        title=title,
        scales={**_X_LINEAR, "t": {"auto": True}, "r": {"auto": True}},
        axes=(_x_axis("iteration"), _y_axis("t", axis_labels[0]), _y_axis("r", axis_labels[1], right=True)),
        legend=_QUIET,
        height=height,
        padding=_padding(right_axis=True),
    )


_COLOUR_KEY = (
    "<span style='color:#d62728'>■</span> x  <span style='color:#2ca02c'>■</span> y  "
    "<span style='color:#1f77b4'>■</span> z — solid: translation (left axis), dashed: rotation about it (right axis)"
)


class PlotsPanel:
    """The rolling plots of the last ``plot_window`` iterations, and the G-vs-z curve, two per tab."""

    def __init__(self, gui: viser.GuiApi, panel: viser.PanelHandle, layout: PanelLayout):
        self._window = layout.plot_window
        h = layout.plot_height_px
        most = 1 + (h - _TOP_PX - _X_AXIS_PX - _AXIS_LABEL_PX) // _TICK_SPACE
        """Tick labels a y axis has room for."""
        with panel.add_tab("Motion", viser.Icon.CHART_LINE):
            gui.add_markdown(_COLOUR_KEY)
            self.velocity_plot = _pose_plot(
                gui,
                "Stage velocities (Fig. 4a)",
                ("vx", "vy", "vz", "wx", "wy", "wz"),
                ("µm/s", "°/s"),
                ("µm/s", "°/s"),
                h,
            )
            self.error_plot = _pose_plot(
                gui, "Pose error (Fig. 4b)", ("x", "y", "z", "rx", "ry", "rz"), ("µm", "°"), ("µm", "°"), h
            )
        with panel.add_tab("Convergence", viser.Icon.CHART_DOTS):
            gui.add_markdown(_COLOUR_KEY)
            self.log_error_plot = _pose_plot(
                gui,
                "|Pose error|, log: the convergence",
                ("|x|", "|y|", "|z|", "|rx|", "|ry|", "|rz|"),
                ("µm", "°"),
                ("|µm|", "|°|"),
                h,
            )
            floors = {"t": float(LOG_ERROR_FLOOR[0]), "r": float(LOG_ERROR_FLOOR[3])}
            self._log_error = LogPlot(self.log_error_plot, most, floors)
            self.feature_plot = gui.add_uplot(
                _empty(3),
                (
                    {"label": "iteration"},
                    {"label": "e_I/px (grey²)", "stroke": "#9467bd", "width": 1.5, "scale": "eI"},
                    {"label": "e_G/px (grey²/px²)", "stroke": "#ff7f0e", "width": 1.5, "scale": "eG"},
                ),
                title="e_I and e_G per pixel (Fig. 4c, log)",
                axes=(_x_axis("iteration"), _y_axis("eI", "e_I/px"), _y_axis("eG", "e_G/px", right=True)),
                legend={"live": False},
                height=h,
                padding=_padding(right_axis=True),
            )
            self._features = LogPlot(self.feature_plot, most)
        with panel.add_tab("Light, focus", viser.Icon.BULB):
            self.light_plot = gui.add_uplot(
                _empty(2),
                ({"label": "iteration"}, {"label": "light level", "stroke": "#bcbd22", "width": 2}),
                title="Light level",
                scales=_X_LINEAR,
                axes=(_x_axis("iteration"), _y_axis("y", "light")),
                legend=_QUIET,
                height=h,
                padding=_padding(right_axis=False),
            )
            self.sweep_plot = gui.add_uplot(
                _empty(3),
                (
                    {"label": "stage z (µm)"},
                    {"label": "G/px at z", "stroke": "#17becf", "width": 1.5},
                    {
                        "label": "G/px now",
                        "stroke": "#d62728",
                        "width": 0,
                        "auto": False,
                        "points": {"show": True, "size": 10, "space": 0, "fill": "#d62728"},
                    },
                ),
                title="G vs z (Fig. 3), marker at the current z",
                axes=(_x_axis("stage z (µm)"), _y_axis("y", "G/px")),
                legend={"live": False},
                height=h,
                padding=_padding(right_axis=False),
            )
            self._sweep = LogPlot(self.sweep_plot, most)

    def show(self, snap: LabSnapshot) -> None:
        recs = snap.records[-self._window :]
        if recs:
            it = np.array([r.iteration for r in recs], float)
            v = np.array([r.v for r in recs], float) / POSE_UNITS
            e = np.array([r.error_um_deg for r in recs], float)
            eI = np.maximum(np.array([r.eI_per_pixel for r in recs], float), 1e-12)
            eG = np.maximum(np.array([r.eG_per_pixel for r in recs], float), 1e-12)
            self.velocity_plot.data = (it, *v.T)
            self.error_plot.data = (it, *e.T)
            self._log_error.show((it, *np.maximum(np.abs(e), LOG_ERROR_FLOOR).T))
            self._features.show((it, eI, eG))
            self.light_plot.data = (it, np.array([r.light_level for r in recs], float))
        else:
            self.velocity_plot.data = self.error_plot.data = _empty(7)
            self._log_error.show(_empty(7))
            self._features.show(_empty(3))
            self.light_plot.data = _empty(2)
        if snap.z_sweep is not None:
            zs, G = snap.z_sweep
            marker = np.full(len(zs), np.nan)
            if recs:  # the G measured last, at the stage z where it was measured
                marker[int(np.argmin(np.abs(zs - recs[-1].pose[2])))] = recs[-1].G_per_pixel
            self._sweep.show((zs / POSE_UNITS[2], np.asarray(G, float), marker))
