"""The user's sample uploaded in the lab: accepted onto a die of the typed size (the runner rebuilt,
the trial re-armed, the scene's die redrawn), refused with one notification otherwise."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.hardware.sample_file import MAX_SAMPLE_BYTES, MAX_SAMPLE_PX
from tests.webapp.panels.test_config_file import upload_to
from webapp.panels.number_box import SETTLE_S
from webapp.panels.sample_file import die_size_m, sample_command


def _png(rows: int = 96, cols: int = 160) -> bytes:
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur((rng.random((rows, cols, 3)) * 255).astype(np.uint8), (0, 0), 2)
    return cv2.imencode(".png", img)[1].tobytes()


@pytest.mark.parametrize("text, size", [("10, 5", (10e-3, 5e-3)), ("6x4", (6e-3, 4e-3)), ("1,20", (1e-3, 20e-3))])
def test_die_sizes_in_mm(text, size):
    assert die_size_m(text) == pytest.approx(size)


@pytest.mark.parametrize("text", ["", "10", "10,5,1", "0.5,5", "10,21", "nan,5", "inf,5", "a,b", "-3,5"])
def test_bad_die_sizes_are_one_line(text):
    with pytest.raises(ValueError, match="give W, H in mm") as e:
        die_size_m(text)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "content, why",
    [
        (b"GIF89a" + b"\0" * 100, "not a PNG, PGM or TIFF"),
        (b"\x89PNG\r\n\x1a\n" + b"\0" * 60, "not a readable"),
        (cv2.imencode(".png", np.zeros((MAX_SAMPLE_PX + 1, 8), np.uint8))[1].tobytes(), "8x8193 px"),
        (b"P5" + b" " * (MAX_SAMPLE_BYTES + 1), "bytes"),
    ],
)
def test_bad_files_are_refused_in_one_line(content, why):
    with pytest.raises(ValueError, match=why) as e:
        sample_command("f.png", content, (10e-3, 5e-3))
    assert "\n" not in str(e.value)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"P5", b"II*\x00"]), st.binary(max_size=300))
def test_any_bytes_give_a_command_or_one_line(head, body):
    try:
        sample_command("f.png", head + body, (10e-3, 5e-3))
    except ValueError as exc:
        assert "\n" not in str(exc)


def test_a_bad_upload_is_one_notification_and_changes_nothing(app, gui, panels, notes, capfd):
    before = gui.settle()
    upload_to(panels.sample_file.load_sample, "notes.png", b"just text\n")
    s = gui.settle()
    assert s.die_version == before.die_version and s.trial_id == before.trial_id
    assert app.lab.statics.die is app.scene.statics.die
    assert [t for t, _, _ in notes] == ["Sample refused"]
    assert "Traceback" not in capfd.readouterr().err


def test_a_bad_die_size_is_refused_as_it_is_typed_and_the_box_reverts(app, gui, panels, notes):
    """Issue 19 item 1's rule for the die size box: "abc" and "0.1, 6" were kept silently and only
    refused at the next upload. Typed as a browser sends it, each is one notification once the
    typing pauses, and the box shows the size in force again; a good size applies."""
    box = panels.sample_file.die_size
    gui.set(box, "10, 5")
    for typed in ("abc", "0.1, 6", "100, 5", ""):
        notes.clear()
        box.handle.value = typed  # what viser does with a browser's text
        time.sleep(SETTLE_S + 0.4)  # the pause in typing applies it (the browser's path)
        assert [(t, level) for t, _, level in notes] == [("Die size W, H (mm): refused", "warning")], (typed, notes)
        assert "give W, H in mm" in notes[0][1] and notes[0][1].endswith("kept 10, 5")
        assert box.text == "10, 5" and box.value == pytest.approx((10e-3, 5e-3))
    notes.clear()
    gui.set(box, "6x4")
    assert box.value == pytest.approx((6e-3, 4e-3)) and box.text == "6x4" and notes == []
    gui.set(box, "10, 5")


def test_a_die_too_small_for_the_start_pose_is_refused_and_the_die_kept(app, gui, panels):
    before, die = gui.settle(), app.lab.statics.die
    gui.set(panels.sample_file.die_size, "1, 1")
    upload_to(panels.sample_file.load_sample, "chip.png", _png())
    s = gui.settle()
    assert app.lab.statics.die is die and s.die_version == before.die_version and s.trial_id == before.trial_id
    assert s.notices[-1].title == "Refused" and s.notices[-1].body.startswith("chip.png on a 1 x 1 mm die: ")


def test_an_upload_puts_the_image_on_a_die_of_the_typed_size(app, gui, panels):
    before = gui.settle()
    old_die = app.lab.statics.die
    gui.set(panels.sample_file.die_size, "6, 4")
    upload_to(panels.sample_file.load_sample, "chip.png", _png())
    s = gui.settle()
    die = app.lab.statics.die
    assert die is not old_die and (die.spec.width_m, die.spec.height_m) == pytest.approx((6e-3, 4e-3))
    assert s.die_version == before.die_version + 1 and s.trial_id == before.trial_id + 1 and s.iteration == 0
    assert s.notices[-1].title == "Sample loaded" and "6 x 4 mm" in s.notices[-1].body
    assert app.scene.statics.die is die  # the presenter redrew the scene's die
    assert s.live_image is not None and not np.array_equal(s.desired_image, before.desired_image)
    gui.click(panels.step_button)
    assert gui.settle().iteration == 1  # the rebuilt runner servoes
