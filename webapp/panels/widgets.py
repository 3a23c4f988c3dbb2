"""Widget plumbing shared by the panels: typed numbers, checked choices, guarded callbacks,
echo-free writes, and widgets that show the lab's state once their own change was applied.

Widgets the lab itself changes (the target pose after a clamp or a gizmo drag, the light level
after a step) are written back with an *echo* mark so their own callbacks ignore the write.
"""

from __future__ import annotations

import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

import viser

from webapp.lab.commands import Command
from webapp.lab.snapshot import LabSnapshot
from webapp.lab.state import LabState
from webapp.panels import notifications
from webapp.panels.number_box import NumberBox, NumberRange, TypedBox, number_text

_MISSING = object()
B = TypeVar("B", bound=TypedBox)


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
    """Binds widgets to lab commands: every value is checked (refused, with a notification)
    before its command is posted, no callback raises into viser, and the
    server's own writes (:meth:`push`) are not taken for a user's change."""

    def __init__(self, server: viser.ViserServer, lab: LabState):
        self.server = server
        self._lab = lab
        self._echo: dict[int, Any] = {}
        self._last_good: dict[int, Any] = {}
        self._tickets: dict[int, int] = {}
        self._seen: dict[int, Any] = {}
        """Per handle, the value its callback last saw or the server last wrote."""
        self._boxes: list[TypedBox] = []
        self.lock = threading.RLock()
        """Held by a widget's callback (viser's event loop) and by the presenter thread while it
        shows the lab's state in the widgets, so the presenter never writes a widget between a
        user's change reaching the handle and that change's callback reading it (the write would
        be taken for the echo)."""

    def post(self, command: Command | None, owner: object = None) -> None:
        """Send ``command`` to the lab (None: nothing to send); ``owner`` is the widget that asked."""
        if command is not None:
            ticket = self._lab.post(command)
            if owner is not None:
                self._tickets[id(owner)] = ticket

    def settled(self, owner: object, snap: LabSnapshot) -> bool:
        """True once ``snap`` shows the lab after the last command ``owner`` posted."""
        return snap.commands_applied >= self._tickets.get(id(owner), 0)

    def follow(self, h, value: Any, snap: LabSnapshot) -> None:
        """Show the lab's ``value`` in a dropdown or checkbox, unless a change made there is still
        on its way to the lab (a refused one is then undone here)."""
        if self.settled(h, snap) and not self.in_flight(h) and h.value != value:
            self.push(h, value)

    def in_flight(self, h) -> bool:
        """True while a change of ``h`` has not reached its callback yet: the handle holds a value
        the callback has not seen (viser sets the value, then schedules the callback)."""
        return id(h) in self._seen and h.value != self._seen[id(h)]

    def button(self, h: viser.GuiButtonHandle, command: Callable[[], Command]) -> None:
        """Post ``command()`` on each click."""
        self.on_click(h, lambda _e: self.post(command()))

    def number(
        self,
        gui: viser.GuiApi,
        label: str,
        rng: NumberRange,
        initial: float,
        command: Callable[[float], Command | None],
        hint: str | None = None,
        integer: bool = False,
    ) -> NumberBox:
        """A box for a typed number in ``rng`` (:class:`~webapp.panels.number_box.NumberBox`)."""
        initial = float(min(max(initial, rng.lo), rng.hi))
        return self.text_box(
            gui, label, number_text(initial), hint, lambda h: NumberBox(self, h, rng, initial, command, integer)
        )

    def text_box(
        self, gui: viser.GuiApi, label: str, text: str, hint: str | None, box: Callable[[viser.GuiTextHandle], B]
    ) -> B:
        """A text box showing ``text``, made a typed box (:class:`~webapp.panels.number_box.TypedBox`)
        by ``box``: its text applies after a pause in typing, or at once on Enter."""
        form = gui.add_form(None)  # no header: Enter in the box submits it, so the typed text applies at once
        with form:
            made = box(gui.add_text(label, text, hint=hint))
        form.on_submit(self.guard(lambda _event: made.commit()))  # after the box's keystrokes, in order
        self._boxes.append(made)
        return made

    def flush(self) -> None:
        """Apply every box's typed text now (on viser's event loop), as a pause in typing would."""
        for box in self._boxes:
            box.commit()

    def choice(self, h, options: tuple[str, ...], command: Callable[[str], Command]) -> None:
        """Post ``command(value)`` for a dropdown's values that are among ``options``; refuse others."""
        self._last_good[id(h)] = h.value
        label = h.label

        def changed(event) -> None:
            value = event.target.value
            if self.is_echo(event.target, value):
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
            self.post(command(value), owner=event.target)

        self.on_update(h, changed)

    def toggle(self, h, command: Callable[[bool], Command]) -> None:
        """Post ``command(value)`` for a checkbox the lab may also set (:meth:`push`)."""

        def changed(event) -> None:
            value = event.target.value
            if not self.is_echo(event.target, value):
                self.post(command(bool(value)), owner=event.target)

        self.on_update(h, changed)

    def on_update(self, h, fn: Callable[[Any], None]) -> None:
        self._seen[id(h)] = h.value

        def seen(event) -> None:
            with self.lock:
                self._seen[id(event.target)] = event.target.value
                fn(event)

        h.on_update(self.guard(seen))

    def on_click(self, h, fn: Callable[[Any], None], in_order: bool = True) -> None:
        h.on_click(self.guard(fn, in_order))

    def upload(self, h, command: Callable[[str, bytes], Command], refused: str) -> None:
        """An upload button whose file (name, bytes) makes a command; a ValueError from
        ``command`` is one notification titled ``refused`` and nothing is posted."""

        def uploaded(event) -> None:
            upload = event.target.value
            if not upload.name and not upload.content:
                return
            try:
                cmd = command(upload.name or "the file", upload.content)
            except ValueError as exc:
                notifications.notify(self.server, event.client, refused, str(exc), "warning")
                return
            self.post(cmd)

        h.on_upload(self.guard(uploaded))

    def push(self, h, value: Any) -> None:
        """Set a widget from the server side without its callback acting on it."""
        if h.value == value:
            return
        self._echo[id(h)] = value
        self._last_good[id(h)] = value
        self._seen[id(h)] = value
        h.value = value

    def is_echo(self, h, value: Any) -> bool:
        return self._echo.pop(id(h), _MISSING) == value

    def guard(self, fn: Callable[[Any], None], in_order: bool = True):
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
