"""The user's own sample: an image (PNG, PGM or TIFF) uploaded as the die's texture, on a die of
the size typed in mm. Checked by :func:`core.hardware.sample_file.sample_image` and kept in memory
only; anything else is refused with one notification."""

from __future__ import annotations

import math

import viser

from core.hardware.sample import DieSpec
from core.hardware.sample_file import MAX_SAMPLE_BYTES, MAX_SAMPLE_PX, sample_image
from webapp.lab import commands as c
from webapp.panels.widgets import Widgets

DIE_SIDE_MM = (1.0, 20.0)
"""The die sides the lab accepts, mm (as ``hvslab trial --sample-size``)."""


def die_size_m(text: str) -> tuple[float, float]:
    """ "W, H" in mm as (width, height) in metres; ValueError (one line) for anything else."""
    parts = text.replace("x", ",").split(",")
    lo, hi = DIE_SIDE_MM
    try:
        sides = tuple(float(p) for p in parts)
    except ValueError:
        sides = ()
    if len(sides) != 2 or not all(math.isfinite(v) and lo <= v <= hi for v in sides):
        raise ValueError(f"die size {text[:40]!r}: give W, H in mm, each {lo:g} to {hi:g}")
    return sides[0] * 1e-3, sides[1] * 1e-3


def sample_command(name: str, content: bytes, size_text: str) -> c.LoadSample:
    """The command an upload makes; ValueError (one line) for a bad file or die size."""
    size_m = die_size_m(size_text)
    return c.LoadSample(sample_image(content, name), size_m, name)


class SampleFile:
    """The die size (mm) and an upload button that puts the user's image on the die."""

    def __init__(self, gui: viser.GuiApi, widgets: Widgets, spec: DieSpec):
        self.die_size = gui.add_text(
            "Die size W, H (mm)",
            initial_value=f"{spec.width_m * 1e3:g}, {spec.height_m * 1e3:g}",
            hint="The uploaded die's width and height, in mm",
        )
        self.load_sample = gui.add_upload_button(
            "Load die image",
            icon=viser.Icon.PHOTO_UP,
            mime_type="image/png,image/tiff,image/x-portable-graymap,.png,.pgm,.tif,.tiff",
            hint=f"PNG, PGM or TIFF, at most {MAX_SAMPLE_PX}x{MAX_SAMPLE_PX} px and {MAX_SAMPLE_BYTES // 2**20} MiB, "
            "seen from above; replaces the die and re-arms the trial",
        )
        widgets.upload(
            self.load_sample,
            lambda name, content: sample_command(name, content, self.die_size.value),
            "Sample refused",
        )
