"""Where the 3D view's camera looks from: the die with its target, the microscope's field on the
die, or the whole stage, each framed to the browser's canvas.

A view is a set of points to keep in sight and a viewing direction; :func:`fit_view` finds the
nearest camera on that direction that shows every point within ``margin`` of the canvas.
Metres, in the stage base frame F (z up), like the scene.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import viser
from numpy.typing import NDArray

from webapp.lab.snapshot import LabStatics

Array = NDArray[np.float64]
VIEWS = ("Die", "Field", "Stage")
"""The view toggle's choices; "Die" is the initial one."""


@dataclass(frozen=True)
class CameraView:
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]


def viewing_direction(azimuth: float, elevation: float) -> Array:
    """Unit vector from the looked-at point towards the camera (azimuth from +x, counter-clockwise)."""
    return np.array(
        [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
    )


def fit_view(points: Array, towards_camera: Array, fov: float, aspect: float, margin: float) -> CameraView:
    """The camera on ``towards_camera`` from the points' centre nearest to them that still shows
    them all inside ``margin`` of a canvas of vertical field of view ``fov`` and width/height ``aspect``."""
    pts = np.asarray(points, float).reshape(-1, 3)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    back = np.asarray(towards_camera, float) / np.linalg.norm(towards_camera)
    forward = -back
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = pts - centre
    along, x, y = rel @ forward, np.abs(rel @ right), np.abs(rel @ up)
    tan_v = math.tan(fov / 2) * margin
    tan_h = tan_v * aspect
    # A point at depth D + along is in view when |x| <= tan_h (D + along), |y| <= tan_v (D + along).
    distance = float(np.max(np.maximum(x / tan_h, y / tan_v) - along))
    return CameraView(tuple(centre + distance * back), tuple(centre))


def box_corners(lo: Array, hi: Array) -> Array:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def die_corners(statics: LabStatics, T_FD: Array) -> Array:
    """The die's eight corners in F, for its top-face frame T_FD."""
    spec = statics.die.spec
    half = np.array([spec.width_m / 2, spec.height_m / 2, 0.0])
    local = box_corners(-half - (0, 0, spec.thickness_m), half)
    return local @ np.asarray(T_FD)[:3, :3].T + np.asarray(T_FD)[:3, 3]


def field_corners(statics: LabStatics) -> Array:
    """The microscope's field on the die's plane at home: what the images show."""
    w, h = statics.image_size
    half = np.array([w * statics.pixel_m / 2, h * statics.pixel_m / 2, 0.0])
    centre = statics.T_Fc[:3, 3] - (0.0, 0.0, statics.projection_distance_m)
    return box_corners(centre - half, centre + half)


@dataclass(frozen=True)
class ViewAngles:
    """Elevations (rad) of the three views; the die and field views look along the canvas'
    longer side, so the die's long (x) edge runs along it."""

    die_elevation: float = math.radians(62.0)
    field_elevation: float = math.radians(65.0)
    stage_elevation: float = math.radians(22.0)
    stage_azimuth: float = math.radians(-54.0)
    skew: float = math.radians(30.0)
    """Azimuth turn of the die and field views: seen from straight along x, the x and z arrows
    overlap on screen (and a drag on one catches the other's ring)."""


def frame(
    view: str, points: Array, fov: float, aspect: float, margin: float, angles: ViewAngles = ViewAngles()
) -> CameraView:
    """The camera of ``view`` (one of :data:`VIEWS`) showing ``points``."""
    if view == "Stage":
        direction = viewing_direction(angles.stage_azimuth, angles.stage_elevation)
    else:
        elevation = angles.die_elevation if view == "Die" else angles.field_elevation
        # Portrait canvas: from the -x side (the die's long x edge runs up the screen); landscape:
        # from -y. Turned by ``skew`` so that x (or y) and z do not point the same way on screen.
        azimuth = math.pi if aspect < 1 else -math.pi / 2
        direction = viewing_direction(azimuth + angles.skew, elevation)
    return fit_view(points, direction, fov, aspect, margin)


def _aspect(cam: viser.CameraHandle) -> float | None:
    return cam.image_width / cam.image_height if cam.image_width and cam.image_height else None


class CameraFraming:
    """Frames each browser's camera to a view, again if its canvas changes shape before the user
    moves the camera (the docked panels settle after the browser's first camera message)."""

    settle_s = 1.0
    """How long after framing a browser's camera its reports may still show the old one."""

    def __init__(self, framed: Callable[[str, float], CameraView], fov: float, default_aspect: float):
        self.framed, self.fov, self.default_aspect = framed, fov, default_aspect
        self._shown: dict[int, tuple[str, float, CameraView, float] | None] = {}
        """Per browser: the view its camera was last framed to, for which canvas shape, and when."""

    def show(self, client: viser.ClientHandle, view: str) -> None:
        """Point ``client``'s camera at ``view`` (one of :data:`VIEWS`), framed to its canvas."""
        cam = client.camera
        aspect = _aspect(cam) or self.default_aspect
        v = self.framed(view, aspect)
        with client.atomic():
            cam.fov = self.fov
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = v.position
            cam.look_at = v.look_at
        if client.client_id not in self._shown:

            def follow(c: viser.CameraHandle) -> None:
                self._follow_canvas(client, c)

            cam.on_update(follow)
        self._shown[client.client_id] = (view, aspect, v, time.monotonic())

    def show_again(self, clients: Iterable[viser.ClientHandle]) -> None:
        """Frame each of ``clients`` again to the view it was last shown, or to the die view (a
        first load's) if its user has moved the camera since: the stage jumped to a new start."""
        for client in clients:
            shown = self._shown.get(client.client_id)
            self.show(client, shown[0] if shown is not None else VIEWS[0])

    def _follow_canvas(self, client: viser.ClientHandle, cam: viser.CameraHandle) -> None:
        shown = self._shown.get(client.client_id)
        if shown is None:
            return
        view, aspect, v, when = shown
        if abs((_aspect(cam) or aspect) / aspect - 1) > 0.05:
            self.show(client, view)
            return
        # The browser reports its camera before it applied ours: judge a move only a while after.
        reach = np.linalg.norm(np.subtract(v.position, v.look_at))
        moved = np.linalg.norm(cam.position - np.asarray(v.position)) > 0.02 * reach
        if moved and time.monotonic() - when > self.settle_s:
            self._shown[client.client_id] = None  # the user moved the camera: theirs now

    def add_toggle(self, gui: viser.GuiApi, order: float | None = None) -> viser.GuiButtonGroupHandle:
        """The "3D view" buttons: each browser frames its own camera."""
        toggle = gui.add_button_group(
            "3D view",
            VIEWS,
            order=order,
        )

        @toggle.on_click
        def _(event: viser.GuiEvent) -> None:
            if event.client is not None:
                self.show(event.client, str(event.target.value))

        return toggle
