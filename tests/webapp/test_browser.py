"""Real-browser tests: Playwright driving Debian chromium (software WebGL) against the lab.

Each test is skipped (and reported) when chromium or Playwright is missing, except under CI=true,
where that is a failure. The recipe is in this file: chromium's flags (CHROMIUM_ARGS), waiting for
the client (open_lab), finding viser's widgets (slider). HVSLAB_CHROMIUM names another chromium.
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

from core.servo.loop import POSE_UNITS
from tests.webapp.conftest import start_app
from webapp.lab import Pause, SetDesiredPose

CHROMIUM = os.environ.get("HVSLAB_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader"]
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
    ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 900})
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


def slider(page: Page, label: str):
    """viser renders <label for=UUID> and the slider root with id=UUID: find the label, then its slider."""
    uuid = page.locator("label", has_text=label).first.get_attribute("for")
    return page.locator(f"[id='{uuid}']").get_by_role("slider")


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
    box = canvas.bounding_box()
    assert box and box["width"] > 200 and box["height"] > 200
    for text in ("Microscope image I", "Desired image I*", "Trial", "Gains", "Target pose (desired)", "Lighting",
                 "Records"):
        page.get_by_text(text, exact=True).first.wait_for(timeout=10_000)
    page.get_by_text(re.compile(r"^Error I − I\*")).first.wait_for(timeout=10_000)
    for title in ("Stage velocities (Fig. 4a)", "Pose error (Fig. 4b)", "e_I and e_G per pixel (Fig. 4c, log)",
                  "Light level", "G vs z (Fig. 3), marker at the current z"):
        page.locator(".u-title", has_text=title).first.wait_for(state="attached", timeout=10_000)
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


def test_light_slider_sets_the_lab_light_level(lab_app, page):
    _, app = lab_app
    light = slider(page, "Light level")
    before = float(light.get_attribute("aria-valuenow"))
    light.focus()
    for _ in range(3):
        light.press("ArrowRight")
    target = round(before + 0.03, 2)
    s = app.lab.wait_for(lambda s: abs(s.light_level - target) < 1e-9, 10)
    assert s.config.light_level == pytest.approx(target)
    light.focus()
    for _ in range(3):
        light.press("ArrowLeft")
    app.lab.wait_for(lambda s: abs(s.light_level - before) < 1e-9, 10)


def test_light_step_now_during_a_trial_and_it_still_converges(lab_app, page):
    _, app = lab_app
    re_arm(page, app)
    app.panels.speed.value = 8.0  # slow enough that the click lands mid-trial on a loaded machine
    base = app.lab.wait_for(lambda s: s.iterations_per_s == 8.0).light_level
    click(page, "Start")
    wait_shown_iteration(page, lambda n: n >= 3)
    click(page, "Light step now")
    s = app.lab.wait_for(lambda s: abs(s.light_level - base) > 0.1, 10)
    stepped_at = s.iteration
    assert not s.done, "the trial ended before the light step arrived"
    app.panels.speed.value = 25.0
    # A picture for the README: a few iterations after the step, paused (the servo keeps no clock).
    s = app.lab.wait_for(lambda s: s.iteration >= stepped_at + 6 or s.done, 60)
    app.lab.post(Pause())  # at once: a click takes a while on a loaded machine
    s = app.lab.wait_for(lambda s: not s.running)
    save_screenshot(page, s.iteration)
    if not s.done:
        click(page, "Start")
    s = app.lab.wait_for(lambda s: s.done, 240)
    assert {round(r.light_level, 6) for r in s.records[stepped_at + 1:]} == {round(s.light_level, 6)}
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
    assert lines[0].startswith("iteration,vx,vy,vz") and len(lines) == len(app.lab.snapshot().records) + 1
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
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


POSE_LABELS = ("x (µm)", "y (µm)", "z (µm)", "rx (°)", "ry (°)", "rz (°)")


def test_dragging_the_gizmo_with_the_mouse_moves_the_target(lab_app, page):
    """A real mouse drag on the target gizmo (no Python call into its callbacks): the lab takes
    the new target, keeps it servoable (clamped with a notice if need be) and the sliders follow."""
    server, app = lab_app
    re_arm(page, app)
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    before = app.lab.sync().desired_pose
    cam = next(iter(server.get_clients().values())).camera  # viser: OpenCV frame, wxyz camera-to-world
    R, t = _rotation(cam.wxyz), np.asarray(cam.position)
    box = page.locator("canvas").first.bounding_box()
    f = (box["height"] / 2) / math.tan(cam.fov / 2)

    def screen(p):
        c = R.T @ (np.asarray(p) - t)
        return box["x"] + box["width"] / 2 + f * c[0] / c[2], box["y"] + box["height"] / 2 + f * c[1] / c[2]

    g = app.scene.gizmo
    Rg, pg, s = _rotation(g.wxyz), np.asarray(g.position), app.scene.style.gizmo_scale_m
    try:
        for frac in (0.55, 0.7, 0.85, 1.0):  # points along the gizmo's x handle, dragged outwards
            (u0, v0), (u1, v1) = screen(pg + Rg @ (frac * s, 0, 0)), screen(pg + Rg @ ((frac + 0.4) * s, 0, 0))
            page.mouse.move(u0, v0)
            page.mouse.down()
            for k in range(1, 11):
                page.mouse.move(u0 + (u1 - u0) * k / 10, v0 + (v1 - v0) * k / 10)
                time.sleep(0.03)
            page.mouse.up()
            try:
                s_after = app.lab.wait_for(lambda snap: snap.desired_pose != before, timeout=5)
                break
            except TimeoutError:
                continue
        else:
            pytest.fail("no mouse drag on the gizmo changed the target")
        assert app.lab.alive and app.lab.statics.limits.violation(s_after.desired_pose) == ""
        want = np.asarray(s_after.desired_pose) / POSE_UNITS
        deadline = time.monotonic() + 10
        while True:
            shown = [float(slider(page, label).get_attribute("aria-valuenow")) for label in POSE_LABELS]
            if np.allclose(shown, want, atol=0.02):
                break
            assert time.monotonic() < deadline, f"the sliders show {shown}, the target is {want}"
            time.sleep(0.2)
    finally:
        app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
        app.lab.sync()
