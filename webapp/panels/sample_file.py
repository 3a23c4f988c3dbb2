"""The user's own sample: an image (PNG, PGM or TIFF) uploaded as the die's texture, on a die of
the size typed in mm. Checked by :func:`core.hardware.sample_file.sample_image` and kept in memory
only; anything else is refused with one notification."""

from __future__ import annotations

import math

import viser

from core.hardware.sample import DieSpec
from core.hardware.sample_file import MAX_SAMPLE_BYTES, MAX_SAMPLE_PX, sample_image
from webapp.lab import commands as c
from webapp.panels.number_box import TypedBox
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


def parsed_die_size(text: str) -> tuple[tuple[float, float] | None, str]:
    """(width, height) in metres and "", or (None, why not): the die size box's reading of ``text``."""
    try:
        return die_size_m(text), ""
    except ValueError as exc:
        return None, str(exc)


def die_size_text(size_m: tuple[float, float]) -> str:
    return f"{size_m[0] * 1e3:g}, {size_m[1] * 1e3:g}"


def sample_command(name: str, content: bytes, size_m: tuple[float, float]) -> c.LoadSample:
    """The command an upload makes onto a die of ``size_m``; ValueError (one line) for a bad file."""
    return c.LoadSample(sample_image(content, name), size_m, name)


class SampleFile:
    """The die size (mm; text that is not one is refused as it is typed, as a number box's) and
    an upload button that puts the user's image on the die."""

    def __init__(self, gui: viser.GuiApi, widgets: Widgets, spec: DieSpec):
        self.die_size: TypedBox[tuple[float, float]] = widgets.text_box(
            gui,
            "Die size W, H (mm)",
            die_size_text((spec.width_m, spec.height_m)),
            "The uploaded die's width and height, in mm",
            lambda h: TypedBox(widgets, h, (spec.width_m, spec.height_m), parsed_die_size, die_size_text, _no_command),
        )
        self.load_sample = gui.add_upload_button(
            "Load die image",
            icon=viser.Icon.PHOTO_UP,
            mime_type="image/png,image/tiff,image/x-portable-graymap,.png,.pgm,.tif,.tiff",
            hint=f"PNG, PGM or TIFF, at most {MAX_SAMPLE_PX}x{MAX_SAMPLE_PX} px and {MAX_SAMPLE_BYTES // 2**20} MiB, "
            "seen from above; replaces the die and re-arms the trial",
        )
        widgets.upload(self.load_sample, self._command, "Sample refused")

    def _command(self, name: str, content: bytes) -> c.LoadSample:
        self.die_size.commit()  # a size typed just before the upload: applied, or refused and reverted
        return sample_command(name, content, self.die_size.value)


def _no_command(_size_m: tuple[float, float]) -> None:
    """The die size applies at the next upload."""
