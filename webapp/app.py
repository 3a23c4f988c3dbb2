"""The web lab: ``hvslab serve`` and :func:`build_app`.

Threads: viser's own (websocket loop + callback pool) only post commands to the lab; the lab's
servo thread owns the core's ServoRunner; a presenter thread turns the lab's snapshots into
scene and GUI updates at ``frame_hz``. Everything shown lives in ``server.scene`` /
``server.gui``, so every browser sees the same lab and a late joiner gets the current state.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
from threadpoolctl import threadpool_limits

from core.hardware.sample import Die
from webapp.access import AccessPolicy, guarded_server
from webapp.drag import FINE_SCALE, GizmoDrag
from webapp.lab.settings import LabSettings
from webapp.lab.snapshot import LabSnapshot
from webapp.lab.state import LabState
from webapp.panels import notifications
from webapp.panels.layout import PanelLayout
from webapp.panels.window import LabPanels
from webapp.scene import LabScene, SceneStyle

_ALL_INTERFACES = ("0.0.0.0", "::", "")


@dataclass(frozen=True)
class AppSettings:
    lab: LabSettings = field(default_factory=LabSettings)
    layout: PanelLayout = field(default_factory=PanelLayout)
    style: SceneStyle = field(default_factory=SceneStyle)
    frame_hz: float = 30.0
    """Image and status refresh rate (images are JPEG; ~30 Hz is what a browser drains)."""
    blas_threads: int | None = 1
    """BLAS threads for the servo; None leaves numpy's default. With a browser on the same few
    CPUs, one BLAS thread ran the servo 2-3x faster than two (threads pre-empt each other)."""
    scene_hz: float = 2.0
    """3D scene refresh rate while servoing. Every scene update makes each browser re-render the
    3D view for a quarter of a second; under software WebGL (no GPU) those frames take the CPU
    the images need (measured: scene updates at 5 Hz cut the browser's image rate by half).
    The overview moves slowly, so 2 Hz is enough; paused or stopped, the scene is exact."""
    scene_live: bool = True
    """Whether the 3D view follows the stage while servoing (the "3D view live" checkbox): off,
    it stays as it was until the trial pauses or stops, and the browsers' CPU goes to the images."""


class Presenter:
    """Pushes each new lab snapshot to the scene and the panels, at most ``frame_hz`` times a second."""

    visible_m = 20e-6
    """Smallest stage translation worth a scene update while servoing (the overview shows ~0.2 mm
    per pixel; the die filling the view, ~20 µm)."""
    visible_rad = 3e-4
    """Smallest stage rotation worth a scene update while servoing (rad)."""

    def __init__(
        self,
        lab: LabState,
        scene: LabScene,
        panels: LabPanels,
        frame_hz: float,
        scene_hz: float = 2.0,
        scene_live: bool = True,
    ):
        self.lab, self.scene, self.panels = lab, scene, panels
        self.period = 1.0 / frame_hz
        self.scene_period = 1.0 / scene_hz
        self.scene_live = scene_live
        """False: no scene updates while servoing (see :meth:`add_toggle`)."""
        self._last_scene = -float("inf")
        self.frames = 0
        """Snapshots pushed so far (for benchmarks)."""
        self._shown_version = -1
        self._shown: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hvslab-presenter", daemon=True)

    def add_toggle(self, gui: viser.GuiApi, order: float | None = None) -> viser.GuiCheckboxHandle:
        """The "3D view live" checkbox (every browser's 3D view)."""
        box = gui.add_checkbox(
            "3D view live",
            self.scene_live,
            order=order,
        )

        @box.on_update
        def _(event: viser.GuiEvent) -> None:
            self.scene_live = bool(event.target.value)

        return box

    def start(self) -> Presenter:
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        due = time.monotonic()
        while not self._stop.wait(max(0.0, due - time.monotonic())):
            due = max(due + self.period, time.monotonic())  # a fixed rate, whatever a tick costs
            try:
                self.tick()
            except Exception:  # keep presenting; the error is on the server's stderr
                traceback.print_exc(file=sys.stderr)
                self._stop.wait(0.5)

    def tick(self) -> bool:
        """Show the latest snapshot if it is new; True if something was pushed."""
        snap = self.lab.snapshot()
        if snap.version == self._shown_version and not self.panels.pending:
            return False
        self._shown_version = snap.version
        now = time.monotonic()
        if not snap.running or (self.scene_live and now - self._last_scene >= self.scene_period):
            self._last_scene = now
            self._show_scene(snap)
        self.panels.show(snap, now)
        self.frames += 1
        return True

    def _show_scene(self, snap: LabSnapshot) -> None:
        # While servoing, only motions one could see are sent (see AppSettings.scene_hz). Once
        # the trial pauses or stops the exact state is shown.
        exact = not snap.running
        if snap.die_version != self._shown.setdefault("die_version", 0):
            self._shown["die_version"] = snap.die_version
            self.scene.show_die(self.lab.statics)
        pose = np.asarray(snap.pose)
        shown = self._shown.get("pose")
        # A trial re-armed by Reset, a preset, a random start or a new die (not by a new target,
        # whose drag the camera must not follow) is framed again as at a first load: the die
        # view of the old trial's end may cut the die at the new start.
        new_trial = (
            snap.trial_id != self._shown.setdefault("trial_id", snap.trial_id) and snap.desired_origin == "reset"
        )
        self._shown["trial_id"] = snap.trial_id
        if shown is None or (exact and not np.array_equal(pose, shown)) or self._visible_motion(pose, shown):
            self._shown["pose"] = pose
            self.scene.show_stage(pose)
        jumped = new_trial and shown is not None and self._visible_motion(pose, shown)
        if snap.desired_version != self._shown.get("desired_version"):
            self._shown["desired_version"] = snap.desired_version
            if snap.desired_origin != "gizmo":
                self.scene.show_target(np.asarray(snap.desired_pose))
            else:  # a dragged gizmo already shows its pose
                self.scene.note_target(np.asarray(snap.desired_pose))
        traj = snap.trajectory_camera
        key = (snap.trial_id, len(traj))
        last = self._shown.get("trajectory")
        if key != last and (
            exact
            or last is None
            or last[0] != snap.trial_id
            or len(traj) < 2
            or np.linalg.norm(traj[-1] - self._shown["trajectory_end"]) > self.visible_m
        ):
            self._shown["trajectory"] = key
            self._shown["trajectory_end"] = traj[-1] if len(traj) else np.zeros(3)
            self.scene.show_trajectory(traj)
        if jumped:
            self.scene.frame_again()

    def _visible_motion(self, pose: np.ndarray, shown: np.ndarray) -> bool:
        d = np.abs(pose - shown)
        return bool(np.any(d[:3] > self.visible_m) or np.any(d[3:] > self.visible_rad))


@dataclass
class App:
    server: viser.ViserServer
    lab: LabState
    scene: LabScene
    panels: LabPanels
    presenter: Presenter
    drag: GizmoDrag
    scene_live: viser.GuiCheckboxHandle

    def close(self) -> None:
        """Stop the presenter and the servo thread (the caller stops the server)."""
        self.presenter.stop()
        self.lab.close()

    def __enter__(self) -> App:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


VIEW_NOTE = (
    "<small>Die frames the die and its target (cyan), Field what the microscope sees, Stage the "
    "hexapod. 3D view live off: the 3D view waits for a pause, and a browser without a GPU gives its "
    f"CPU to the images. Fine drag: the target moves {FINE_SCALE:g} of the way the gizmo went.</small>"
)
"""What the 3D view buttons and the two boxes below them do, shown under them."""


def build_app(server: viser.ViserServer, settings: AppSettings = AppSettings(), die: Die | None = None) -> App:
    """Build the lab on ``server`` and start its threads (about 1 s: the die texture and the runner);
    ``die``: the user's sample (default: the procedural die)."""
    if settings.blas_threads is not None:
        threadpool_limits(limits=settings.blas_threads, user_api="blas")
    lab = LabState(settings.lab, die)
    scene = LabScene(server, lab.statics, settings.style)
    panels = LabPanels(server, lab, settings.layout)

    drag = GizmoDrag(scene)

    async def gizmo_moved(event) -> None:
        try:
            command = drag.moved(event.phase)
            if command is not None:
                lab.post(command)
        except Exception as exc:
            traceback.print_exc(file=sys.stderr)
            notifications.notify(server, event.client, "Target not applied", f"{type(exc).__name__}: {exc}", "error")

    scene.gizmo.on_update(gizmo_moved)
    scene.turn_gizmo.on_update(gizmo_moved)
    reset: viser.GuiButtonHandle = getattr(panels, "reset_button")  # noqa: B009 (set by name_handles)
    scene.cameras.add_toggle(server.gui, order=reset.order + 0.5)  # under the run buttons
    presenter = Presenter(lab, scene, panels, settings.frame_hz, settings.scene_hz, settings.scene_live)
    scene_live = presenter.add_toggle(server.gui, order=reset.order + 0.55)
    drag.add_toggle(server.gui, order=reset.order + 0.6)
    # What these three do, as a note below them: viser opens a hint above its widget, here over the run buttons.
    server.gui.add_markdown(VIEW_NOTE, order=reset.order + 0.65)
    server.on_client_connect(lambda client: scene.cameras.show(client, "Die"))
    presenter.tick()  # the scene shows the lab's first state, which the first camera frames
    scene.frame_initial_camera()
    lab.start()
    presenter.start()
    return App(server, lab, scene, panels, presenter, drag, scene_live)


def serve(
    host: str = "127.0.0.1",
    port: int = 8080,
    settings: AppSettings = AppSettings(),
    allowed_origins: tuple[str, ...] = (),
    die: Die | None = None,
) -> None:
    """Serve the lab until Ctrl-C (or SIGTERM), then shut everything down.

    Binds the loopback interface unless told otherwise; ``--host 0.0.0.0`` shares the lab with
    the network, says so and requires the access token printed in the URL. Only the page's own
    origin and ``allowed_origins`` may open the websocket (see :mod:`webapp.access`).
    """
    if host in _ALL_INTERFACES:
        print(
            f"hvslab: warning: serving on all network interfaces ({host or '0.0.0.0'}): anyone who can reach "
            "this machine can open and drive the lab",
            file=sys.stderr,
            flush=True,
        )
    policy = AccessPolicy.for_host(host, allowed_origins)
    server = guarded_server(host, port, policy)
    app = None
    stop = threading.Event()
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        app = build_app(server, settings, die)
        actual = server.get_port()
        if port and actual != port:
            print(f"hvslab: port {port} is busy; using {actual}", file=sys.stderr, flush=True)
        shown = "127.0.0.1" if host in _ALL_INTERFACES else host
        shown = f"[{shown}]" if ":" in shown else shown
        query = f"/?token={policy.token}" if policy.token else ""
        print(f"hvslab web lab ready: http://{shown}:{actual}{query}  (Ctrl-C to stop)", flush=True)
        if settings.lab.records_dir is not None:
            print(f"hvslab: every trial's records are saved to {settings.lab.records_dir}/ as it runs", flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        if app is not None:
            app.close()
        server.stop()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        print("hvslab web lab stopped", flush=True)
