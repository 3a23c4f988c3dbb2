"""The user's sample file checked (type by content, pixel and byte bounds) and made a die."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.hardware.sample import ALBEDO_MAX, ALBEDO_MIN
from core.hardware.sample_file import MAX_SAMPLE_PX, sample_die, sample_image


def _png(rows: int, cols: int, channels: int = 1) -> bytes:
    img = np.tile(np.arange(cols, dtype=np.uint8), (rows, 1))
    if channels == 3:
        img = cv2.merge([img, img // 2, 255 - img])
    return cv2.imencode(".png", img)[1].tobytes()


def test_a_colour_png_becomes_one_grey_channel_and_a_die_of_the_asked_size():
    grey = sample_image(_png(80, 160, channels=3), "it.png")
    assert grey.shape == (80, 160)
    die = sample_die((4e-3, 2e-3), grey)
    assert die.spec.width_m == 4e-3 and die.spec.height_m == 2e-3
    assert die.shape == die.spec.texture_shape
    assert ALBEDO_MIN <= die.albedo.min() < die.albedo.max() <= ALBEDO_MAX
    assert die.albedo[:, 0].mean() < die.albedo[:, -1].mean()  # column 0 stays the -x edge


def test_the_procedural_die_follows_its_seed():
    a, b = sample_die((2e-3, 2e-3), seed=1), sample_die((2e-3, 2e-3), seed=2)
    assert a.spec.seed == 1 and not np.array_equal(a.albedo, b.albedo)


def test_the_pixel_bound_is_read_from_the_header():
    sample_image(_png(64, MAX_SAMPLE_PX), "edge.png")  # at the bound: accepted
    with pytest.raises(ValueError, match=f"{MAX_SAMPLE_PX + 1}x64 px"):
        sample_image(_png(64, MAX_SAMPLE_PX + 1), "wide.png")


def test_a_bad_die_size_is_a_value_error():
    with pytest.raises(ValueError):
        sample_die((0.0, 1e-3))
