"""The trial's configuration as a file: saved as the TOML ``hvslab trial --config FILE`` reads,
and loaded from one (:meth:`core.servo.config.TrialConfig.from_toml`)."""

from __future__ import annotations

from collections.abc import Callable

import viser

from core.servo.config import TrialConfig
from webapp.lab import commands as c
from webapp.lab.snapshot import LabSnapshot
from webapp.lab.state import LabState
from webapp.panels.widgets import Widgets

MAX_CONFIG_BYTES = 64 * 1024
"""Largest configuration file accepted (a whole trial's TOML is about 2 kB)."""


def config_toml(snap: LabSnapshot) -> str:
    """The running trial's configuration, with the lab's light steps, as TOML."""
    return snap.config.updated(light_steps=snap.light_schedule).to_toml()


def config_from_file(name: str, content: bytes) -> TrialConfig:
    """The configuration in an uploaded file; ValueError (one line) for anything else."""
    if len(content) > MAX_CONFIG_BYTES:
        raise ValueError(f"{name} is {len(content)} bytes; a configuration file has at most {MAX_CONFIG_BYTES}")
    try:
        text = content.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{name} is not a UTF-8 text file") from None
    try:
        return TrialConfig.from_toml(text)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{name}: {exc}".splitlines()[0]) from None


class ConfigFile:
    """Save the trial's configuration as TOML, or load one (refused with one notification)."""

    def __init__(self, gui: viser.GuiApi, widgets: Widgets, lab: LabState, send: Callable[[object, str, bytes], None]):
        self._lab, self._send_file = lab, send
        self.save_config = gui.add_button("Save configuration (TOML)", icon=viser.Icon.FILE_DOWNLOAD)
        widgets.on_click(self.save_config, self._send, in_order=False)
        self.load_config = gui.add_upload_button(
            "Load configuration (TOML)",
            icon=viser.Icon.FILE_UPLOAD,
            mime_type=".toml",
            hint="A file saved here or by hvslab trial --save-config; re-arms the trial",
        )
        widgets.upload(
            self.load_config,
            lambda name, content: c.LoadConfig(config_from_file(name, content)),
            "Configuration refused",
        )

    def _send(self, event) -> None:
        snap = self._lab.snapshot()
        self._send_file(
            event, f"hvslab-trial{snap.trial_id}-{snap.config.scenario.name}.toml", config_toml(snap).encode()
        )
