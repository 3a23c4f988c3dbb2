"""The uPlot charts, two per tab: stage velocities and pose error (Fig. 4a, b); |error| on a log
axis and e_I, e_G (Fig. 4c); the light level and G against z (Fig. 3) with a marker at the current z."""

from __future__ import annotations

import numpy as np
import viser
from numpy.typing import NDArray
from viser import uplot

from core.units import POSE_UNITS
from webapp.lab.snapshot import LabSnapshot
from webapp.panels.layout import PanelLayout

_XYZ = ("#d62728", "#2ca02c", "#1f77b4")
_X_LINEAR: dict[str, uplot.Scale] = {"x": {"time": False}}  # uPlot takes x for time otherwise
_LOG: uplot.Scale = {"distr": 3, "log": 10}
_QUIET: uplot.Legend = {"show": False}

LOG_ERROR_FLOOR = np.array([1e-4] * 3 + [1e-6] * 3)
"""Least |pose error| the log plot shows (µm, °): a tenth of the stage's 1 nm step and below its
1 µrad (6e-5°); the records' rounding gives exact zeros, which a log axis cannot show."""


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


_TICK_SPACE = 36
"""Least pixels between two tick labels on a y axis (uPlot's default crowds the log axes)."""


def _y_axis(scale: str, label: str, right: bool = False, size: int = 54, log: bool = False) -> uplot.Axis:
    """A y axis whose tick labels keep apart; on a log axis without uPlot's tick per minor
    decade step (eight of them per decade drew a dark bar beside the labels)."""
    axis: uplot.Axis = {"scale": scale, "label": label, "size": size, "space": _TICK_SPACE}
    if log:
        axis["ticks"] = {"show": False}
        axis["grid"] = {"stroke": "#eeeeee"}
    if right:
        axis.update({"side": 1, "grid": {"show": False}})
    return axis


def _two_axes(label_t: str, label_r: str, log: bool = False) -> tuple[uplot.Axis, ...]:
    return (
        {"label": "iteration", "space": 50},
        _y_axis("t", label_t, log=log),
        _y_axis("r", label_r, right=True, size=48, log=log),
    )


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
    scale: uplot.Scale,
    height: int,
) -> viser.GuiUplotHandle:
    """Six series, translations (solid, left axis) and rotations (dashed, right axis)."""
    return gui.add_uplot(
        _empty(7),
        _six_series(*units, names),
        title=title,
        scales={**_X_LINEAR, "t": scale, "r": scale},
        axes=_two_axes(*axis_labels, log=scale is _LOG),
        legend=_QUIET,
        height=height,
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
        auto: uplot.Scale = {"auto": True}
        with panel.add_tab("Motion", viser.Icon.CHART_LINE):
            gui.add_markdown(_COLOUR_KEY)
            self.velocity_plot = _pose_plot(
                gui,
                "Stage velocities (Fig. 4a)",
                ("vx", "vy", "vz", "wx", "wy", "wz"),
                ("µm/s", "°/s"),
                ("µm/s", "°/s"),
                auto,
                h,
            )
            self.error_plot = _pose_plot(
                gui, "Pose error (Fig. 4b)", ("x", "y", "z", "rx", "ry", "rz"), ("µm", "°"), ("µm", "°"), auto, h
            )
        with panel.add_tab("Convergence", viser.Icon.CHART_DOTS):
            gui.add_markdown(_COLOUR_KEY)
            self.log_error_plot = _pose_plot(
                gui,
                "|Pose error|, log: the convergence",
                ("|x|", "|y|", "|z|", "|rx|", "|ry|", "|rz|"),
                ("µm", "°"),
                ("|µm|", "|°|"),
                _LOG,
                h,
            )
            self.feature_plot = gui.add_uplot(
                _empty(3),
                (
                    {"label": "iteration"},
                    {"label": "e_I/px (grey²)", "stroke": "#9467bd", "width": 1.5, "scale": "eI"},
                    {"label": "e_G/px (grey²/px²)", "stroke": "#ff7f0e", "width": 1.5, "scale": "eG"},
                ),
                title="e_I and e_G per pixel (Fig. 4c, log)",
                scales={**_X_LINEAR, "eI": _LOG, "eG": _LOG},
                axes=(
                    {"label": "iteration", "space": 50},
                    _y_axis("eI", "e_I/px", log=True),
                    _y_axis("eG", "e_G/px", True, log=True),
                ),
                legend={"live": False},
                height=h,
            )
        with panel.add_tab("Light, focus", viser.Icon.BULB):
            self.light_plot = gui.add_uplot(
                _empty(2),
                ({"label": "iteration"}, {"label": "light level", "stroke": "#bcbd22", "width": 2}),
                title="Light level",
                scales=_X_LINEAR,
                axes=({"label": "iteration", "space": 50}, _y_axis("y", "light", size=50)),
                legend=_QUIET,
                height=h,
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
                scales={**_X_LINEAR, "y": _LOG},
                axes=({"label": "stage z (µm)", "space": 50}, _y_axis("y", "G/px", log=True)),
                legend={"live": False},
                height=h,
            )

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
            self.log_error_plot.data = (it, *np.maximum(np.abs(e), LOG_ERROR_FLOOR).T)
            self.feature_plot.data = (it, eI, eG)
            self.light_plot.data = (it, np.array([r.light_level for r in recs], float))
        else:
            self.velocity_plot.data = self.error_plot.data = self.log_error_plot.data = _empty(7)
            self.feature_plot.data = _empty(3)
            self.light_plot.data = _empty(2)
        if snap.z_sweep is not None:
            zs, G = snap.z_sweep
            marker = np.full(len(zs), np.nan)
            if recs:  # the G measured last, at the stage z where it was measured
                marker[int(np.argmin(np.abs(zs - recs[-1].pose[2])))] = recs[-1].G_per_pixel
            self.sweep_plot.data = (zs / POSE_UNITS[2], np.asarray(G, float), marker)
