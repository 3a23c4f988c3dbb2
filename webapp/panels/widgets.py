"""Widget plumbing shared by the panels: checked values, guarded callbacks, echo-free writes.

Widgets the lab itself changes (the target pose after a clamp or a gizmo drag, the light level
after a step) are written back with an *echo* mark so their own callbacks ignore the write.
"""

from __future__ import annotations

import math
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import viser

from webapp.lab.commands import Command
from webapp.lab.state import LabState
from webapp.panels import notifications

_MISSING = object()


@dataclass(frozen=True)
class NumberRange:
    lo: float
    hi: float
    step: float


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


class Changes:
    """Remembers what a panel last showed, to send only what changed."""

    def __init__(self) -> None:
        self._shown: dict[str, Any] = {}

    def new(self, key: str, value: Any) -> bool:
        """True (and remembered) if ``value`` differs from what was shown under ``key``."""
        if key in self._shown and self._shown[key] == value:
            return False
        self._shown[key] = value
        return True


class Widgets:
    """Binds widgets to lab commands: every value is checked (refused or clamped, with a
    notification) before its command is posted, no callback raises into viser, and the
    server's own writes (:meth:`push`) are not taken for a user's change."""

    def __init__(self, server: viser.ViserServer, lab: LabState):
        self.server = server
        self._lab = lab
        self._echo: dict[int, Any] = {}
        self._last_good: dict[int, Any] = {}

    def post(self, command: Command | None) -> None:
        """Send ``command`` to the lab (None: nothing to send)."""
        if command is not None:
            self._lab.post(command)

    def button(self, h: viser.GuiButtonHandle, command: Callable[[], Command]) -> None:
        """Post ``command()`` on each click."""
        self.on_click(h, lambda _e: self.post(command()))

    def slider(
        self,
        gui: viser.GuiApi,
        label: str,
        rng: NumberRange,
        initial: float,
        command: Callable[[float], Command | None],
        hint: str | None = None,
    ) -> viser.GuiSliderHandle:
        initial = float(min(max(initial, rng.lo), rng.hi))
        h = gui.add_slider(label, min=rng.lo, max=rng.hi, step=rng.step, initial_value=initial, hint=hint)
        self.watch_number(h, rng, command)
        return h

    def watch_number(self, h, rng: NumberRange, command: Callable[[float], Command | None]) -> None:
        """Check every value of a numeric widget; post ``command(value)`` for accepted ones."""
        self._last_good[id(h)] = h.value

        def changed(event) -> None:
            value = event.target.value
            if self._is_echo(event.target, value):
                return
            good = self._accepted_number(event, value, rng)
            if good is not None:
                self.post(command(good))

        self.on_update(h, changed)

    def _accepted_number(self, event, value: Any, rng: NumberRange) -> float | None:
        """``value`` clamped into ``rng`` (None: refused, and the widget shows its last good value again)."""
        target = event.target
        label = target.label
        good, problem = checked_number(value, rng.lo, rng.hi)
        if good is None:
            previous = self._last_good[id(target)]
            notifications.notify(
                self.server, event.client, f"{label}: refused", f"{problem}; kept {previous:g}", "warning"
            )
            self.push(target, previous)
            return None
        if isinstance(target.value, int):
            good = float(round(good))
        if problem:
            notifications.notify(
                self.server, event.client, f"{label}: clamped", f"{problem}; using {good:g}", "warning"
            )
            self.push(target, type(target.value)(good))
        self._last_good[id(target)] = type(target.value)(good)
        return good

    def choice(self, h, options: tuple[str, ...], command: Callable[[str], Command]) -> None:
        """Post ``command(value)`` for a dropdown's values that are among ``options``; refuse others."""
        self._last_good[id(h)] = h.value
        label = h.label

        def changed(event) -> None:
            value = event.target.value
            if self._is_echo(event.target, value):
                return
            if value not in options:
                notifications.notify(
                    self.server,
                    event.client,
                    f"{label}: refused",
                    f"{value!r} is not one of {', '.join(options)}",
                    "warning",
                )
                self.push(event.target, self._last_good[id(event.target)])
                return
            self._last_good[id(event.target)] = value
            self.post(command(value))

        self.on_update(h, changed)

    def toggle(self, h, command: Callable[[bool], Command]) -> None:
        """Post ``command(value)`` for a checkbox the lab may also set (:meth:`push`)."""

        def changed(event) -> None:
            value = event.target.value
            if not self._is_echo(event.target, value):
                self.post(command(bool(value)))

        self.on_update(h, changed)

    def on_update(self, h, fn: Callable[[Any], None]) -> None:
        h.on_update(self._guard(fn))

    def on_click(self, h, fn: Callable[[Any], None], in_order: bool = True) -> None:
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

    def _guard(self, fn: Callable[[Any], None], in_order: bool = True):
        """Run ``fn(event)``; any error becomes a notification, never a traceback in the browser."""

        def run(event) -> None:
            try:
                fn(event)
            except Exception as exc:
                traceback.print_exc(file=sys.stderr)
                notifications.notify(
                    self.server, getattr(event, "client", None), "Not applied", f"{type(exc).__name__}: {exc}", "error"
                )

        if not in_order:
            return run  # thread pool: fine for slow, order-free work (downloads)

        async def ordered(event) -> None:  # on viser's event loop, in arrival order; never blocks
            run(event)

        return ordered
