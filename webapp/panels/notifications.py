"""Telling the browsers: viser notifications for one browser or all, and the lab's notices."""

from __future__ import annotations

from typing import Any

import viser

from webapp.lab.notices import Level
from webapp.lab.snapshot import LabSnapshot

_COLOURS: dict[str, Any] = {"info": "blue", "warning": "yellow", "error": "red"}


def notify(
    server: viser.ViserServer, client: viser.ClientHandle | None, title: str, body: str, level: Level = "info"
) -> None:
    """Tell one browser (or every browser when ``client`` is None)."""
    targets = [client] if client is not None else list(server.get_clients().values())
    for c in targets:
        try:
            c.add_notification(title, body, auto_close_seconds=8.0 if level != "info" else 5.0, color=_COLOURS[level])
        except Exception:  # a browser that just left
            pass


class NoticeRelay:
    """Tells every browser each of the lab's notices once."""

    def __init__(self, server: viser.ViserServer):
        self._server = server
        self._last = 0

    def show(self, snap: LabSnapshot) -> None:
        for n in snap.notices:
            if n.seq > self._last:
                self._last = n.seq
                notify(self._server, None, n.title, n.body, n.level)
