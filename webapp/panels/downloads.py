"""The Records folder: the trial's records as CSV, the three images as PNG, the last trials
(kept in memory, listed by name) and where the server saves every trial."""

from __future__ import annotations

from typing import Any

import viser

from core.records import records_csv
from webapp.lab.records import trial_name
from webapp.lab.snapshot import LabSnapshot
from webapp.lab.state import LabState
from webapp.panels.config_file import ConfigFile
from webapp.panels.images import images_png
from webapp.panels.sample_file import SampleFile
from webapp.panels.widgets import Widgets

NONE_YET = "none yet"


class Downloads:
    def __init__(self, gui: viser.GuiApi, widgets: Widgets, lab: LabState, error_scale_grey: float):
        self._server, self._lab, self._error_scale = widgets.server, lab, error_scale_grey
        with gui.add_folder("Records"):
            self.download_csv = gui.add_button("Download CSV", icon=viser.Icon.FILE_SPREADSHEET)
            widgets.on_click(self.download_csv, self._send_csv, in_order=False)
            self.save_images = gui.add_button("Save images (PNG)", icon=viser.Icon.PHOTO_DOWN)
            widgets.on_click(self.save_images, self._send_png, in_order=False)
            self.past_trial = gui.add_dropdown(
                "Past trials", (NONE_YET,), hint=f"The last {lab.settings.trials_kept} trials, newest first"
            )
            self.download_past = gui.add_button("Download past trial", icon=viser.Icon.DOWNLOAD, disabled=True)
            widgets.on_click(self.download_past, self._send_past, in_order=False)
            self.config_file = ConfigFile(gui, widgets, lab, self._send)
            self.sample_file = SampleFile(gui, widgets, lab.statics.die.spec)
            folder = lab.settings.records_dir
            self.records_note = gui.add_markdown(
                f"Every trial is also saved as it runs, in `{folder}` on the server (one CSV and one JSON per trial)."
                if folder is not None
                else "This lab keeps its trials in memory only: download them here, the last "
                f"{lab.settings.trials_kept} under Past trials (`hvslab serve` saves them as they run "
                "unless started with `--no-records`)."
            )

    def _send(self, event, name: str, data: bytes) -> None:
        clients = [event.client] if event.client is not None else list(self._server.get_clients().values())
        for c in clients:
            c.send_file_download(name, data, save_immediately=True)

    def _send_csv(self, event) -> None:
        snap = self._lab.snapshot()
        records = snap.saved_records or snap.records  # stopped: ending with the pose after the last move
        self._send(event, trial_name(snap.trial_id, snap.config), records_csv(records).encode())

    def _send_past(self, event) -> None:
        chosen = self.past_trial.value
        for t in self._lab.snapshot().past_trials:
            if t.name == chosen:
                self._send(event, t.name, records_csv(t.records).encode())
                return

    def show(self, snap: LabSnapshot) -> None:
        past: Any = self.past_trial  # viser types its value as read-only; assigning it is its public API
        names = tuple(t.name for t in snap.past_trials) or (NONE_YET,)
        if tuple(past.options) != names:  # a trial ended: offer it
            past.options = names
            past.value = names[0]
            self.download_past.disabled = names == (NONE_YET,)

    def _send_png(self, event) -> None:
        snap = self._lab.snapshot()
        self._send(event, f"hvslab-trial{snap.trial_id}-iter{snap.iteration}.png", images_png(snap, self._error_scale))
