"""How a drag of the target's gizmos becomes the desired pose: as dragged, or in fine mode a tenth
of the way from where the drag started, for a few µm per screen pixel at the die view's zoom
(a full-scale drag there moves the target ~28 µm per pixel). SI poses (m, rad), like the lab."""

from __future__ import annotations

import numpy as np
import viser

from webapp.lab.commands import SetDesiredPose
from webapp.scene import LabScene

FINE_SCALE = 0.1
"""Share of a fine drag's gizmo motion the target takes."""


class GizmoDrag:
    """Turns the gizmos' drag events into the target pose, scaled by ``scale`` about the drag's start."""

    def __init__(self, scene: LabScene):
        self.scene = scene
        self.scale = 1.0
        self._start: np.ndarray | None = None

    def add_toggle(self, gui: viser.GuiApi, order: float | None = None) -> viser.GuiCheckboxHandle:
        """The "Fine drag" checkbox (every browser's drags)."""
        box = gui.add_checkbox(
            f"Fine drag (×{FINE_SCALE:g})",
            False,
            order=order,
        )

        @box.on_update
        def _(event: viser.GuiEvent) -> None:
            self.scale = FINE_SCALE if event.target.value else 1.0

        return box

    def moved(self, phase: str) -> SetDesiredPose | None:
        """The command a drag event asks for: None until the drag ends."""
        if phase == "start":
            self._start = self.scene.target_pose()
            return None
        if phase != "end":
            return None
        pose, start, self._start = self.scene.target_pose(), self._start, None
        if self.scale == 1.0 or start is None:
            return SetDesiredPose(tuple(float(v) for v in pose), origin="gizmo")  # the gizmo shows it already
        fine = start + (pose - start) * self.scale
        return SetDesiredPose(tuple(float(v) for v in fine), origin="fine drag")  # the scene moves the gizmo there
