"""The trial's configuration saved as TOML and loaded back; bad files refused with one notification."""

from __future__ import annotations

import asyncio

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from viser import UploadedFile
from viser._gui_handles import GuiEvent

from core.servo.config import TrialConfig
from webapp.panels.config_file import MAX_CONFIG_BYTES, config_from_file, config_toml


def upload(panels, name: str, content: bytes) -> None:
    upload_to(panels.config_file.load_config, name, content)


def upload_to(handle, name: str, content: bytes) -> None:
    """What viser does when a browser's upload completes: set the value, call the callbacks."""
    handle._impl.value = UploadedFile(name, content)
    for cb in handle._impl.update_cb:
        out = cb(GuiEvent(client=None, client_id=None, target=handle))
        if asyncio.iscoroutine(out):
            asyncio.run_coroutine_threadsafe(out, handle._impl.gui_api._event_loop).result(10)


def test_the_saved_file_loads_back_as_the_same_trial(app, gui, panels):
    gui.set(panels.preset, "paper-light")
    gui.set(panels.lam, 12.0)
    s = gui.settle()
    text = config_toml(s)
    loaded = TrialConfig.from_toml(text)
    assert loaded.gains.lam == 12.0 and loaded.scenario.name == "paper-light"
    assert loaded.light_steps == s.light_schedule and loaded.light_steps
    gui.set(panels.preset, "paper-compare")
    gui.set(panels.lam, 20.0)
    upload(panels, "trial.toml", text.encode())
    s = gui.settle()
    assert s.config.gains.lam == 12.0 and s.config.scenario.name == "paper-light" and s.iteration == 0
    assert s.light_schedule == loaded.light_steps and panels.lam.value == 12.0
    assert s.notices[-1].title == "Configuration loaded"


@pytest.mark.parametrize(
    "content, why",
    [
        (b"\xff\xfe", "not a UTF-8"),
        (b"[law\nmethod = 1", "not a TOML"),
        (b"[nonsense]\na = 1\n", "unknown section"),
        (b"x" * (MAX_CONFIG_BYTES + 1), "at most"),
    ],
)
def test_bad_files_are_refused_in_one_line(content, why):
    with pytest.raises(ValueError, match=why) as e:
        config_from_file("f.toml", content)
    assert "\n" not in str(e.value)


@settings(max_examples=30, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_give_a_config_or_one_line(content):
    try:
        config_from_file("f.toml", content)
    except ValueError as exc:
        assert "\n" not in str(exc)


def test_a_bad_upload_is_one_notification_and_changes_nothing(app, gui, panels, notes, capfd):
    before = gui.settle()
    upload(panels, "evil.toml", b"[law]\nmethod = 'magic'\n")
    upload(panels, "big.toml", b"#" * (MAX_CONFIG_BYTES + 10))
    s = gui.settle()
    assert s.config == before.config and s.trial_id == before.trial_id
    assert [t for t, _, _ in notes] == ["Configuration refused", "Configuration refused"]
    assert "Traceback" not in capfd.readouterr().err
