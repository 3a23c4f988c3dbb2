"""Sizes, rates and image settings of the panels."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PanelLayout:
    control_width_px: int = 300
    images_width_px: int = 300
    plots_width_px: int = 380
    jpeg_quality: int = 75
    image_scale: float = 1.0
    """Size of the images sent to the browsers relative to the camera's (downloads stay full size)."""
    error_scale_grey: float = 100.0
    """The error image's fixed symmetric colour scale: -scale .. +scale grey levels."""
    plot_hz: float = 3.0
    """Plot refresh rate: each refresh redraws five uPlot charts in every browser."""
    plot_window: int = 400
    """Iterations shown by the rolling plots."""
    plot_height_px: int = 230
    """Height of each plot; two share a tab."""
