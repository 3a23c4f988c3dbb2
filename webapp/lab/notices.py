"""What every browser should be told: the lab's numbered notices (shown as notifications)."""

from __future__ import annotations

import sys
import traceback
from collections import deque
from dataclasses import dataclass
from typing import Literal

Level = Literal["info", "warning", "error"]


@dataclass(frozen=True)
class Notice:
    """Something every browser should be told (shown as a notification)."""

    seq: int
    title: str
    body: str
    level: Level = "info"


class Noticeboard:
    """The last ``kept`` notices, numbered in order so a browser can be told each one once."""

    def __init__(self, kept: int):
        self._notices: deque[Notice] = deque(maxlen=kept)
        self._seq = 0

    def post(self, title: str, body: str, level: Level = "info") -> None:
        self._seq += 1
        self._notices.append(Notice(self._seq, title, body, level))

    def crash(self, what: str, exc: Exception) -> None:
        """An unexpected error: its traceback on the server's stderr, its message to the browsers."""
        traceback.print_exception(exc, file=sys.stderr)
        self.post("Internal error", f"{what}: {type(exc).__name__}: {exc}", "error")

    def all(self) -> tuple[Notice, ...]:
        return tuple(self._notices)
