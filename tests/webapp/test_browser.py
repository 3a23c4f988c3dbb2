"""Real-browser tests: Playwright driving Debian chromium (software WebGL) against the lab.

Each test is skipped (and reported) when chromium or Playwright is missing, except under CI=true,
where that is a failure. The recipe: chromium's flags (tests.webapp.chromium.CHROMIUM_ARGS), waiting
for the client (open_lab), finding viser's widgets (slider). HVSLAB_CHROMIUM names another chromium.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from core.units import POSE_UNITS
from tests.webapp.chromium import CHROMIUM, CHROMIUM_ARGS
from tests.webapp.conftest import start_app
from webapp.lab.commands import ChoosePreset, Pause, SetDesiredPose

SCREENSHOT = Path(__file__).resolve().parents[2] / "assets" / "screenshot.png"
ITERATION = re.compile(r"^Iteration (\d+)$")


def _missing() -> str | None:
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is not installed (apt-get install chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright)"
    return None


_WHY = _missing()
if _WHY is not None and os.environ.get("CI") == "true":
    pytest.fail(f"browser tests cannot run under CI: {_WHY}", pytrace=False)
pytestmark = pytest.mark.skipif(_WHY is not None, reason=_WHY or "")  # each test reported as skipped

if _WHY is None:
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import Page, sync_playwright
else:  # names the skipped tests' definitions use
    PlaywrightError, Page, sync_playwright = Exception, object, None


@pytest.fixture(scope="module")
def lab_app():
    server, app = start_app(compute_z_sweep=True, iterations_per_s=25.0, max_iterations=1500)
    yield server, app
    app.close()
    server.stop()


@pytest.fixture(scope="module")
def playwright():
    with sync_playwright() as pw:
        yield pw


def launch(pw):
    """One browser window (its own profile), with CHROMIUM_ARGS: headless software WebGL, no network chatter."""
    profile = tempfile.mkdtemp(prefix="hvslab-chromium-")
    ctx = pw.chromium.launch_persistent_context(
        profile, executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 900}
    )
    return ctx, profile


@pytest.fixture(scope="module")
def browser(playwright):
    ctx, profile = launch(playwright)
    try:
        yield ctx
    finally:
        ctx.close()
        shutil.rmtree(profile, ignore_errors=True)


def open_lab(browser, server, first: bool = False) -> Page:
    """A new page on the lab, once its client is connected and the GUI shows."""
    before = set(server.get_clients())
    page = browser.pages[0] if first and browser.pages else browser.new_page()
    page.goto(f"http://127.0.0.1:{server.get_port()}")
    deadline = time.monotonic() + 30
    while not set(server.get_clients()) - before:
        assert time.monotonic() < deadline, "the browser never connected (no WebGL?)"
        time.sleep(0.05)
    page.get_by_role("button", name="Start", exact=True).wait_for(timeout=30_000)
    return page


@pytest.fixture(scope="module")
def page(lab_app, browser) -> Page:
    server, _ = lab_app
    return open_lab(browser, server, first=True)


def shown_iteration(page: Page) -> int:
    text = page.locator("strong", has_text=ITERATION).first.inner_text(timeout=10_000)
    return int(ITERATION.match(text.strip()).group(1))


def wait_shown_iteration(page: Page, predicate, timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    while True:
        n = shown_iteration(page)
        if predicate(n):
            return n
        assert time.monotonic() < deadline, f"the page shows iteration {n}"
        time.sleep(0.1)


def box(page: Page, label: str):
    """The visible input beside a label: viser renders <label> in a Text in a Box, and the input
    in the same Flex."""
    label_el = page.locator("label").filter(has_text=re.compile(f"^{re.escape(label)}$")).first
    return label_el.locator("xpath=../../..").locator("input:not([type=hidden])").first


VISER_THROTTLE_S = 0.05
"""viser's client sends every widget's messages through one 50 ms throttle that keeps only the
latest. A box's first change is followed by its form's "dirty" message, which replaces the change
when the throttle is still closed by a message just before (a click a few ms earlier): the typed
value never reaches the server. A user, who clicks the box before typing, is never that quick."""


def focus_box(page: Page, label: str):
    """Click into the box beside ``label``, as a user does before typing, and let viser's throttle open."""
    b = box(page, label)
    b.click()
    time.sleep(2 * VISER_THROTTLE_S)
    return b


def click(page: Page, name: str) -> None:
    page.get_by_role("button", name=name, exact=True).click()


def re_arm(page: Page, app) -> None:
    click(page, "Pause")
    click(page, "Reset")
    app.lab.wait_for(lambda s: s.iteration == 0 and not s.running)
    wait_shown_iteration(page, lambda n: n == 0)


FRAME_COUNTER = """(label) => {
  const text = [...document.querySelectorAll('p')].find(e => e.textContent.trim() === label);
  const box = text.parentElement;
  const c = window.__hvslabFrames = {srcs: 0, loads: 0};
  box.addEventListener('load', (e) => { if (e.target.tagName === 'IMG') c.loads++; }, true);
  new MutationObserver((ms) => { for (const m of ms) if (m.attributeName === 'src') c.srcs++; })
    .observe(box, {subtree: true, attributes: true, attributeFilter: ['src']});
  return true;
}"""


def test_page_shows_the_canvas_and_the_panels(page):
    canvas = page.locator("canvas").first
    canvas.wait_for(timeout=10_000)
    bbox = canvas.bounding_box()
    assert bbox and bbox["width"] > 200 and bbox["height"] > 200
    for text in (
        "Microscope image I",
        "Desired image I*",
        "Trial",
        "Gains",
        "Target pose (desired)",
        "Lighting",
        "Records",
    ):
        page.get_by_text(text, exact=True).first.wait_for(timeout=10_000)
    page.get_by_text(re.compile(r"^Error I − I\*")).first.wait_for(timeout=10_000)
    for tab, titles in (
        ("Motion", ("Stage velocities (Fig. 4a)", "Pose error (Fig. 4b)")),
        ("Convergence", ("e_I and e_G per pixel (Fig. 4c, log)",)),
        ("Light, focus", ("Light level", "G vs z (Fig. 3), marker at the current z")),
    ):
        page.get_by_role("tab", name=tab).click()
        for title in titles:
            page.locator(".u-title", has_text=title).first.wait_for(state="attached", timeout=10_000)
    page.get_by_role("tab", name="Motion").click()
    for name in ("Start", "Pause", "Step", "Reset", "Light step now", "Download CSV", "Save images (PNG)"):
        assert page.get_by_role("button", name=name, exact=True).is_visible()


def test_start_advances_the_iteration_and_the_image_changes(lab_app, page):
    _, app = lab_app
    re_arm(page, app)
    assert page.evaluate(FRAME_COUNTER, "Microscope image I")
    img = page.get_by_text("Microscope image I", exact=True).locator("xpath=..").locator("img").first
    src0 = img.get_attribute("src")
    click(page, "Start")
    n = wait_shown_iteration(page, lambda n: n >= 5)
    assert app.lab.snapshot().iteration >= n
    deadline = time.monotonic() + 20
    while page.evaluate("window.__hvslabFrames.loads") < 3:
        assert time.monotonic() < deadline, "the live image did not update in the browser"
        time.sleep(0.1)
    assert img.get_attribute("src") != src0
    click(page, "Pause")


def test_light_box_sets_the_lab_light_level(lab_app, page):
    _, app = lab_app
    light = focus_box(page, "Light level")  # right after the last test's click on Pause
    before = float(light.input_value())
    target = round(before + 0.03, 2)
    light.fill(f"{target:g}")
    s = app.lab.wait_for(lambda s: abs(s.light_level - target) < 1e-9, 10)
    assert s.config.light_level == pytest.approx(target)
    light = focus_box(page, "Light level")
    light.fill(f"{before:g}")
    app.lab.wait_for(lambda s: abs(s.light_level - before) < 1e-9, 10)


def test_light_step_now_during_a_trial_and_it_still_converges(lab_app, page):
    _, app = lab_app
    re_arm(page, app)
    app.panels.speed.value = 8.0  # slow enough that the click lands mid-trial on a loaded machine
    base = app.lab.wait_for(lambda s: s.iterations_per_s == 8.0).light_level
    click(page, "Start")
    wait_shown_iteration(page, lambda n: n >= 3)
    # Paused mid-trial for the click: at load 9 a click took over 7 s to land, after the trial's end.
    app.lab.post(Pause())
    app.lab.wait_for(lambda s: not s.running)
    click(page, "Light step now")
    s = app.lab.wait_for(lambda s: abs(s.light_level - base) > 0.1, 30)
    stepped_at = s.iteration
    assert not s.done and stepped_at >= 3, "the light step did not land mid-trial"
    click(page, "Start")
    app.panels.speed.value = 25.0
    # A picture for the README: a few iterations after the step, paused (the servo keeps no clock).
    s = app.lab.wait_for(lambda s: s.iteration >= stepped_at + 6 or s.done, 60)
    app.lab.post(Pause())  # at once: a click takes a while on a loaded machine
    s = app.lab.wait_for(lambda s: not s.running)
    save_screenshot(page, s.iteration)
    if not s.done:
        click(page, "Start")
    s = app.lab.wait_for(lambda s: s.done, 240)
    assert {round(r.light_level, 6) for r in s.records[stepped_at + 1 :]} == {round(s.light_level, 6)}
    assert s.records[0].light_level == base, "the records show the light step"
    assert s.converged, f"the trial did not converge after the light step: {s.stop_reason}"


def save_screenshot(page: Page, iteration: int) -> None:
    wait_shown_iteration(page, lambda n: n == iteration)
    for attempt in range(5):
        try:  # the status line is re-rendered now and then: a stale element is looked up again
            page.locator("strong", has_text=ITERATION).first.scroll_into_view_if_needed(timeout=5000)
            break
        except PlaywrightError as exc:
            if "not attached" not in str(exc) or attempt == 4:
                raise
    close_notifications(page)
    time.sleep(1.5)  # the plots' last throttled update, the 3D view's last frame
    SCREENSHOT.parent.mkdir(exist_ok=True)
    page.screenshot(path=str(SCREENSHOT))


def close_notifications(page: Page) -> None:
    for button in page.locator(".mantine-Notification-closeButton").all():
        try:
            button.click(timeout=1000)
        except Exception:
            pass


def test_records_download_as_csv_and_png(lab_app, page):
    _, app = lab_app
    s = app.lab.snapshot()
    if not s.records:
        click(page, "Step")
        s = app.lab.wait_for(lambda s: len(s.records) >= 1)
    with page.expect_download(timeout=30_000) as d:
        click(page, "Download CSV")
    path = d.value.path()
    lines = Path(path).read_text().strip().split("\n")
    assert d.value.suggested_filename.endswith(".csv")
    s = app.lab.snapshot()  # a trial that stopped ends with the pose after its last move
    assert lines[0].startswith("iteration,vx,vy,vz") and len(lines) == len(s.saved_records or s.records) + 1
    with page.expect_download(timeout=30_000) as d:
        click(page, "Save images (PNG)")
    data = Path(d.value.path()).read_bytes()
    assert d.value.suggested_filename.endswith(".png") and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_browsers_share_the_trial(lab_app, playwright, page):
    """Two browser windows on the one lab (a background tab would be throttled, as for a user)."""
    server, app = lab_app
    re_arm(page, app)
    ctx, profile = launch(playwright)
    try:
        other = open_lab(ctx, server, first=True)
        assert len(server.get_clients()) == 2
        assert shown_iteration(other) == 0
        # Each update reaches both: step from one browser, both show the new count.
        for k in range(1, 4):
            click(other if k % 2 else page, "Step")
            assert app.lab.wait_for(lambda s, k=k: s.iteration == k).iteration == k
            assert wait_shown_iteration(page, lambda n, k=k: n == k, timeout=15) == k
            assert wait_shown_iteration(other, lambda n, k=k: n == k, timeout=15) == k
        # Running, then paused: both end on the lab's count.
        click(other, "Start")
        wait_shown_iteration(page, lambda n: n >= 6)
        click(page, "Pause")
        s = app.lab.wait_for(lambda s: not s.running)
        assert wait_shown_iteration(page, lambda n: n == s.iteration) == s.iteration
        assert wait_shown_iteration(other, lambda n: n == s.iteration) == s.iteration
        # Another browser joining now gets the current state at once.
        late = open_lab(ctx, server)
        assert wait_shown_iteration(late, lambda n: n == s.iteration, timeout=10) == s.iteration
    finally:
        ctx.close()
        shutil.rmtree(profile, ignore_errors=True)
    # Closing browsers does not disturb the remaining one.
    deadline = time.monotonic() + 10
    while len(server.get_clients()) != 1:
        assert time.monotonic() < deadline, "closed browsers are still counted"
        time.sleep(0.1)
    n = shown_iteration(page)
    if app.lab.snapshot().done:
        click(page, "Reset")
        n = wait_shown_iteration(page, lambda k: k == 0)
    click(page, "Start")
    wait_shown_iteration(page, lambda k: k > n)
    click(page, "Pause")
    assert app.lab.alive


def _rotation(wxyz) -> np.ndarray:
    w, x, y, z = wxyz
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


POSE_LABELS = ("x (µm)", "y (µm)", "z (µm)", "rx (°)", "ry (°)", "rz (°)")


class Projection:
    """World (F, m) to page pixels with the browser's own camera (viser: OpenCV frame, wxyz
    camera-to-world), on the canvas' CSS box (viser may render it at a lower resolution)."""

    def __init__(self, server, page: Page):
        cam = next(iter(server.get_clients().values())).camera
        self.R, self.t = _rotation(cam.wxyz), np.asarray(cam.position)
        self.box = page.locator("canvas").first.bounding_box()
        self.f = (self.box["height"] / 2) / math.tan(cam.fov / 2)

    def __call__(self, p) -> np.ndarray:
        c = self.R.T @ (np.asarray(p, float) - self.t)
        b = self.box
        return np.array(
            [b["x"] + b["width"] / 2 + self.f * c[0] / c[2], b["y"] + b["height"] / 2 + self.f * c[1] / c[2]]
        )

    def extent(self, points) -> tuple[float, float, bool]:
        """Width and height (px) the points span on the page, and whether all are on the canvas."""
        uv = np.array([self(p) for p in points])
        b = self.box
        inside = bool(
            np.all(
                (uv[:, 0] >= b["x"])
                & (uv[:, 0] <= b["x"] + b["width"])
                & (uv[:, 1] >= b["y"])
                & (uv[:, 1] <= b["y"] + b["height"])
            )
        )
        return float(np.ptp(uv[:, 0])), float(np.ptp(uv[:, 1])), inside


def choose_view(page: Page, server, view: str) -> Projection:
    """Click a "3D view" button and wait until the browser reports the camera the lab set."""
    click(page, view)
    return settled_view(page, server)


def settled_view(page: Page, server) -> Projection:
    """The browser's camera once it has stopped moving."""
    client = next(iter(server.get_clients().values()))
    deadline = time.monotonic() + 15
    while True:
        time.sleep(0.5)
        before = np.array(client.camera.position)
        time.sleep(0.5)
        if np.allclose(before, client.camera.position, rtol=0, atol=1e-7):
            return Projection(server, page)
        assert time.monotonic() < deadline, "the camera never settled"


def die_and_target(app):
    from webapp.scene import die_transform
    from webapp.views import die_corners

    s, st = app.lab.statics, app.lab.snapshot()
    return (
        die_corners(s, die_transform(s, np.asarray(st.pose))),
        die_corners(s, die_transform(s, np.asarray(st.desired_pose))),
    )


def test_the_3d_view_frames_the_die_and_the_target_and_toggles_to_the_stage(lab_app, page):
    server, app = lab_app
    re_arm(page, app)
    die, target = die_and_target(app)
    shown = choose_view(page, server, "Die")
    w, h, inside = shown.extent(np.concatenate([die, target]))
    box = shown.box
    print(f"die view: die and target span {w:.0f} x {h:.0f} px of a {box['width']:.0f} x {box['height']:.0f} canvas")
    assert inside, "the die or its target is off the canvas"
    assert w > 0.6 * box["width"] or h > 0.6 * box["height"], "the die is not framed"
    shown = choose_view(page, server, "Stage")
    w, h, inside = shown.extent(die)
    geometry = app.lab.statics.geometry
    base = np.asarray(geometry.base_joints)
    assert shown.extent(base)[2] and shown.extent(np.asarray(app.lab.statics.T_Fc)[None, :3, 3])[2]
    assert w < 0.15 * box["width"], "the stage view shows more than the die"
    shown = choose_view(page, server, "Die")
    assert shown.extent(die)[0] > 0.5 * box["width"] or shown.extent(die)[1] > 0.5 * box["height"]


def test_reset_frames_the_die_view_again(lab_app, page):
    """Issue 19 item 7, re-walked: after Reset the camera kept the die view of the converged pose,
    and the die, back at its start, was cut at the canvas' edge. Reset frames it like a first load."""
    server, app = lab_app
    app.lab.post(ChoosePreset("paper-6dof"))  # a start off the target in all six axes
    try:
        re_arm(page, app)
        start = app.lab.snapshot().pose
        click(page, "Start")
        app.lab.wait_for(lambda s: s.done, 240)
        choose_view(page, server, "Die")  # the die where the trial took it
        click(page, "Reset")
        app.lab.wait_for(lambda s: s.iteration == 0 and s.pose == start)
        wait_shown_iteration(page, lambda n: n == 0)
        time.sleep(1.0)  # the scene's update, then the camera's
        shown = settled_view(page, server)
        die, target = die_and_target(app)
        w, h, inside = shown.extent(np.concatenate([die, target]))
        box = shown.box
        print(f"after Reset: die and target span {w:.0f} x {h:.0f} px of a {box['width']:.0f} x {box['height']:.0f}")
        assert inside, "after Reset the die or its target is off the canvas"
        assert w > 0.6 * box["width"] or h > 0.6 * box["height"], "after Reset the die is not framed"
    finally:
        app.lab.post(ChoosePreset("paper-compare"))
        re_arm(page, app)


def drag_x_arrow(page: Page, app, shown: Projection, frac: float, pixels: float) -> np.ndarray:
    """Grab the target's x arrow at ``frac`` of its length, drag it ``pixels`` along itself on
    screen and release; the target's change (m, rad)."""
    before = np.asarray(app.lab.sync().desired_pose)
    origin = np.asarray(app.scene.gizmo.position)
    o, ahead = shown(origin), shown(origin + (1e-3, 0, 0))
    along = (ahead - o) / np.linalg.norm(ahead - o)
    length = app.scene.style.move_gizmo_px  # a fixed-size gizmo: its arrows are this long on screen
    u0, v0 = o + along * frac * length
    page.mouse.move(u0, v0)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(u0 + along[0] * pixels * k / 10, v0 + along[1] * pixels * k / 10)
        time.sleep(0.03)
    page.mouse.up()
    try:
        after = app.lab.wait_for(lambda snap: snap.desired_pose != tuple(before), timeout=5).desired_pose
    except TimeoutError:
        pytest.fail(f"a drag on the x arrow at {frac:.0%} of its length did not change the target")
    return np.asarray(after) - before


def test_dragging_the_gizmo_with_the_mouse_moves_the_target(lab_app, page):
    """Real mouse drags on the target's x arrow (no Python call into its callbacks): a few µm per
    pixel, nothing but x changes (no rotation ring caught), and the pose boxes follow."""
    server, app = lab_app
    re_arm(page, app)
    try:
        # Before: the x arrow was 25 px long, a grab at 40% or 55% of it turned ry by 3.48°, and a
        # pixel moved x by 335 µm. 1400 x 900: the 3D view is ~490 px wide.
        rates = {}
        for view, frac, most in (("Die", 0.4, 30.0), ("Die", 0.85, 30.0), ("Field", 0.6, 12.0)):
            app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
            app.lab.sync()
            shown = choose_view(page, server, view)
            moved = drag_x_arrow(page, app, shown, frac, 40.0)
            rates[view] = moved[0] * 1e6 / 40.0
            assert np.allclose(moved[1:3], 0, atol=1e-7) and np.allclose(moved[3:], 0, atol=1e-7), moved
            assert 0 < rates[view] <= most, f"{view} view: {rates[view]:.1f} µm per pixel"
        print("µm of x per pixel of drag: " + ", ".join(f"{v} view {r:.1f}" for v, r in rates.items()))
        s_after = app.lab.snapshot()
        assert app.lab.alive and app.lab.statics.limits.violation(s_after.desired_pose) == ""
        want = np.asarray(s_after.desired_pose) / POSE_UNITS
        deadline = time.monotonic() + 10
        while True:
            shown_values = [float(box(page, label).input_value()) for label in POSE_LABELS]
            if np.allclose(shown_values, want, atol=0.02):
                break
            assert time.monotonic() < deadline, f"the pose boxes show {shown_values}, the target is {want}"
            time.sleep(0.2)
    finally:
        app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
        app.lab.sync()
        choose_view(page, server, "Die")


def test_a_fine_drag_moves_the_target_a_few_um_per_pixel(lab_app, page):
    """Issue 19 item 7: with "Fine drag" ticked in the page, a real mouse drag on the x arrow in the
    die view moves the target a tenth as far as without (measured: ~28 µm per pixel without)."""
    from webapp.drag import FINE_SCALE

    server, app = lab_app
    re_arm(page, app)
    label = page.locator("label").filter(has_text=re.compile(r"^Fine drag")).first
    fine = page.locator(f"[id='{label.get_attribute('for')}']")
    fine = fine if fine.get_attribute("type") == "checkbox" else fine.locator("input[type=checkbox]")
    rates = {}
    try:
        for mode in ("full", "fine"):
            if mode == "fine":
                fine.check()
                deadline = time.monotonic() + 5
                while app.drag.scale != FINE_SCALE:
                    assert time.monotonic() < deadline, "the Fine drag box never reached the lab"
                    time.sleep(0.1)
            app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
            app.lab.sync()
            shown = choose_view(page, server, "Die")
            moved = drag_x_arrow(page, app, shown, 0.6, 40.0)
            assert np.allclose(moved[1:], 0, atol=1e-7), moved
            rates[mode] = moved[0] * 1e6 / 40.0
        print(f"µm of x per pixel of drag, die view: {rates['full']:.1f}, fine {rates['fine']:.2f}")
        assert 0 < rates["fine"] <= 5.0
        assert rates["fine"] == pytest.approx(FINE_SCALE * rates["full"], rel=0.35)
    finally:
        if fine.is_checked():
            fine.uncheck()
        app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
        app.lab.sync()


def test_the_target_ghost_stands_out_against_the_die(lab_app, page, tmp_path):
    """A target 1 mm along x, level with the die: its cyan ghost covers a good part of the canvas
    (before: 0.35 opacity blue over a die of ~10 px)."""
    server, app = lab_app
    re_arm(page, app)
    start = np.asarray(app.lab.snapshot().pose)
    try:
        app.lab.post(SetDesiredPose(tuple(start + (1e-3, 0, 0, 0, 0, 0)), origin="test"))
        app.lab.sync()
        shown = choose_view(page, server, "Die")
        close_notifications(page)
        time.sleep(1.0)
        b = shown.box
        path = tmp_path / "die-view.png"
        page.screenshot(path=str(path), clip={"x": b["x"], "y": b["y"], "width": b["width"], "height": b["height"]})
        from PIL import Image

        rgb = np.asarray(Image.open(path).convert("RGB")).astype(int)
        r, g, bl = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        # Tinted cyan: the grey die shows r = g = b, the blue-grey background g - r < 15.
        cyan = (g - r > 30) & (bl - r > 30)
        print(f"cyan ghost pixels: {cyan.mean():.1%} of the canvas")
        assert cyan.mean() > 0.08, f"the ghost covers {cyan.mean():.2%} of the 3D view"
    finally:
        app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
        app.lab.sync()


def test_a_lab_with_an_access_token_opens_only_from_its_url(playwright):
    """What ``hvslab serve --host 0.0.0.0`` does, on loopback: the page needs the printed URL's
    token once, then its cookie carries it (the websocket and a second tab)."""
    from webapp.access import AccessPolicy, guarded_server
    from webapp.app import AppSettings, build_app
    from webapp.lab.settings import LabSettings

    server = guarded_server("127.0.0.1", 0, AccessPolicy(token="a-test-token-of-24-chars"))
    app = build_app(
        server, AppSettings(lab=LabSettings(scenario="paper-compare", iterations_per_s=None, compute_z_sweep=False))
    )
    ctx, profile = launch(playwright)
    try:
        base = f"http://127.0.0.1:{server.get_port()}"
        page = ctx.pages[0]
        assert page.goto(base + "/").status == 403
        time.sleep(1.0)
        assert not server.get_clients()
        assert page.goto(base + "/?token=a-test-token-of-24-chars").status == 200
        page.get_by_role("button", name="Start", exact=True).wait_for(timeout=30_000)
        other = ctx.new_page()
        assert other.goto(base + "/").status == 200
        other.get_by_role("button", name="Start", exact=True).wait_for(timeout=30_000)
        assert len(server.get_clients()) == 2
    finally:
        ctx.close()
        shutil.rmtree(profile, ignore_errors=True)
        app.close()
        server.stop()


OPEN_WEBSOCKET = """async ([url, protocol]) => await new Promise((done) => {
  const ws = new WebSocket(url, [protocol]);
  ws.onopen = () => { ws.close(); done("opened"); };
  ws.onerror = () => done("refused");
  setTimeout(() => done("timeout"), 10000);
})"""


def test_a_page_of_another_origin_cannot_open_the_lab_websocket(lab_app, browser):
    """The attack of issue 19: a page from elsewhere, open in the user's browser, connects to the
    lab. Elsewhere is another local server here (127.0.0.1, another port: chromium itself keeps
    public pages from loopback addresses)."""
    import http.server
    import threading

    import viser

    class Blank(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(b"<title>another site</title>")

        def log_message(self, *args):
            pass

    other = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Blank)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    server, _ = lab_app
    url, protocol = f"ws://127.0.0.1:{server.get_port()}", f"viser-v{viser.__version__}"
    page = browser.new_page()
    try:
        page.goto(f"http://127.0.0.1:{other.server_address[1]}/")
        assert page.evaluate(OPEN_WEBSOCKET, [url, protocol]) == "refused"
        page.goto(f"http://127.0.0.1:{server.get_port()}/")  # the lab's own page may
        assert page.evaluate(OPEN_WEBSOCKET, [url, protocol]) == "opened"
    finally:
        page.close()
        other.shutdown()
        other.server_close()
