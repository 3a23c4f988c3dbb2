"""Drive the lab's GUI handles from Python the way viser does, and wait for their effects.

Setting ``handle.value`` (a number box's ``value``: typing it) is viser's public way to change a widget from the server: it calls the
widget's update callbacks (for buttons: its click callbacks), scheduling ``async`` ones on
viser's event loop. The transform gizmo has no such setter for its drag callbacks, so
:meth:`GuiDriver.drag_gizmo` calls its registered callbacks with the event viser would build.
"""

from __future__ import annotations

import asyncio
import inspect

import numpy as np
import viser
from viser._scene_handles import TransformControlsEvent

from webapp.app import App
from webapp.lab.snapshot import LabSnapshot
from webapp.scene import die_transform, wxyz_from_matrix


class GuiDriver:
    def __init__(self, app: App):
        self.app = app
        self.loop = app.server.get_event_loop()

    def barrier(self) -> None:
        """Wait until every callback already scheduled on viser's loop has run, then apply the
        typed numbers at once (as the pause in typing would, a little later)."""
        asyncio.run_coroutine_threadsafe(asyncio.sleep(0), self.loop).result(10)
        asyncio.run_coroutine_threadsafe(asyncio.sleep(0), self.loop).result(10)

        async def flush() -> None:
            self.app.panels.widgets.flush()

        asyncio.run_coroutine_threadsafe(flush(), self.loop).result(10)

    def settle(self) -> LabSnapshot:
        """Callbacks run, the lab applied their commands, the widgets show the result."""
        self.barrier()
        self.app.lab.sync()
        self.app.presenter.tick()
        self.barrier()  # echo writes from the refresh
        snap = self.app.lab.sync()
        self.app.presenter.tick()
        return snap

    def set(self, handle, value) -> LabSnapshot:
        handle.value = value
        return self.settle()

    def click(self, button: viser.GuiButtonHandle) -> LabSnapshot:
        button.value = True
        return self.settle()

    def drag_gizmo(self, q) -> LabSnapshot:
        """Drag the target gizmo so it shows stage pose ``q`` (m, rad), then release it."""
        scene = self.app.scene
        gizmo = scene.gizmo  # the translation gizmo; its child scene.turn_gizmo holds the rotation
        T = die_transform(self.app.lab.statics, np.asarray(q, float))
        gizmo.position = T[:3, 3]
        gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
        scene.turn_gizmo.wxyz = wxyz_from_matrix(T[:3, :3])
        for phase in ("start", "update", "end"):
            event = TransformControlsEvent(client=None, client_id=None, target=gizmo, phase=phase)
            for cb in list(gizmo._impl_aux.update_cb):
                if inspect.iscoroutinefunction(cb):
                    asyncio.run_coroutine_threadsafe(cb(event), self.loop).result(10)
                else:
                    cb(event)
        return self.settle()
