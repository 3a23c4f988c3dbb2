"""The Records folder: the trial's records as CSV, the three images as PNG, and where the server
saves every trial."""

from __future__ import annotations

import viser

from webapp.lab.records import records_csv
from webapp.lab.state import LabState
from webapp.panels.images import images_png
from webapp.panels.widgets import Widgets


class Downloads:
    def __init__(self, gui: viser.GuiApi, widgets: Widgets, lab: LabState, error_scale_grey: float):
        self._server, self._lab, self._error_scale = widgets.server, lab, error_scale_grey
        with gui.add_folder("Records"):
            self.download_csv = gui.add_button("Download CSV", icon=viser.Icon.FILE_SPREADSHEET)
            widgets.on_click(self.download_csv, self._send_csv, in_order=False)
            self.save_images = gui.add_button("Save images (PNG)", icon=viser.Icon.PHOTO_DOWN)
            widgets.on_click(self.save_images, self._send_png, in_order=False)
            folder = lab.settings.records_dir
            self.records_note = gui.add_markdown(
                f"Every trial is also saved as it runs, in `{folder}` on the server (one CSV and one JSON per trial)."
                if folder is not None
                else "This lab keeps its trials in memory only: download them here "
                "(`hvslab serve` saves them as they run unless started with `--no-records`)."
            )

    def _send(self, event, name: str, data: bytes) -> None:
        clients = [event.client] if event.client is not None else list(self._server.get_clients().values())
        for c in clients:
            c.send_file_download(name, data, save_immediately=True)

    def _send_csv(self, event) -> None:
        snap = self._lab.snapshot()
        name = f"hvslab-trial{snap.trial_id}-{snap.config.scenario.name}-{snap.config.method}.csv"
        self._send(event, name, records_csv(snap.records).encode())

    def _send_png(self, event) -> None:
        snap = self._lab.snapshot()
        self._send(event, f"hvslab-trial{snap.trial_id}-iter{snap.iteration}.png", images_png(snap, self._error_scale))
