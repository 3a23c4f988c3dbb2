"""Real-browser regressions of issue 19 (items 1-5, 8, 11) and the configuration file of issue 16:
typed numbers, controls that show the lab's state, the final error, current images, past
trials, readable plots. Same launch helpers and skip rules as :mod:`tests.webapp.test_browser`.
"""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.servo.config import TrialConfig
from tests.webapp.conftest import start_app
from tests.webapp.test_browser import (  # noqa: F401  (fixtures: browser, playwright)
    Page,
    box,
    browser,
    click,
    close_notifications,
    focus_box,
    open_lab,
    playwright,
    pytestmark,  # skipped, each test reported, without chromium or Playwright
    wait_shown_iteration,
)
from webapp.lab.commands import ChoosePreset, Pause, Reset, SetDesiredPose
from webapp.panels.number_box import SETTLE_S

ROOT = Path(__file__).resolve().parents[2]
SHOTS = Path("/tmp/hvslab-browser-controls")


@pytest.fixture(scope="module")
def lab_app():
    server, app = start_app(scenario="paper-6dof", compute_z_sweep=True)
    yield server, app
    app.close()
    server.stop()


@pytest.fixture(scope="module")
def page(lab_app, browser) -> Page:  # noqa: F811
    server, _ = lab_app
    return open_lab(browser, server, first=True)


def shot(page: Page, name: str) -> None:
    SHOTS.mkdir(exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"))


def exact(label: str) -> re.Pattern:
    return re.compile(f"^{re.escape(label)}$")


def dropdown(page: Page, label: str):
    uuid = page.locator("label").filter(has_text=exact(label)).first.get_attribute("for")
    return page.locator(f"[id='{uuid}']")


def type_slowly(page: Page, label: str, text: str, then: str | None = None) -> None:
    """Select the box's text and type ``text`` key by key, as a user does (80 ms a key)."""
    b = focus_box(page, label)
    b.press("Control+a")
    if text:
        b.press_sequentially(text, delay=80)
    else:
        b.press("Backspace")
    if then:
        b.press(then)


VISER_NOTICES = ("Software WebGL rendering detected",)
"""viser's own notifications (the client's, shown whenever it detects them), not the lab's."""


def toasts(page: Page) -> list[str]:
    """The titles of the lab's notifications on the page."""
    titles = (t.strip() for t in page.locator(".mantine-Notification-title").all_inner_texts())
    return [t for t in titles if t not in VISER_NOTICES]


def wait_until(predicate, timeout: float = 10.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        out = predicate()
        if out:
            return out
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def image_pixels(page: Page, label: str) -> np.ndarray:
    """What the browser shows of one of the three images (grey, as rendered)."""
    img = page.get_by_text(label, exact=True).locator("xpath=..").locator("img").first
    png = img.screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE).astype(float)


def status(page: Page) -> str:
    return page.locator("strong", has_text=re.compile(r"^Iteration \d+$")).first.locator("xpath=../..").inner_text()


def test_images_are_current_at_first_load_and_after_reset(lab_app, browser):  # noqa: F811
    """Issue 19 item 4: black images at first load; the converged frame kept after Reset."""
    server, app = lab_app
    app.lab.wait_for(lambda s: s.busy is None and s.z_sweep is not None, 30)
    page = open_lab(browser, server)
    try:
        first = image_pixels(page, "Microscope image I")
        assert first.mean() > 20, "the live image is black at first load"
        with page.expect_download(timeout=30_000) as d:
            click(page, "Save images (PNG)")
        png = cv2.imread(d.value.path(), cv2.IMREAD_GRAYSCALE)
        assert png[40:480, 10:640].mean() > 20, "the PNG saved at iteration 0 has a black live image"
        for k in range(1, 6):
            click(page, "Step")
            wait_shown_iteration(page, lambda n, k=k: n == k, 30)
        time.sleep(1.0)
        stepped = image_pixels(page, "Microscope image I")
        assert np.abs(stepped - first).mean() > 3, "five iterations later the live image should differ"
        click(page, "Reset")
        wait_shown_iteration(page, lambda n: n == 0)
        time.sleep(1.0)
        after = image_pixels(page, "Microscope image I")
        shot(page, "after-reset")
        assert np.abs(after - first).mean() < 0.3 * np.abs(after - stepped).mean(), "Reset kept the old frame"
    finally:
        page.close()


def run_buttons(page: Page) -> list:
    return [page.get_by_role("button", name=n, exact=True).bounding_box() for n in ("Start", "Pause", "Random start")]


def test_the_final_status_is_the_trial_the_cli_reports(lab_app, page):
    """Issue 19 item 3 (and item 8's doubled "converged: converged"): the status line and the
    downloaded CSV's last row give the pose error after the last move, as ``hvslab trial
    --scenario paper-6dof --json`` does."""
    _, app = lab_app
    click(page, "Reset")
    wait_shown_iteration(page, lambda n: n == 0)
    assert app.lab.snapshot().iterations_per_s is None  # as fast as possible
    buttons = run_buttons(page)
    click(page, "Start")
    s = app.lab.wait_for(lambda s: s.done, 240)
    wait_shown_iteration(page, lambda n: n == s.iteration)
    text = wait_until(lambda: "final error" in status(page) and status(page), what="the final status")
    shot(page, "final-status")
    assert run_buttons(page) == buttons, "the status line grew and moved the buttons below it"
    m = re.search(r"final error \(true\) x (\S+) y (\S+) z (\S+) µm · rx (\S+) ry (\S+) rz (\S+) °", text)
    assert m, text
    shown = [float(v) for v in m.groups()]
    out = subprocess.run(
        # the lab's rig, TrialConfig()'s, not the command line's default bench rig
        [
            sys.executable,
            "-m",
            "hvslab",
            "trial",
            "--scenario",
            "paper-6dof",
            "--ideal",
            "--preset",
            "ideal-gaussian",
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    cli = json.loads(out.stdout.strip().splitlines()[-1])
    want = list(cli["final_error"].values())
    assert s.iteration == cli["iterations"] and s.converged == cli["converged"]
    assert np.allclose(shown[:3], want[:3], atol=6e-4) and np.allclose(shown[3:], want[3:], atol=6e-5), (shown, want)
    assert "converged: converged" not in text
    with page.expect_download(timeout=30_000) as d:  # and so does the CSV's last row
        click(page, "Download CSV")
    rows = list(csv.DictReader(open(d.value.path(), newline="")))
    last = [float(rows[-1][k]) for k in ("x_um", "y_um", "z_um", "rx_deg", "ry_deg", "rz_deg")]
    assert len(rows) == s.iteration + 1 and np.allclose(last, want, rtol=0, atol=1e-9), (last, want)
    wait_until(lambda: any(t.startswith("Received") for t in toasts(page)), what="viser's download notice")
    close_notifications(page)  # it stays until closed; the next tests count notices
    page.get_by_role("tab", name="Convergence").click()
    time.sleep(1.0)
    shot(page, "converged-log-plots")
    page.get_by_role("tab", name="Motion").click()


def test_typed_numbers_apply_once_as_typed(lab_app, page):
    """Issue 19 item 1: each keystroke applied and clamped ("0.5" gave 0.52, "250" three targets,
    "1e309" 1309 µm, "abc" a blank box and no message)."""
    _, app = lab_app
    app.lab.post(Pause())
    app.lab.post(Reset())
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    app.lab.sync()
    close_notifications(page)
    type_slowly(page, "Light level", "0.5")
    s = app.lab.wait_for(lambda s: s.light_level == 0.5, 10)
    time.sleep(1.0)
    assert box(page, "Light level").input_value() == "0.5" and app.lab.snapshot().light_level == 0.5
    assert toasts(page) == [], toasts(page)

    before = app.lab.snapshot().trial_id  # at iteration 0 each new target re-arms the trial
    type_slowly(page, "x (µm)", "250")
    s = app.lab.wait_for(lambda s: s.desired_pose[0] != 0.0, 10)
    time.sleep(1.0)
    assert s.desired_pose[0] == pytest.approx(250e-6, abs=1e-12)
    assert app.lab.snapshot().trial_id == before + 1, "one target, not one per keystroke"

    cases = (
        ("x (µm)", "1e309", "250"),
        ("Light level", "-1e9", "0.5"),
        ("λ", "abc", "20"),
        ("λ", "", "20"),
        ("Step at iteration", "2.5", "8"),
    )
    for label, typed, kept in cases:
        close_notifications(page)
        type_slowly(page, label, typed)
        wait_until(lambda label=label: toasts(page) == [f"{label}: refused"], what=f"one refusal for {label}")
        wait_until(lambda label=label, kept=kept: box(page, label).input_value() == kept, what=f"{label} reverted")
    shot(page, "refused")
    s = app.lab.snapshot()
    assert s.desired_pose[0] == pytest.approx(250e-6) and s.light_level == 0.5 and s.gains.lam == 20.0

    type_slowly(page, "Light level", "0.8", then="Enter")
    app.lab.wait_for(lambda s: s.light_level == 0.8, 10)
    type_slowly(page, "Light level", "1")
    type_slowly(page, "x (µm)", "0")
    app.lab.wait_for(lambda s: s.light_level == 1.0 and s.desired_pose[0] == 0.0, 10)


def choose(page: Page, label: str, option: str) -> None:
    dropdown(page, label).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_controls_show_the_lab_state_after_a_refusal_and_a_reload(lab_app, browser, page):  # noqa: F811
    """Issue 19 item 2: the method dropdown kept a refused method (also after a reload); after
    Random start the preset still read "paper-light" and its light step carried over."""
    server, app = lab_app
    app.lab.post(Pause())
    app.lab.post(SetDesiredPose((0.0, 0.0, 0.0, 0.0, np.radians(3.0), 0.0), origin="test"))
    app.lab.sync()
    close_notifications(page)
    choose(page, "Method", "intensity")
    wait_until(lambda: "Refused" in toasts(page), what="the refusal")
    wait_until(lambda: dropdown(page, "Method").input_value() == "hybrid", what="the method dropdown to revert")
    assert app.lab.snapshot().config.method == "hybrid"
    page.reload()
    page.get_by_role("button", name="Start", exact=True).wait_for(timeout=30_000)
    assert dropdown(page, "Method").input_value() == "hybrid"

    choose(page, "Start preset", "paper-light")
    s = app.lab.wait_for(lambda s: s.config.scenario.name == "paper-light" and s.light_schedule != ())
    page.get_by_text(re.compile(r"^paper-light: Sec. IV-D")).wait_for(timeout=10_000)  # as a user sees it
    before = page.get_by_role("button", name="Random start", exact=True).bounding_box()
    click(page, "Random start")
    s = app.lab.wait_for(lambda s: s.config.scenario.name == "random", 20)
    after = page.get_by_role("button", name="Random start", exact=True).bounding_box()
    assert before == after, "the preset's note moved the Random start button"
    assert s.light_schedule == ()
    wait_until(lambda: dropdown(page, "Start preset").input_value() == "random", what="the preset to say random")
    assert "light steps:" not in status(page)
    page.reload()
    page.get_by_role("button", name="Start", exact=True).wait_for(timeout=30_000)
    assert dropdown(page, "Start preset").input_value() == "random"
    shot(page, "random-start")
    choose(page, "Start preset", "paper-6dof")
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    app.lab.wait_for(lambda s: s.config.scenario.name == "paper-6dof" and s.desired_pose == (0.0,) * 6)


def test_past_trials_stay_downloadable_without_records_on_disk(lab_app, page):
    """Issue 19 item 5: with --no-records, Download CSV after Reset gave only the header."""
    _, app = lab_app
    assert app.lab.settings.records_dir is None
    click(page, "Reset")
    wait_shown_iteration(page, lambda n: n == 0)
    for k in range(1, 4):
        click(page, "Step")
        wait_shown_iteration(page, lambda n, k=k: n == k, 30)
    trial = app.lab.snapshot().trial_id
    click(page, "Reset")
    wait_shown_iteration(page, lambda n: n == 0)
    past = dropdown(page, "Past trials")
    wait_until(lambda: past.input_value().startswith(f"hvslab-trial{trial}-"), what="the trial listed")
    with page.expect_download(timeout=30_000) as d:
        click(page, "Download past trial")
    lines = Path(d.value.path()).read_text().strip().split("\n")
    assert d.value.suggested_filename == past.input_value() and len(lines) == 4


def upload_bad_then_good(page: Page, button: str, bad: Path, good: Path, refusal: str) -> None:
    """Upload ``bad`` through the button (one ``refusal`` notification), then ``good``."""
    close_notifications(page)
    for path in (bad, good):
        with page.expect_file_chooser() as chooser:
            click(page, button)
        chooser.value.set_files(str(path))
        if path is bad:
            wait_until(lambda: toasts(page) == [refusal], what="one refusal")


def test_the_configuration_saves_and_loads_as_toml(lab_app, page, tmp_path):
    """Issue 16 item 6: the lab saves and loads the TOML file a trial is configured by."""
    _, app = lab_app
    app.lab.post(ChoosePreset("paper-6dof"))  # whatever the tests before left
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    app.lab.sync()
    with page.expect_download(timeout=30_000) as d:
        click(page, "Save configuration (TOML)")
    text = Path(d.value.path()).read_text()
    saved = TrialConfig.from_toml(text)
    assert saved == app.lab.snapshot().config
    type_slowly(page, "λ", "12")
    app.lab.wait_for(lambda s: s.gains.lam == 12.0)
    bad = tmp_path / "bad.toml"
    bad.write_text("[law]\nmethod = 'magic'\n")
    good = tmp_path / "good.toml"
    good.write_text(text)
    upload_bad_then_good(page, "Load configuration (TOML)", bad, good, "Configuration refused")
    s = app.lab.wait_for(lambda s: s.gains.lam == 20.0, 20)
    assert s.config == saved.updated(light_steps=())
    wait_until(lambda: box(page, "λ").input_value() == "20", what="λ to show the loaded gain")


def test_plots_are_tall_readable_and_each_reachable(lab_app, page):
    """Issue 19 item 8: plots ~40 px high, G vs z below the fold, the preset's tooltip over the buttons."""
    tabs = {
        "Motion": ("Stage velocities (Fig. 4a)", "Pose error (Fig. 4b)"),
        "Convergence": ("|Pose error|, log: the convergence", "e_I and e_G per pixel (Fig. 4c, log)"),
        "Light, focus": ("Light level", "G vs z (Fig. 3), marker at the current z"),
    }
    viewport = page.viewport_size
    for tab, titles in tabs.items():
        page.get_by_role("tab", name=tab).click()
        time.sleep(0.5)
        for title in titles:
            t = page.locator(".u-title", has_text=exact(title)).first
            t.wait_for(state="visible", timeout=10_000)
            plot = t.locator("xpath=..")
            canvas = plot.locator("canvas").first.bounding_box()
            assert canvas and canvas["height"] >= 200, (title, canvas)
            assert canvas["y"] + canvas["height"] <= viewport["height"], f"{title} is below the fold"
        shot(page, f"plots-{tab.split(',')[0].lower()}")
    page.get_by_role("tab", name="Motion").click()


def test_no_tooltip_covers_the_run_buttons(lab_app, page):
    """Issue 19 item 8: the "Start preset" tooltip opened over the Start-Reset buttons; re-walked,
    so did those of the 3D view buttons, "3D view live" and "Fine drag", just below them (viser
    opens a hint above its widget)."""
    page.locator("label").filter(has_text=exact("Method")).first.scroll_into_view_if_needed()
    page.get_by_role("button", name="Start", exact=True).scroll_into_view_if_needed()
    names = ("Start", "Pause", "Step", "Reset")
    buttons = [page.get_by_role("button", name=n, exact=True).bounding_box() for n in names]
    below = [(label, dropdown(page, label)) for label in ("3D view live", "Fine drag (×0.1)", "Method", "Start preset")]
    below += [(view, page.get_by_role("button", name=view, exact=True)) for view in ("Die", "Field", "Stage")]
    for label, widget in below:
        widget.hover()
        time.sleep(1.0)  # viser opens a hint after 0.5 s
        for tip in page.locator("[role=tooltip]").all():
            r = tip.bounding_box()
            for name, b in zip(names, buttons):
                assert r is None or not (
                    r["x"] < b["x"] + b["width"]
                    and b["x"] < r["x"] + r["width"]
                    and r["y"] < b["y"] + b["height"]
                    and b["y"] < r["y"] + r["height"]
                ), f"the {label} tooltip covers {name}"
        page.mouse.move(900, 950)  # off the panel: the tooltip closes
        time.sleep(0.3)


def test_the_users_sample_is_uploaded_onto_a_die_of_the_typed_size(lab_app, page, tmp_path):
    """Issue 19 item 11: a text file named .png is refused with one notification; a PNG becomes the die."""
    _, app = lab_app
    app.lab.post(Pause())
    bad = tmp_path / "notes.png"
    bad.write_text("not an image\n")
    good = tmp_path / "chip.png"
    rng = np.random.default_rng(3)
    cv2.imwrite(str(good), cv2.GaussianBlur((rng.random((120, 200)) * 255).astype(np.uint8), (0, 0), 2))
    before, old_die = app.lab.snapshot(), app.lab.statics.die
    type_slowly(page, "Die size W, H (mm)", "12, 6", then="Tab")  # larger: any start that fills the view still does
    upload_bad_then_good(page, "Load die image", bad, good, "Sample refused")
    s = app.lab.wait_for(lambda s: s.die_version == before.die_version + 1, 30)
    die = app.lab.statics.die
    assert s.trial_id == before.trial_id + 1 and die is not old_die and die.spec.width_m == 12e-3
    wait_until(lambda: app.scene.statics.die is app.lab.statics.die, what="the scene's die to be redrawn")
    shot(page, "sample-uploaded")


def test_a_bad_die_size_is_refused_as_it_is_typed(lab_app, page):
    """Issue 19 item 1's rule, re-walked on the die size box: "abc" and "0.1, 6" were kept
    silently, to be refused only at the next upload. Now each is one notification at once, and
    the box shows the size in force again."""
    label = "Die size W, H (mm)"
    type_slowly(page, label, "12, 6", then="Enter")
    wait_until(lambda: box(page, label).input_value() == "12, 6", what="the die size typed")
    for typed in ("abc", "0.1, 6"):
        close_notifications(page)
        type_slowly(page, label, typed)
        wait_until(lambda: toasts(page) == [f"{label}: refused"], what=f"one refusal of {typed!r}")
        wait_until(lambda: box(page, label).input_value() == "12, 6", what="the die size reverted")
    assert lab_app[1].panels.sample_file.die_size.value == pytest.approx((12e-3, 6e-3))


def test_enter_applies_a_typed_number_at_once(lab_app, page):
    """Issue 19 items 1 and 9: Enter commits the typed value (the latency benchmark times from
    it). The x box's typing pause is made 60 s here, so only Enter can apply "20" within 10 s."""
    _, app = lab_app
    app.lab.post(Pause())
    app.lab.post(Reset())
    app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
    app.lab.sync()
    x = app.panels.desired[0]
    x.settle_s = 60.0
    try:
        type_slowly(page, "x (µm)", "20", then="Enter")
        s = app.lab.wait_for(lambda s: s.desired_pose[0] != 0.0, 10)
        assert s.desired_pose[0] == pytest.approx(20e-6, abs=1e-12)
        assert not x.pending
    finally:
        x.settle_s = SETTLE_S
        app.lab.post(SetDesiredPose((0.0,) * 6, origin="test"))
        app.lab.sync()


def test_the_bench_folder_switches_the_lens_and_the_disturbances_and_both_errors_show(browser):  # noqa: F811
    """Issue 17 item 7: the Bench folder's preset and disturbance profile reach the trial, and the
    status line gives the true error and the stage sensors' one. A lab of its own: the other
    tests leave a user's die whose coarse texture the physical lens cannot measure m on."""
    from core.hardware.disturbances import BENCH

    server, app = start_app(scenario="paper-6dof")
    page = open_lab(browser, server)
    try:
        close_notifications(page)
        choose(page, "Microscope", "paper-zoom")
        app.lab.wait_for(lambda s: s.config.microscope.preset == "paper-zoom", 60)
        label = page.locator("label").filter(has_text=exact("Bench disturbances")).first
        tick = page.locator(f"[id='{label.get_attribute('for')}']")
        (tick if tick.get_attribute("type") == "checkbox" else tick.locator("input[type=checkbox]")).check()
        app.lab.wait_for(lambda s: s.config.bench == BENCH, 60)
        wait_until(lambda: float(box(page, "Flicker (%)").input_value()) == BENCH.flicker * 100, what="flicker")
        click(page, "Start")
        text = wait_until(
            lambda: "stage sensors x" in status(page) and "error (true) x" in status(page) and status(page),
            timeout=60,
            what="both errors in the status",
        )
        shot(page, "bench-folder")
        assert re.search(r"stage sensors x \S+ y \S+ z \S+ µm", text), text
        assert dropdown(page, "Microscope").input_value() == "paper-zoom"
    finally:
        page.close()
        app.close()
        server.stop()
