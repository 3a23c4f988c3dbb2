"""The pinhole model of a microscope looking at a plane: depth and footprint of the view.

Shared by the simulated microscope (with the true parameters) and the servo's calibration
(with the calibrated ones). Pixels follow ViSP: x = (u - u0) / px, y = (v - v0) / py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics in pixels and the image size."""

    px: float
    py: float
    u0: float
    v0: float
    width_px: int
    height_px: int

    @property
    def K(self) -> Array:
        return np.array([[self.px, 0.0, self.u0], [0.0, self.py, self.v0], [0.0, 0.0, 1.0]])

    @property
    def corners_px(self) -> Array:
        """The four corner pixels (u, v) of the view."""
        w, h = self.width_px - 1, self.height_px - 1
        return np.array([[0, 0], [w, 0], [0, h], [w, h]], float)

    def homography(self, T_cD: Array) -> Array:
        """Homography from plane metres (a, b) of the frame ``T_cD`` (plane z = 0) to pixels (u, v)."""
        return self.K @ np.column_stack([T_cD[:3, 0], T_cD[:3, 1], T_cD[:3, 3]])

    def plane_depth(self, T_cD: Array, uv: Array) -> Array:
        """Depth Z (m, along the optical axis) of the plane point seen at pixels ``uv`` (N x 2)."""
        n = T_cD[:3, 2]
        d = n @ T_cD[:3, 3]
        x = (uv[:, 0] - self.u0) / self.px
        y = (uv[:, 1] - self.v0) / self.py
        return d / (n[0] * x + n[1] * y + n[2])

    def centre_depth(self, T_cD: Array) -> float:
        """Depth (m) of the plane point seen at the principal point."""
        return float(self.plane_depth(T_cD, np.array([[self.u0, self.v0]]))[0])

    def depth_spread_m(self, T_cD: Array) -> float:
        """Largest |Z - Z_centre| (m) over the view's corners: 0 for a level plane, theta h for
        one tilted by theta (h the view's half extent across the tilt axis). Times m (eq. 15)
        it is the corners' blur with the focus at the view centre."""
        depth = self.plane_depth(T_cD, self.corners_px)
        return float(np.max(np.abs(depth - self.centre_depth(T_cD))))

    def rectangle_covers_view(self, T_cD: Array, width_m: float, height_m: float) -> bool:
        """True when every corner of the view sees the ``width_m`` x ``height_m`` rectangle
        centred on the frame ``T_cD``'s origin in its plane."""
        Hinv = np.linalg.inv(self.homography(T_cD))
        ab = np.c_[self.corners_px, np.ones(4)] @ Hinv.T
        ab = ab[:, :2] / ab[:, 2:]
        return bool(np.all(np.abs(ab[:, 0]) < width_m / 2) and np.all(np.abs(ab[:, 1]) < height_m / 2))
