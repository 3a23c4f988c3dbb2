"""A value the user types (a number, a die size): a text box applied once, after a pause in
typing, exactly as typed.

viser's number and slider boxes send every keystroke ("0.5" arrives as 0, then 0.5; "abc" never
arrives), so a box that applies what it receives applies values nobody meant. A text box sends
the raw text instead; :class:`TypedBox` waits until the typing has paused for ``settle_s``, or
the user pressed Enter (each box sits in a form of its own, which Enter submits:
:meth:`~webapp.panels.widgets.Widgets.text_box`), and applies the text once: a valid value (for
:class:`NumberBox`, a number in range) is posted as it was typed; anything else is refused with
one notification, and the box shows the value in force again.
"""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import viser

from webapp.lab.commands import Command
from webapp.lab.snapshot import LabSnapshot
from webapp.panels import notifications

SETTLE_S = 0.6
"""Pause in typing after which a typed number applies."""

T = TypeVar("T")


@dataclass(frozen=True)
class NumberRange:
    lo: float
    hi: float
    step: float


class Host(Protocol):
    """What a box needs of :class:`~webapp.panels.widgets.Widgets`."""

    server: viser.ViserServer
    lock: threading.RLock

    def on_update(self, h, fn: Callable[[Any], None]) -> None: ...
    def is_echo(self, h, value: Any) -> bool: ...
    def push(self, h, value: Any) -> None: ...
    def post(self, command: Command | None, owner: object = None) -> None: ...
    def settled(self, owner: object, snap: LabSnapshot) -> bool: ...

    def in_flight(self, h) -> bool: ...


def number_text(value: float) -> str:
    """How a box shows a value the lab set: up to 8 significant digits, no float noise."""
    return f"{value:.8g}"


def parsed_number(text: Any, lo: float, hi: float, integer: bool = False) -> tuple[float | None, str]:
    """(the number ``text`` says, "") if it is a finite number in [lo, hi] (a whole one if
    ``integer``); (None, why not) otherwise."""
    try:
        x = float(str(text).strip())
    except ValueError:
        return None, f"{str(text)!r} is not a number"
    if not math.isfinite(x):
        return None, f"{str(text)!r} is not a finite number"
    if integer and not x.is_integer():
        return None, f"{str(text)!r} is not a whole number"
    if not lo <= x <= hi:
        return None, f"{x:g} is outside [{lo:g}, {hi:g}]"
    return x, ""


class TypedBox(Generic[T]):
    """A text box holding a ``T`` typed as text: ``parse(text)`` gives (the value, "") or (None,
    why not), ``shown(value)`` the text of a value; ``command(value)`` is posted for each value applied.

    ``value`` is the value in force (typed and accepted, or shown by the lab). Assigning it types
    its text in the box, as a user would (it applies after the pause, or at :meth:`commit`: Enter).
    """

    def __init__(
        self,
        widgets: Host,
        handle: viser.GuiTextHandle,
        initial: T,
        parse: Callable[[str], tuple[T | None, str]],
        shown: Callable[[T], str],
        command: Callable[[T], Command | None],
        settle_s: float = SETTLE_S,
    ):
        self.handle: Any = handle  # viser types its value as read-only; assigning it is its public API
        self.settle_s = settle_s
        self._widgets, self._parse, self._shown, self._command = widgets, parse, shown, command
        self.in_force = initial
        self._typed: str | None = None
        self._client: viser.ClientHandle | None = None
        self._timer: asyncio.TimerHandle | None = None
        widgets.on_update(handle, self._changed)

    # -- read like a widget ---------------------------------------------------------------------
    @property
    def value(self) -> Any:
        return self.in_force

    @value.setter
    def value(self, value: Any) -> None:
        self.handle.value = value if isinstance(value, str) else self._shown(value)

    @property
    def text(self) -> str:
        return self.handle.value

    @property
    def label(self) -> str:
        return self.handle.label

    @property
    def visible(self) -> bool:
        return self.handle.visible

    @property
    def pending(self) -> bool:
        """True while typed text waits to be applied."""
        return self._typed is not None

    # -- typing (on viser's event loop) -----------------------------------------------------------
    def _changed(self, event) -> None:
        text = event.target.value
        if self._widgets.is_echo(self.handle, text):
            return
        self._typed, self._client = text, event.client
        if self._timer is not None:
            self._timer.cancel()
        self._timer = asyncio.get_running_loop().call_later(self.settle_s, self.commit)

    def commit(self) -> None:
        """Apply the typed text now (if any): post its value, or refuse it and show the value in force."""
        with self._widgets.lock:
            self._commit()

    def _commit(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        text, self._typed = self._typed, None
        if text is None:
            return
        x, problem = self._parse(text)
        if x is None:
            kept = self._shown(self.in_force)
            notifications.notify(
                self._widgets.server, self._client, f"{self.label}: refused", f"{problem}; kept {kept}", "warning"
            )
            self._widgets.push(self.handle, kept)
            return
        self.in_force = x
        self._widgets.post(self._command(x), owner=self)


class NumberBox(TypedBox[float]):
    """A text box holding a number in ``rng`` (:class:`TypedBox`)."""

    def __init__(
        self,
        widgets: Host,
        handle: viser.GuiTextHandle,
        rng: NumberRange,
        initial: float,
        command: Callable[[float], Command | None],
        integer: bool = False,
        settle_s: float = SETTLE_S,
    ):
        self.rng, self.integer = rng, integer
        super().__init__(widgets, handle, self._kind(initial), self._parsed, number_text, command, settle_s)

    def _kind(self, x: float) -> float:
        """A whole box's value is an int."""
        return int(x) if self.integer else float(x)

    def _parsed(self, text: str) -> tuple[float | None, str]:
        x, problem = parsed_number(text, self.rng.lo, self.rng.hi, self.integer)
        return (None, problem) if x is None else (self._kind(x), "")

    @property
    def min(self) -> float:
        return self.rng.lo

    @property
    def max(self) -> float:
        return self.rng.hi

    # -- following the lab (presenter thread) -----------------------------------------------------
    def show(self, value: float, snap: LabSnapshot) -> None:
        """Show the lab's ``value`` unless the user is typing (or a keystroke is on its way to the
        box's callback) or the lab has not yet applied what was typed."""
        if self.pending or self._widgets.in_flight(self.handle) or not self._widgets.settled(self, snap):
            return
        x, _ = parsed_number(self.handle.value, -math.inf, math.inf)
        self.in_force = self._kind(value)
        if x is None or not math.isclose(x, value, rel_tol=1e-9, abs_tol=1e-12):
            self._widgets.push(self.handle, number_text(value))
