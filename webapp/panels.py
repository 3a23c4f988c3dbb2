"""The GUI: controls, the status line, the three images and the uPlot plots.

Callbacks only validate a widget's value (clamp or refuse it, with a notification) and post a
command to the lab; the presenter thread calls :meth:`LabPanels.show` with each new snapshot.
Widgets the lab itself changes (the target pose after a clamp or a gizmo drag, the light level
after a step) are written back with an *echo* mark so their own callbacks ignore the write.
"""

from __future__ import annotations

import math
import sys
import time
import traceback
from dataclasses import dataclass
from html import escape
from typing import Any, Callable, Literal

import cv2
import numpy as np
import viser
from numpy.typing import NDArray

from core.servo.laws import Gains
from core.studies.scenarios import SCENARIOS
from core.units import POSE_UNITS
from webapp.lab import (
    LIGHT_RANGE,
    METHODS,
    NOISE_RANGE,
    SPEED_RANGE,
    ChoosePreset,
    ClearLightSteps,
    Command,
    LabSnapshot,
    LabState,
    LightStepNow,
    Pause,
    RandomStart,
    Reset,
    ScheduleLightStep,
    SetDesiredAxis,
    SetGains,
    SetLight,
    SetLightCompensation,
    SetMethod,
    SetNoise,
    SetSpeed,
    Start,
    StepOnce,
    axis_label,
    records_csv,
)

Level = Literal["info", "warning", "error"]
_COLOURS: dict[str, Any] = {"info": "blue", "warning": "yellow", "error": "red"}
_MISSING = object()


@dataclass(frozen=True)
class PanelLayout:
    control_width_px: int = 300
    images_width_px: int = 300
    plots_width_px: int = 340
    jpeg_quality: int = 75
    image_scale: float = 1.0
    """Size of the images sent to the browsers relative to the camera's (downloads stay full size)."""
    error_scale_grey: float = 100.0
    """The error image's fixed symmetric colour scale: -scale .. +scale grey levels."""
    plot_hz: float = 3.0
    """Plot refresh rate: each refresh redraws five uPlot charts in every browser."""
    plot_window: int = 400
    """Iterations shown by the rolling plots."""
    plot_height_px: int = 125


@dataclass(frozen=True)
class NumberRange:
    lo: float
    hi: float
    step: float


# Widget ranges (display units). The desired pose stays inside Table I of the paper.
POSE_RANGES = (NumberRange(-6000, 6000, 1), NumberRange(-6000, 6000, 1), NumberRange(-3000, 3000, 1),
               NumberRange(-10, 10, 0.01), NumberRange(-10, 10, 0.01), NumberRange(-20, 20, 0.01))
_MAX_GAIN = 1.0 / Gains().dt_s  # a step may remove at most the whole estimated error
GAIN_RANGES = {"lam": NumberRange(0, _MAX_GAIN, 0.5), "lam_z": NumberRange(0, _MAX_GAIN, 0.5),
               "mu": NumberRange(0, 1, 0.001)}
LIGHT = NumberRange(LIGHT_RANGE[0], LIGHT_RANGE[1], 0.01)
NOISE = NumberRange(NOISE_RANGE[0], NOISE_RANGE[1], 0.05)
SPEED = NumberRange(SPEED_RANGE[0], SPEED_RANGE[1], 1)
STEP_ITERATION = NumberRange(0, 100_000, 1)


def checked_number(value: Any, lo: float, hi: float) -> tuple[float | None, str]:
    """(value to use, problem): None if not a finite number, clamped into [lo, hi] otherwise."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        return None, f"{value!r} is not a number"
    if not math.isfinite(x):
        return None, f"{value!r} is not a finite number"
    if x < lo:
        return float(lo), f"{x:g} is below the minimum {lo:g}"
    if x > hi:
        return float(hi), f"{x:g} is above the maximum {hi:g}"
    return x, ""


# -- images -----------------------------------------------------------------------------------
def _diverging_lut() -> NDArray[np.uint8]:
    """256 RGB colours: blue (negative) - light grey (zero) - red (positive)."""
    anchors = np.array([[40, 70, 190], [120, 160, 235], [235, 235, 235], [240, 140, 110], [180, 20, 35]], float)
    t = np.linspace(0.0, 1.0, 256)
    xp = np.linspace(0.0, 1.0, len(anchors))
    return np.stack([np.interp(t, xp, anchors[:, c]) for c in range(3)], axis=1).round().astype(np.uint8)


ERROR_LUT = _diverging_lut()
_ERROR_LUT_BGR = np.ascontiguousarray(ERROR_LUT[:, ::-1].reshape(256, 1, 3))


def grey_rgb(image: NDArray) -> NDArray[np.uint8]:
    g = np.clip(np.rint(image), 0, 255).astype(np.uint8) if image.dtype != np.uint8 else image
    return cv2.cvtColor(g, cv2.COLOR_GRAY2RGB)


def error_legend(width: int, scale: float, height: int = 64) -> NDArray[np.uint8]:
    """A colour bar with its scale (grey levels), to stack under the error image."""
    strip = np.full((height, width, 3), 255, np.uint8)
    x0, x1 = 70, width - 70
    idx = np.linspace(0, 255, max(x1 - x0, 2)).round().astype(np.intp)
    strip[8:30, x0:x1] = ERROR_LUT[idx][None, :, :]
    font, fs, ink = cv2.FONT_HERSHEY_SIMPLEX, 0.9, (30, 30, 30)
    for text, x in ((f"-{scale:g}", x0), ("0", (x0 + x1) // 2), (f"+{scale:g}", x1)):
        (tw, _), _ = cv2.getTextSize(text, font, fs, 2)
        cv2.putText(strip, text, (x - tw // 2, 58), font, fs, ink, 2, cv2.LINE_AA)
    cv2.putText(strip, "I-I*", (4, 28), font, fs, ink, 2, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize("grey", font, fs, 2)
    cv2.putText(strip, "grey", (width - tw - 4, 28), font, fs, ink, 2, cv2.LINE_AA)
    return strip


def error_rgb(error: NDArray[np.float32], scale: float) -> NDArray[np.uint8]:
    """I - I* through the diverging map with the fixed symmetric scale [-scale, +scale]."""
    scaled = np.asarray(error, np.float32) * np.float32(127.5 / scale) + np.float32(127.5)
    np.clip(scaled, 0, 255, out=scaled)
    idx = scaled.astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(idx, _ERROR_LUT_BGR), cv2.COLOR_BGR2RGB)


def images_png(snap: LabSnapshot, scale: float) -> bytes:
    """The live, desired and error images side by side, titled, as one PNG."""
    h, w = snap.desired_image.shape
    live = grey_rgb(snap.live_image) if snap.live_image is not None else np.zeros((h, w, 3), np.uint8)
    err = error_rgb(snap.error_image, scale) if snap.error_image is not None else np.zeros((h, w, 3), np.uint8)
    legend = error_legend(w, scale)
    pad = np.full_like(legend, 255)
    cols = [np.vstack([live, pad]), np.vstack([grey_rgb(snap.desired_image), pad]), np.vstack([err, legend])]
    titles = (f"I (iteration {snap.iteration})", "I* (desired)",
              "I - I* (light-compensated)" if snap.config.light_compensation else "I - I* (raw)")
    framed = []
    for img, title in zip(cols, titles):
        band = np.full((28, w, 3), 255, np.uint8)
        cv2.putText(band, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
        framed.append(np.vstack([band, img]))
    ok, data = cv2.imencode(".png", cv2.cvtColor(np.hstack(framed), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


# -- notifications ----------------------------------------------------------------------------
def notify(server: viser.ViserServer, client: viser.ClientHandle | None, title: str, body: str,
           level: Level = "info") -> None:
    """Tell one browser (or every browser when ``client`` is None)."""
    targets = [client] if client is not None else list(server.get_clients().values())
    for c in targets:
        try:
            c.add_notification(title, body, auto_close_seconds=8.0 if level != "info" else 5.0,
                               color=_COLOURS[level])
        except Exception:  # a browser that just left
            pass


# -- plots ------------------------------------------------------------------------------------
_XYZ = ("#d62728", "#2ca02c", "#1f77b4")


LOG_ERROR_FLOOR = np.array([1e-4] * 3 + [1e-6] * 3)
"""Least |pose error| the log plot shows (µm, °): a tenth of the stage's 1 nm step and below its
1 µrad (6e-5°); the records' rounding gives exact zeros, which a log axis cannot show."""


def _six_series(unit_t: str, unit_r: str, names: tuple[str, ...]) -> tuple[dict, ...]:
    out: list[dict] = [{"label": "iteration"}]
    for i, n in enumerate(names):
        rot = i >= 3
        out.append({"label": f"{n} ({unit_r if rot else unit_t})", "stroke": _XYZ[i % 3], "width": 1.5,
                    "scale": "r" if rot else "t", **({"dash": (6, 3)} if rot else {})})
    return tuple(out)


def _two_axes(label_t: str, label_r: str) -> tuple[dict, ...]:
    return ({"label": "iteration"}, {"scale": "t", "label": label_t, "size": 55},
            {"scale": "r", "label": label_r, "side": 1, "grid": {"show": False}, "size": 45})


def _empty(n: int) -> tuple[NDArray[np.float64], ...]:
    """One blank point: viser's uPlot keeps the x range relative to the data, and an empty
    x array would poison that range with NaN for good. uPlot skips NaN when auto-ranging."""
    return (np.zeros(1), *(np.full(1, np.nan) for _ in range(n - 1)))


class LabPanels:
    """Every GUI widget, their callbacks and their refresh from snapshots."""

    def __init__(self, server: viser.ViserServer, lab: LabState, layout: PanelLayout = PanelLayout()):
        self.server, self.lab, self.layout = server, lab, layout
        self._echo: dict[int, Any] = {}
        self._last_good: dict[int, Any] = {}
        self._shown: dict[str, Any] = {}
        self._last_plot = 0.0
        self._last_notice = 0
        self.pending = False
        """True while a throttled refresh (the plots) still has to be shown."""
        snap = lab.snapshot()
        gui = server.gui
        gui.set_panel_label("hvslab · hybrid defocus visual servoing")
        gui.main_panel.dock_left()
        gui.main_panel.set_width(layout.control_width_px)
        self._build_controls(gui, snap)
        self.images_panel = gui.add_panel()
        with self.images_panel.add_tab("Microscope", viser.Icon.MICROSCOPE):
            self._build_images(gui, snap)
        self.images_panel.dock_right()
        self.images_panel.set_width(layout.images_width_px)
        self.plots_panel = gui.add_panel()
        with self.plots_panel.add_tab("Plots", viser.Icon.CHART_LINE):
            self._build_plots(gui, snap)
        self.plots_panel.dock_right()
        self.plots_panel.set_width(layout.plots_width_px)

    # -- building -----------------------------------------------------------------------------
    def _build_controls(self, gui: viser.GuiApi, snap: LabSnapshot) -> None:
        self.status = gui.add_html(self._status_text(snap))
        self.start_button = gui.add_button("Start", icon=viser.Icon.PLAYER_PLAY, color="green")
        self.pause_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
        self.step_button = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
        self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
        for b, cmd in ((self.start_button, Start), (self.pause_button, Pause), (self.step_button, StepOnce),
                       (self.reset_button, Reset)):
            self._on_click(b, lambda _e, cmd=cmd: self.lab.post(cmd()))

        cfg = snap.config
        with gui.add_folder("Trial"):
            self.method = gui.add_dropdown("Method", METHODS, initial_value=cfg.method,
                                           hint="Hybrid (eqs. 27-28) or the intensity-only law of [10]; re-arms the trial")
            self._on_choice(self.method, METHODS, lambda v: SetMethod(v))
            names = tuple(SCENARIOS)
            self.preset = gui.add_dropdown("Start preset", names,
                                           initial_value=cfg.scenario if cfg.scenario in names else names[0],
                                           hint="; ".join(f"{s.name}: {s.description}" for s in SCENARIOS.values()))
            self._on_choice(self.preset, names, lambda v: ChoosePreset(v))
            self.random_start = gui.add_button("Random start", icon=viser.Icon.DICE_5)
            self._on_click(self.random_start, lambda _e: self.lab.post(RandomStart()))
            self.noise = self._slider(gui, "Sensor noise", NOISE, snap.noise, lambda v: SetNoise(v),
                                      hint="1 = the camera's data sheet, 0 = noiseless")
            speed = snap.iterations_per_s
            self.speed = self._slider(gui, "Speed cap (it/s)", SPEED, speed if speed is not None else 25.0,
                                      lambda v: None if self.as_fast.value else SetSpeed(v))
            self.as_fast = gui.add_checkbox("As fast as possible", speed is None)
            self._on_update(self.as_fast, lambda e: self.lab.post(
                SetSpeed(None if bool(e.target.value) else float(self.speed.value))))

        with gui.add_folder("Gains"):
            g = snap.gains
            self.lam = self._slider(gui, "λ", GAIN_RANGES["lam"], g.lam, lambda v: SetGains(lam=v),
                                    hint="gain of eq. 5 (1/s)")
            self.lam_z = self._slider(gui, "λ_z", GAIN_RANGES["lam_z"], g.lam_z, lambda v: SetGains(lam_z=v),
                                      hint="gain of eq. 28 (1/s)")
            self.mu = self._slider(gui, "μ", GAIN_RANGES["mu"], g.mu, lambda v: SetGains(mu=v),
                                   hint="Levenberg-Marquardt damping of eq. 5")

        with gui.add_folder("Target pose (desired)"):
            shown = np.asarray(snap.desired_pose) / POSE_UNITS
            self.desired = [self._slider(gui, axis_label(i), POSE_RANGES[i], float(shown[i]),
                                         lambda v, i=i: SetDesiredAxis(i, float(v * POSE_UNITS[i])))
                            for i in range(6)]

        with gui.add_folder("Lighting"):
            self.light = self._slider(gui, "Light level", LIGHT, snap.light_level, lambda v: SetLight(v))
            self.step_level = self._slider(gui, "Step to level", LIGHT, 1.5, lambda v: None)
            self.light_step_now = gui.add_button("Light step now", icon=viser.Icon.BULB)
            self._on_click(self.light_step_now, lambda _e: self.lab.post(LightStepNow(float(self.step_level.value))))
            self.step_iteration = gui.add_number("Step at iteration", 8, min=int(STEP_ITERATION.lo),
                                                 max=int(STEP_ITERATION.hi), step=1)
            self._watch_number(self.step_iteration, STEP_ITERATION, lambda v: None)
            self.schedule_step = gui.add_button("Schedule step", icon=viser.Icon.CLOCK)
            self._on_click(self.schedule_step, lambda _e: self.lab.post(
                ScheduleLightStep(int(self.step_iteration.value), float(self.step_level.value))))
            self.clear_steps = gui.add_button("Clear steps", icon=viser.Icon.X)
            self._on_click(self.clear_steps, lambda _e: self.lab.post(ClearLightSteps()))
            self.compensation = gui.add_checkbox(
                "Light compensation", cfg.light_compensation,
                hint="On: I and G rescaled by the mean grey ratio (beyond the paper). Off: the paper's raw "
                     "e_I = I - I* and e_G = G - G* (eqs. 6, 18), which a light step biases. Re-arms the trial")
            self._on_update(self.compensation, self._compensation_changed)

        with gui.add_folder("Records"):
            self.download_csv = gui.add_button("Download CSV", icon=viser.Icon.FILE_SPREADSHEET)
            self._on_click(self.download_csv, self._send_csv, in_order=False)
            self.save_images = gui.add_button("Save images (PNG)", icon=viser.Icon.PHOTO_DOWN)
            self._on_click(self.save_images, self._send_png, in_order=False)
            folder = self.lab.settings.records_dir
            self.records_note = gui.add_markdown(
                f"Every trial is also saved as it runs, in `{folder}` on the server (one CSV and one JSON per trial)."
                if folder is not None else "This lab keeps its trials in memory only: download them here "
                "(`hvslab serve` saves them as they run unless started with `--no-records`).")

    def _build_images(self, gui: viser.GuiApi, snap: LabSnapshot) -> None:
        q = self.layout.jpeg_quality
        h, w = snap.desired_image.shape
        blank = np.zeros((h, w, 3), np.uint8)
        self.live_view = gui.add_image(self._view(blank if snap.live_image is None else grey_rgb(snap.live_image)),
                                       label="Microscope image I", format="jpeg", jpeg_quality=q)
        self.desired_view = gui.add_image(self._view(grey_rgb(snap.desired_image)), label="Desired image I*",
                                          format="jpeg", jpeg_quality=q)
        self._legend = error_legend(w, self.layout.error_scale_grey)
        self.error_view = gui.add_image(self._view(np.vstack([blank, self._legend])),
                                        label=f"Error I − I* (±{self.layout.error_scale_grey:g} grey; light-compensated unless that is off)",
                                        format="jpeg", jpeg_quality=q)

    def _build_plots(self, gui: viser.GuiApi, snap: LabSnapshot) -> None:
        h = self.layout.plot_height_px
        x_lin = {"x": {"time": False}}
        quiet = {"show": False}
        gui.add_markdown("<span style='color:#d62728'>■</span> x  <span style='color:#2ca02c'>■</span> y  "
                         "<span style='color:#1f77b4'>■</span> z — solid: translation (left axis), "
                         "dashed: rotation about it (right axis)")
        self.velocity_plot = gui.add_uplot(
            _empty(7), _six_series("µm/s", "°/s", ("vx", "vy", "vz", "wx", "wy", "wz")),
            title="Stage velocities (Fig. 4a)", scales={**x_lin, "t": {"auto": True}, "r": {"auto": True}},
            axes=_two_axes("µm/s", "°/s"), legend=quiet, height=h)
        self.error_plot = gui.add_uplot(
            _empty(7), _six_series("µm", "°", ("x", "y", "z", "rx", "ry", "rz")),
            title="Pose error (Fig. 4b)", scales={**x_lin, "t": {"auto": True}, "r": {"auto": True}},
            axes=_two_axes("µm", "°"), legend=quiet, height=h)
        log = {"distr": 3, "log": 10}
        self.log_error_plot = gui.add_uplot(
            _empty(7), _six_series("µm", "°", ("|x|", "|y|", "|z|", "|rx|", "|ry|", "|rz|")),
            title="|Pose error|, log: the convergence", scales={**x_lin, "t": log, "r": log},
            axes=_two_axes("|µm|", "|°|"), legend=quiet, height=h)
        self.feature_plot = gui.add_uplot(
            _empty(3), ({"label": "iteration"},
                        {"label": "e_I/px (grey²)", "stroke": "#9467bd", "width": 1.5, "scale": "eI"},
                        {"label": "e_G/px (grey²/px²)", "stroke": "#ff7f0e", "width": 1.5, "scale": "eG"}),
            title="e_I and e_G per pixel (Fig. 4c, log)",
            scales={**x_lin, "eI": {"distr": 3, "log": 10}, "eG": {"distr": 3, "log": 10}},
            axes=({"label": "iteration"}, {"scale": "eI", "label": "e_I/px", "size": 55},
                  {"scale": "eG", "label": "e_G/px", "side": 1, "grid": {"show": False}, "size": 50}),
            legend={"live": False}, height=h)
        self.light_plot = gui.add_uplot(
            _empty(2), ({"label": "iteration"}, {"label": "light level", "stroke": "#bcbd22", "width": 2}),
            title="Light level", scales=x_lin,
            axes=({"label": "iteration"}, {"size": 45}), legend=quiet, height=max(90, h - 25))
        self.sweep_plot = gui.add_uplot(
            _empty(3), ({"label": "stage z (µm)"},
                        {"label": "G/px at z", "stroke": "#17becf", "width": 1.5},
                        {"label": "G/px now", "stroke": "#d62728", "width": 0, "auto": False,
                         "points": {"show": True, "size": 10, "space": 0, "fill": "#d62728"}}),
            title="G vs z (Fig. 3), marker at the current z", scales={**x_lin, "y": {"distr": 3, "log": 10}},
            axes=({"label": "stage z (µm)"}, {"label": "G/px", "size": 50}), legend={"live": False},
            height=h)

    # -- widgets with validation --------------------------------------------------------------
    def _slider(self, gui: viser.GuiApi, label: str, rng: NumberRange, initial: float,
                command: Callable[[float], Command | None], hint: str | None = None) -> viser.GuiSliderHandle:
        initial = float(min(max(initial, rng.lo), rng.hi))
        h = gui.add_slider(label, min=rng.lo, max=rng.hi, step=rng.step, initial_value=initial, hint=hint)
        self._watch_number(h, rng, command)
        return h

    def _watch_number(self, h, rng: NumberRange, command: Callable[[float], Command | None]) -> None:
        """Validate every value of a numeric widget; post ``command(value)`` for accepted ones."""
        self._last_good[id(h)] = h.value
        label = h.label

        def changed(event) -> None:
            target = event.target
            value = target.value
            if self._is_echo(target, value):
                return
            good, problem = checked_number(value, rng.lo, rng.hi)
            if good is None:
                previous = self._last_good[id(target)]
                notify(self.server, event.client, f"{label}: refused", f"{problem}; kept {previous:g}", "warning")
                self.push(target, previous)
                return
            if isinstance(target.value, int):
                good = float(round(good))
            if problem:
                notify(self.server, event.client, f"{label}: clamped", f"{problem}; using {good:g}", "warning")
                self.push(target, type(target.value)(good))
            self._last_good[id(target)] = type(target.value)(good)
            cmd = command(good)
            if cmd is not None:
                self.lab.post(cmd)

        self._on_update(h, changed)

    def _on_choice(self, h, options: tuple[str, ...], command: Callable[[str], Command]) -> None:
        self._last_good[id(h)] = h.value
        label = h.label

        def changed(event) -> None:
            value = event.target.value
            if self._is_echo(event.target, value):
                return
            if value not in options:
                notify(self.server, event.client, f"{label}: refused",
                       f"{value!r} is not one of {', '.join(options)}", "warning")
                self.push(event.target, self._last_good[id(event.target)])
                return
            self._last_good[id(event.target)] = value
            self.lab.post(command(value))

        self._on_update(h, changed)

    def _compensation_changed(self, event) -> None:
        value = event.target.value
        if not self._is_echo(event.target, value):
            self.lab.post(SetLightCompensation(bool(value)))

    def _guard(self, fn: Callable[[Any], None], in_order: bool = True):
        """Run ``fn(event)``; any error becomes a notification, never a traceback in the browser."""

        def run(event) -> None:
            try:
                fn(event)
            except Exception as exc:
                traceback.print_exc(file=sys.stderr)
                notify(self.server, getattr(event, "client", None), "Not applied", f"{type(exc).__name__}: {exc}",
                       "error")

        if not in_order:
            return run  # thread pool: fine for slow, order-free work (downloads)

        async def ordered(event) -> None:  # on viser's event loop, in arrival order; never blocks
            run(event)

        return ordered

    def _on_update(self, h, fn: Callable[[Any], None]) -> None:
        h.on_update(self._guard(fn))

    def _on_click(self, h, fn: Callable[[Any], None], in_order: bool = True) -> None:
        h.on_click(self._guard(fn, in_order))

    def push(self, h, value: Any) -> None:
        """Set a widget from the server side without its callback acting on it."""
        if h.value == value:
            return
        self._echo[id(h)] = value
        self._last_good[id(h)] = value
        h.value = value

    def _is_echo(self, h, value: Any) -> bool:
        return self._echo.pop(id(h), _MISSING) == value

    # -- downloads ----------------------------------------------------------------------------
    def _send(self, event, name: str, data: bytes) -> None:
        clients = [event.client] if event.client is not None else list(self.server.get_clients().values())
        for c in clients:
            c.send_file_download(name, data, save_immediately=True)

    def _send_csv(self, event) -> None:
        snap = self.lab.snapshot()
        name = f"hvslab-trial{snap.trial_id}-{snap.config.scenario}-{snap.config.method}.csv"
        self._send(event, name, records_csv(snap.records).encode())

    def _send_png(self, event) -> None:
        snap = self.lab.snapshot()
        self._send(event, f"hvslab-trial{snap.trial_id}-iter{snap.iteration}.png",
                   images_png(snap, self.layout.error_scale_grey))

    # -- refresh (presenter thread) -----------------------------------------------------------
    def show(self, snap: LabSnapshot, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._show_notices(snap)
        text = self._status_text(snap)
        if text != self._shown.get("status"):
            self._shown["status"] = text
            self.status.content = text
        self._show_images(snap)
        self._sync_widgets(snap)
        key = (snap.trial_id, snap.iteration, snap.z_sweep is not None)
        self.pending = False
        if key != self._shown.get("plots"):
            if now - self._last_plot >= 1.0 / self.layout.plot_hz:
                self._shown["plots"] = key
                self._last_plot = now
                self._show_plots(snap)
            else:
                self.pending = True  # throttled: the presenter comes back even without a new snapshot

    def _show_notices(self, snap: LabSnapshot) -> None:
        for n in snap.notices:
            if n.seq > self._last_notice:
                self._last_notice = n.seq
                notify(self.server, None, n.title, n.body, n.level)

    def _view(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """An image as the browsers get it (resized by ``image_scale``)."""
        k = self.layout.image_scale
        if k == 1.0:
            return rgb
        h, w = rgb.shape[:2]
        return cv2.resize(rgb, (max(1, round(w * k)), max(1, round(h * k))), interpolation=cv2.INTER_AREA)

    def _show_images(self, snap: LabSnapshot) -> None:
        if snap.live_image is not None and snap.live_image is not self._shown.get("live"):
            self._shown["live"] = snap.live_image
            self.live_view.image = self._view(grey_rgb(snap.live_image))
            if snap.error_image is not None:
                self.error_view.image = self._view(np.vstack([error_rgb(snap.error_image, self.layout.error_scale_grey),
                                                              self._legend]))
        if snap.desired_image is not self._shown.get("desired"):
            self._shown["desired"] = snap.desired_image
            self.desired_view.image = self._view(grey_rgb(snap.desired_image))

    def _sync_widgets(self, snap: LabSnapshot) -> None:
        if snap.desired_version != self._shown.get("desired_version"):
            self._shown["desired_version"] = snap.desired_version
            if snap.desired_origin != "slider":
                shown = np.asarray(snap.desired_pose) / POSE_UNITS
                for h, v in zip(self.desired, shown):
                    self.push(h, float(v))
        if snap.light_version != self._shown.get("light_version"):
            self._shown["light_version"] = snap.light_version
            self.push(self.light, float(snap.light_level))
        if snap.config.method != self._shown.get("method"):
            self._shown["method"] = snap.config.method
            self.push(self.method, snap.config.method)
        if snap.config.light_compensation != self._shown.get("compensation"):
            self._shown["compensation"] = snap.config.light_compensation
            self.push(self.compensation, snap.config.light_compensation)

    def _show_plots(self, snap: LabSnapshot) -> None:
        recs = snap.records[-self.layout.plot_window:]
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

    @staticmethod
    def _status_text(snap: LabSnapshot) -> str:
        """The status line as HTML (cheaper for the browser than re-rendering markdown 30 times a second)."""
        if snap.busy:
            state = f"busy: {snap.busy}"
        elif snap.running:
            state = "running"
        elif snap.done:
            state = "stopped"
        elif snap.iteration == 0:
            state = "ready (press Start)"
        else:
            state = "paused"
        if snap.done:
            verdict = "<b>converged</b>" if snap.converged else "<b style='color:#c92a2a'>not converged</b>"
            stop = f"{verdict}: {escape(snap.stop_reason or '')}"
        elif snap.refining_since is not None:
            stop = (f"refining since iteration {snap.refining_since}: the stop rule holds, "
                    f"averaging the noise at a lower gain")
        else:
            stop = "not converged yet"
        speed = "max" if snap.iterations_per_s is None else f"{snap.iterations_per_s:g}"
        lines = [f"<strong>Iteration {snap.iteration}</strong> · {state} · {snap.loop_rate_hz:.1f} it/s (cap {speed})",
                 stop,
                 f"{escape(snap.config.scenario)} · {snap.config.method} · light {snap.light_level:.2f}"
                 f"{'' if snap.config.light_compensation else ' (raw errors)'} · noise {snap.noise:g}"]
        if snap.records:
            r = snap.records[-1]
            e = r.error_um_deg
            lines.append(f"error x {e[0]:.2f} y {e[1]:.2f} z {e[2]:.2f} µm · "
                         f"rx {e[3]:.3f} ry {e[4]:.3f} rz {e[5]:.3f} °")
            residual = "" if snap.residual_ratio is None else f" ({snap.residual_ratio:.2f}× the noise)"
            lines.append(f"e_I/px {r.eI_per_pixel:.4g}{residual} · e_G/px {r.eG_per_pixel:.3g} · σ {r.sigma_px:.2f} px"
                         f" · z from {escape(snap.z_source)}"
                         + (" · x, y from coarse registration" if snap.xy_source == "coarse registration" else ""))
        if snap.light_schedule:
            lines.append("light steps: " + ", ".join(f"{lv:g} at {it}" for it, lv in snap.light_schedule))
        return ("<div style='font-size:0.82rem;line-height:1.35;padding:0 0.75rem 0.5rem'>"
                + "<br>".join(lines) + "</div>")
