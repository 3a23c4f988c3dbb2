"""Real-browser regression of the plots' geometry (issue 19 item 8, re-walked): the plot area
(uPlot's ``.u-over``) was 96 x 150 px of a 282 x 230 canvas, the top tick labels were cut off and
the log axes labelled their floor (1e-4 µm, 1e-6°) "0". Same launch helpers and skip rules as
:mod:`tests.webapp.test_browser`.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from tests.webapp.test_browser import (  # noqa: F401  (fixtures: browser, playwright)
    Page,
    browser,
    click,
    close_notifications,
    open_lab,
    playwright,
    pytestmark,  # skipped, each test reported, without chromium or Playwright
    wait_shown_iteration,
)
from tests.webapp.test_browser_controls import lab_app  # noqa: F401  (a paper-6dof lab of this module's own)

SHOTS = Path("/tmp/hvslab-browser-plots")

TABS = {
    "Motion": ("Stage velocities (Fig. 4a)", "Pose error (Fig. 4b)"),
    "Convergence": ("|Pose error|, log: the convergence", "e_I and e_G per pixel (Fig. 4c, log)"),
    "Light, focus": ("Light level", "G vs z (Fig. 3), marker at the current z"),
}

GEOMETRY = """() => Object.values(window.__viserTestpoints.uplots).map(({chart}) => chart)
  .filter((u) => u.root.offsetParent !== null).map((u) => {
    const box = (e) => { const b = e.getBoundingClientRect(); return {x: b.x, y: b.y, w: b.width, h: b.height}; };
    const canvas = box(u.root.querySelector('canvas')), over = box(u.over);
    const axes = u.axes.filter((a) => a.show !== false && a.side % 2 === 1).map((a) => ({
      log: u.scales[a.scale].distr === 3,
      labels: (a._values || []).map((v, i) => ({text: v == null ? '' : String(v),
        y: over.y + u.valToPos(a._splits[i], a.scale)})).filter((t) => t.text !== ''),
    }));
    return {title: u.root.querySelector('.u-title').textContent, canvas, over, axes};
  })"""
"""Per plot shown: its canvas, its plot area and each y axis' tick labels with their page y (CSS px)."""

POWER_OF_TEN = re.compile(r"^(1e-?\d+|0\.0*1|10*)$")
LABEL_HALF_PX = 6.0
"""Half the height of a 12 px tick label: a label centred nearer the canvas' edge is cut off."""


@pytest.fixture(scope="module")
def page(lab_app, browser) -> Page:  # noqa: F811
    server, _ = lab_app
    page = open_lab(browser, server, first=True)
    page.set_viewport_size({"width": 1600, "height": 1000})  # the re-walk's window
    return page


def test_plots_fill_their_canvas_with_whole_tick_labels_and_powers_of_ten(lab_app, page):
    _, app = lab_app
    app.lab.wait_for(lambda s: s.z_sweep is not None, 60)
    click(page, "Start")
    s = app.lab.wait_for(lambda s: s.done, 240)
    wait_shown_iteration(page, lambda n: n == s.iteration)
    close_notifications(page)
    SHOTS.mkdir(exist_ok=True)
    for tab, titles in TABS.items():
        page.get_by_role("tab", name=tab).click()
        time.sleep(1.5)  # the plots' throttled refresh
        page.screenshot(path=str(SHOTS / f"{tab.split(',')[0].lower()}.png"))
        plots = {p["title"]: p for p in page.evaluate(GEOMETRY)}
        assert set(plots) == set(titles), plots.keys()
        for title, p in plots.items():
            c, o = p["canvas"], p["over"]
            print(f"{title}: plot area {o['w']:.0f} x {o['h']:.0f} px of a {c['w']:.0f} x {c['h']:.0f} canvas")
            assert o["w"] >= 0.55 * c["w"] and o["h"] >= 0.75 * c["h"], (title, o, c)
            for axis in p["axes"]:
                texts = [t["text"] for t in axis["labels"]]
                assert len(texts) >= 2, (title, texts)
                for t in axis["labels"]:
                    assert c["y"] + LABEL_HALF_PX <= t["y"] <= c["y"] + c["h"] - LABEL_HALF_PX, (title, t, c)
                if axis["log"]:
                    assert all(POWER_OF_TEN.match(t) for t in texts), (title, texts)
    page.get_by_role("tab", name="Motion").click()
