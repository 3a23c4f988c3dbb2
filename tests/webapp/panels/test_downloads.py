"""The Records folder: downloads, and where the trials are saved."""

from __future__ import annotations

import cv2
import numpy as np

from core.records import records_csv
from webapp.panels.images import images_png


def test_downloads(app, gui, panels):
    gui.click(panels.step_button)
    s = gui.click(panels.step_button)
    text = records_csv(s.records)
    assert text.count("\n") == 3
    png = images_png(s, 100.0)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[1] == 3 * 659 and img.shape[0] > 494
    # Pressing the buttons with nobody connected is harmless.
    gui.click(panels.download_csv)
    gui.click(panels.save_images)


def test_the_records_panel_says_where_trials_are_saved(tmp_path):
    from tests.webapp.conftest import start_app

    server, app = start_app(records_dir=str(tmp_path))
    try:
        assert f"saved as it runs, in `{tmp_path}`" in app.panels.records_note.content
    finally:
        app.close()
        server.stop()
