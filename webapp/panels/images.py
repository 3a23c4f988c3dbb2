"""The microscope images: the live image I, the desired image I* and the error I - I*.

The error goes through a fixed symmetric diverging colour map (blue negative, red positive),
so its colours mean the same grey levels from one iteration to the next.
"""

from __future__ import annotations

import cv2
import numpy as np
import viser
from numpy.typing import NDArray

from webapp.lab.snapshot import LabSnapshot
from webapp.panels.layout import PanelLayout


def _diverging_lut() -> NDArray[np.uint8]:
    """256 RGB colours: blue (negative) - light grey (zero) - red (positive)."""
    anchors = np.array([[40, 70, 190], [120, 160, 235], [235, 235, 235], [240, 140, 110], [180, 20, 35]], float)
    t = np.linspace(0.0, 1.0, 256)
    xp = np.linspace(0.0, 1.0, len(anchors))
    return np.stack([np.interp(t, xp, anchors[:, c]) for c in range(3)], axis=1).round().astype(np.uint8)


ERROR_LUT = _diverging_lut()
_ERROR_LUT_BGR = np.ascontiguousarray(ERROR_LUT[:, ::-1].reshape(256, 1, 3))


def grey_rgb(image: NDArray) -> NDArray[np.uint8]:
    g = np.clip(np.rint(image), 0, 255).astype(np.uint8) if image.dtype != np.uint8 else image
    return cv2.cvtColor(g, cv2.COLOR_GRAY2RGB)


def error_legend(width: int, scale: float, height: int = 64) -> NDArray[np.uint8]:
    """A colour bar with its scale (grey levels), to stack under the error image."""
    strip = np.full((height, width, 3), 255, np.uint8)
    x0, x1 = 70, width - 70
    idx = np.linspace(0, 255, max(x1 - x0, 2)).round().astype(np.intp)
    strip[8:30, x0:x1] = ERROR_LUT[idx][None, :, :]
    font, fs, ink = cv2.FONT_HERSHEY_SIMPLEX, 0.9, (30, 30, 30)
    for text, x in ((f"-{scale:g}", x0), ("0", (x0 + x1) // 2), (f"+{scale:g}", x1)):
        (tw, _), _ = cv2.getTextSize(text, font, fs, 2)
        cv2.putText(strip, text, (x - tw // 2, 58), font, fs, ink, 2, cv2.LINE_AA)
    cv2.putText(strip, "I-I*", (4, 28), font, fs, ink, 2, cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize("grey", font, fs, 2)
    cv2.putText(strip, "grey", (width - tw - 4, 28), font, fs, ink, 2, cv2.LINE_AA)
    return strip


def error_rgb(error: NDArray[np.float32], scale: float) -> NDArray[np.uint8]:
    """I - I* through the diverging map with the fixed symmetric scale [-scale, +scale]."""
    scaled = np.asarray(error, np.float32) * np.float32(127.5 / scale) + np.float32(127.5)
    np.clip(scaled, 0, 255, out=scaled)
    idx = scaled.astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(idx, _ERROR_LUT_BGR), cv2.COLOR_BGR2RGB)


def images_png(snap: LabSnapshot, scale: float) -> bytes:
    """The live, desired and error images side by side, titled, as one PNG."""
    h, w = snap.desired_image.shape
    live = grey_rgb(snap.live_image) if snap.live_image is not None else np.zeros((h, w, 3), np.uint8)
    err = error_rgb(snap.error_image, scale) if snap.error_image is not None else np.zeros((h, w, 3), np.uint8)
    legend = error_legend(w, scale)
    pad = np.full_like(legend, 255)
    cols = [np.vstack([live, pad]), np.vstack([grey_rgb(snap.desired_image), pad]), np.vstack([err, legend])]
    titles = (
        f"I (iteration {snap.iteration})",
        "I* (desired)",
        "I - I* (light-compensated)" if snap.config.light_compensation else "I - I* (raw)",
    )
    framed = []
    for img, title in zip(cols, titles):
        band = np.full((28, w, 3), 255, np.uint8)
        cv2.putText(band, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (20, 20, 20), 1, cv2.LINE_AA)
        framed.append(np.vstack([band, img]))
    ok, data = cv2.imencode(".png", cv2.cvtColor(np.hstack(framed), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


class ImagesPanel:
    """The three images as JPEG, each pushed when the lab has a new one."""

    def __init__(self, gui: viser.GuiApi, snap: LabSnapshot, layout: PanelLayout):
        self._scale, self._error_scale = layout.image_scale, layout.error_scale_grey
        q = layout.jpeg_quality
        h, w = snap.desired_image.shape
        blank = np.zeros((h, w, 3), np.uint8)
        self._legend = error_legend(w, self._error_scale)
        self._live: NDArray | None = None
        self._desired: NDArray | None = None
        self._error: NDArray | None = None
        self.live_view = gui.add_image(
            self._view(blank if snap.live_image is None else grey_rgb(snap.live_image)),
            label="Microscope image I",
            format="jpeg",
            jpeg_quality=q,
        )
        self.desired_view = gui.add_image(
            self._view(grey_rgb(snap.desired_image)), label="Desired image I*", format="jpeg", jpeg_quality=q
        )
        self.error_view = gui.add_image(
            self._view(
                np.vstack([blank if snap.error_image is None else self._error_rgb(snap.error_image), self._legend])
            ),
            format="jpeg",
            jpeg_quality=q,
            label=f"Error I − I* (±{self._error_scale:g} grey; light-compensated unless that is off)",
        )

    def _error_rgb(self, error: NDArray[np.float32]) -> NDArray[np.uint8]:
        return error_rgb(error, self._error_scale)

    def show(self, snap: LabSnapshot) -> None:
        if snap.live_image is not None and snap.live_image is not self._live:
            self._live = snap.live_image
            self.live_view.image = self._view(grey_rgb(snap.live_image))
        if snap.error_image is not None and snap.error_image is not self._error:
            self._error = snap.error_image
            self.error_view.image = self._view(np.vstack([self._error_rgb(snap.error_image), self._legend]))
        if snap.desired_image is not self._desired:
            self._desired = snap.desired_image
            self.desired_view.image = self._view(grey_rgb(snap.desired_image))

    def _view(self, rgb: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """An image as the browsers get it (resized by ``image_scale``)."""
        k = self._scale
        if k == 1.0:
            return rgb
        h, w = rgb.shape[:2]
        return cv2.resize(rgb, (max(1, round(w * k)), max(1, round(h * k))), interpolation=cv2.INTER_AREA)
