from __future__ import annotations

import pytest
import viser

from tests.webapp.gui_driver import GuiDriver
from webapp.app import AppSettings, build_app
from webapp.lab import LabSettings


def start_app(**lab_settings) -> tuple[viser.ViserServer, object]:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        settings = {"scenario": "paper-compare", "iterations_per_s": None, "compute_z_sweep": False, **lab_settings}
        return server, build_app(server, AppSettings(lab=LabSettings(**settings)))
    except BaseException:
        server.stop()
        raise


@pytest.fixture(scope="module")
def app():
    server, app = start_app()
    yield app
    app.close()
    server.stop()


@pytest.fixture(scope="module")
def gui(app) -> GuiDriver:
    return GuiDriver(app)


@pytest.fixture
def notes(monkeypatch):
    """Every notification the GUI sends: (title, body, level)."""
    import webapp.panels

    sent: list[tuple[str, str, str]] = []
    real = webapp.panels.notify

    def record(server, client, title, body, level="info"):
        sent.append((title, body, level))
        real(server, client, title, body, level)

    monkeypatch.setattr(webapp.panels, "notify", record)
    return sent
