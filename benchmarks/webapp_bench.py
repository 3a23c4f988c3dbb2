"""Web-lab benchmark with real browsers attached (headless Debian chromium via Playwright).

    /work/venv/bin/python benchmarks/webapp_bench.py [--browsers 2] [--seconds 10] [--edits 6] [--json]

One paper-compare trial at 659x494 with a stop rule that never fires, so the servo keeps running:
first it converges (the transient), then it holds the target. Each browser is its own chromium
(own renderer and GPU process), 1400x900, software WebGL. Prints
  * servo iterations per second while the browsers watch, flat out (goal >= 50/s) and at the
    lab's real-time cap of 25/s (the core's dt = 40 ms; :class:`webapp.lab.pace.Pace`);
  * per browser, the frames per second of the live microscope image it received (the <img>'s
    src changed) and fully showed (the <img> fired ``load`` for it: a page-side counter; goal >= 20
    in each browser at 25 it/s), and the frames per second the server pushed;
  * the CPU each chromium (all its processes) and the server's threads used, per second and per
    frame shown: on this shared 2-core machine that is what limits the frame rate;
  * the delay from committing a typed target (Enter in the x box) to the first images at the
    new target shown in the browser: the new I* and an I - I* computed against it (matched by
    a CRC of the JPEG bytes the server pushed), median and worst (goal < 100 ms).
It prints the machine's load with each figure. ``--image-scale``, ``--jpeg-quality``,
``--status-hz``, ``--plot-hz``, ``--frame-hz`` and ``--scene-hz`` override the lab's settings, to
profile (``--status-hz 1000``: the status line at every frame, as before it was throttled);
``--3d-frozen`` unticks "3D view live", ``--lit`` draws the solids lit (:class:`webapp.scene.SceneStyle`).
Per browser it also counts the frames its 3D view rendered (each costs SwiftShader ~0.1 s of CPU).
Everything started here (server, lab threads, browsers) is stopped before it exits.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's core and webapp, not an installed one

from tests.webapp.chromium import CHROMIUM, CHROMIUM_ARGS  # noqa: E402  (after the path)

PAGE_COUNTERS_JS = """() => {
  const box = (pred) => {
    const t = [...document.querySelectorAll('p')].find(e => pred(e.textContent.trim()));
    return t ? t.parentElement : null;
  };
  const boxes = {live: box(s => s === 'Microscope image I'), desired: box(s => s === 'Desired image I*'),
                 error: box(s => s.startsWith('Error I'))};
  if (!boxes.live || !boxes.desired || !boxes.error) return false;
  const table = new Uint32Array(256);
  for (let n = 0; n < 256; n++) {
    let c = n;
    for (let k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320 ^ (c >>> 1) : c >>> 1;
    table[n] = c >>> 0;
  }
  const crc = (buf) => { const b = new Uint8Array(buf); let c = 0xFFFFFFFF;
    for (let i = 0; i < b.length; i++) c = table[(c ^ b[i]) & 0xFF] ^ (c >>> 8); return (c ^ 0xFFFFFFFF) >>> 0; };
  const c = window.__hvslab = {hashing: false, enter: [], frames3d: 0};
  const gl = window.__viserMutable && window.__viserMutable.canvas && window.__viserMutable.canvas.getContext('webgl2');
  if (gl) {  // three.js clears once a frame
    const clear = gl.clear.bind(gl);
    gl.clear = (bits) => { c.frames3d++; clear(bits); };
  }
  for (const [name, el] of Object.entries(boxes)) {
    const k = c[name] = {loads: 0, srcs: 0, log: [], srclog: []};
    el.addEventListener('load', (e) => {
      if (e.target.tagName !== 'IMG') return;
      k.loads++;
      const entry = {t: performance.timeOrigin + performance.now(), h: null};
      k.log.push(entry); if (k.log.length > 300) k.log.shift();
      if (c.hashing) fetch(e.target.src).then(r => r.arrayBuffer()).then(b => { entry.h = crc(b); }).catch(() => {});
    }, true);
    new MutationObserver((ms) => { for (const m of ms) if (m.attributeName === 'src') {
        k.srcs++; k.srclog.push(performance.timeOrigin + performance.now());
        if (k.srclog.length > 300) k.srclog.shift(); } })
      .observe(el, {subtree: true, attributes: true, attributeFilter: ['src']});
  }
  document.addEventListener('keydown', (e) => {
    if (e.key === 'Enter') c.enter.push(performance.timeOrigin + performance.now()); }, true);
  return true;
}"""

WORKER_BATCHES_JS = """(() => {
  // Before viser's client starts: when the page's main thread gets each batch of messages from viser's
  // websocket worker (which decodes them and paces them to the server's timing), and which GUI
  // handles' image bytes (uuid, length) it carries.
  const W = window.Worker, log = window.__hvslabBatches = [];
  window.Worker = function (...args) {
    const w = new W(...args);
    w.addEventListener('message', (e) => {
      const ms = e.data && e.data.messages;
      if (!ms) return;
      const images = ms.filter(m => m.type === 'GuiUpdateMessage' && m.updates && m.updates._data)
        .map(m => [m.uuid, m.updates._data.byteLength]);
      if (!images.length) return;
      log.push([performance.timeOrigin + performance.now(), images]);
      if (log.length > 2000) log.shift();
    });
    return w;
  };
  window.Worker.prototype = W.prototype;
})()"""


class SocketLog:
    """When (epoch s) the server wrote each large websocket frame, by instrumenting websockets'
    ``ServerConnection.send`` (what viser's message producer calls) while the benchmark runs."""

    def __init__(self, min_bytes: int = 20_000):
        from websockets.asyncio.server import ServerConnection

        self.sent: list[float] = []
        self._cls, self._orig = ServerConnection, ServerConnection.send
        orig, log = self._orig, self.sent

        async def send(conn, message, *args, **kwargs):
            if isinstance(message, bytes | bytearray) and len(message) >= min_bytes:
                log.append(time.time())
            return await orig(conn, message, *args, **kwargs)

        ServerConnection.send = send  # type: ignore[method-assign,assignment]

    def close(self) -> None:
        self._cls.send = self._orig  # type: ignore[method-assign]


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat (0, 0 where unavailable)."""
    try:
        fields = [int(v) for v in open("/proc/stat").readline().split()[1:]]
    except OSError:
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def rate(times) -> float:
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan")


def process_tree_cpu(root: psutil.Process) -> dict[str, float]:
    """CPU seconds (user + system) used so far by ``root`` and its live descendants, by chromium
    process type (browser, renderer, gpu-process, utility...)."""
    out: dict[str, float] = {}
    try:
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return out
    for p in procs:
        try:
            t = p.cpu_times()
            kind = next((a[7:] for a in p.cmdline() if a.startswith("--type=")), "browser")
        except psutil.NoSuchProcess:
            continue
        out[kind] = out.get(kind, 0.0) + t.user + t.system
    return out


def thread_cpu() -> dict[str, float]:
    """CPU seconds of this process's threads, by name (viser's loop, servo, presenter, the rest)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    for t in psutil.Process().threads():
        name = names.get(t.id, "other")
        for key in ("hvslab-servo", "hvslab-presenter", "MainThread"):
            if name.startswith(key):
                name = key
        if name not in ("hvslab-servo", "hvslab-presenter", "MainThread"):
            name = "viser + others"
        out[name] = out.get(name, 0.0) + t.user_time + t.system_time
    return out


class PushLog:
    """Instruments the images panel: counts the live frames pushed and remembers, for each error
    image pushed, the CRC of its JPEG bytes and the desired-pose version it was computed for,
    and when (epoch s) each new I* was pushed."""

    def __init__(self, panel):
        self.live = 0
        self.error_version: dict[int, int] = {}
        self.desired_pushed: list[float] = []
        self.desired_bytes: list[int] = []
        """The JPEG length of each I* pushed (to find its batch in the page)."""
        self.desired_uuid = panel.desired_view._impl.uuid
        self._panel = panel
        show = panel.show

        def logged(snap, show=show):
            live, err, desired = panel.live_view._data, panel.error_view._data, panel.desired_view._data
            show(snap)
            if panel.live_view._data is not live:
                self.live += 1
            if panel.desired_view._data is not desired:
                self.desired_pushed.append(time.time())
                self.desired_bytes.append(len(panel.desired_view._data))
            if panel.error_view._data is not err and self.hashing:
                self.error_version[zlib.crc32(panel.error_view._data)] = snap.desired_version

        self.hashing = False
        panel.show = logged


MAIN_THREAD_METRICS = ("TaskDuration", "ScriptDuration", "LayoutDuration", "RecalcStyleDuration")
"""Seconds the page's main thread spent so far (Chrome DevTools Protocol ``Performance.getMetrics``)."""


@dataclasses.dataclass
class Browser:
    ctx: Any
    page: Any
    proc: psutil.Process
    cdp: Any

    def counters(self) -> dict:
        c = self.page.evaluate(
            "({l: window.__hvslab.live.loads, s: window.__hvslab.live.srcs, f: window.__hvslab.frames3d})"
        )
        metrics = {m["name"]: m["value"] for m in self.cdp.send("Performance.getMetrics")["metrics"]}
        c.update({k: metrics.get(k, 0.0) for k in MAIN_THREAD_METRICS})
        return c


def open_browser(pw, url: str) -> Browser:
    """A chromium of its own on the lab, its page counters installed."""
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    ctx = pw.chromium.launch_persistent_context(
        tempfile.mkdtemp(prefix="hvslab-bench-"),
        executable_path=CHROMIUM,
        headless=True,
        args=CHROMIUM_ARGS,
        viewport={"width": 1400, "height": 900},
    )
    ctx.add_init_script(WORKER_BATCHES_JS)
    new = [p for p in psutil.Process().children(recursive=True) if p.pid not in before and "chrom" in p.name()]
    roots = [p for p in new if p.ppid() not in {q.pid for q in new}]
    page = ctx.pages[0] if ctx.pages else ctx.new_page()
    page.goto(url)
    page.get_by_role("button", name="Start", exact=True).wait_for(timeout=60_000)
    page.get_by_text("Microscope image I", exact=True).wait_for(timeout=60_000)
    if not page.evaluate(PAGE_COUNTERS_JS):
        raise RuntimeError("could not find the images in the page")
    cdp = ctx.new_cdp_session(page)
    cdp.send("Performance.enable")
    return Browser(ctx, page, roots[0], cdp)


def measure_window(app, browsers: list[Browser], pushes: PushLog, seconds: float) -> dict:
    """Servo rate, frames pushed, per browser frames received/shown and CPU over ``seconds``."""
    lab = app.lab

    def sample():
        return (
            time.monotonic(),
            len(lab.snapshot().record_times),
            pushes.live,
            [b.counters() for b in browsers],
            [process_tree_cpu(b.proc) for b in browsers],
            thread_cpu(),
            psutil.Process().cpu_times(),
        )

    load = os.getloadavg()[0]
    t0, n0, p0, c0, b0, th0, s0 = sample()
    time.sleep(seconds)
    t1, n1, p1, c1, b1, th1, s1 = sample()
    dt = t1 - t0
    per_browser = []
    for a, b, u0, u1 in zip(c0, c1, b0, b1):
        shown = (b["l"] - a["l"]) / dt
        kinds = {k: 100 * (u1[k] - u0.get(k, 0.0)) / dt for k in u1}
        cpu = sum(kinds.values()) / 100
        per_browser.append(
            {
                "frames_shown_per_s": shown,
                "frames_received_per_s": (b["s"] - a["s"]) / dt,
                "frames_3d_per_s": (b["f"] - a["f"]) / dt,
                "cpu_percent": 100 * cpu,
                "cpu_percent_by_process": kinds,
                "main_thread_percent": {k[:-8]: 100 * (b[k] - a[k]) / dt for k in MAIN_THREAD_METRICS},
                "cpu_ms_per_frame_shown": 1e3 * cpu / shown if shown else None,
            }
        )
    return {
        "iterations_per_s": (n1 - n0) / dt,
        "frames_pushed_per_s": (p1 - p0) / dt,
        "browsers": per_browser,
        "server_cpu_percent": 100 * ((s1.user + s1.system) - (s0.user + s0.system)) / dt,
        "server_threads_cpu_percent": {k: 100 * (th1.get(k, 0) - th0.get(k, 0)) / dt for k in th1},
        "load_average_1min": load,
    }


def desired_stages(page_state: dict, batches: list, pushes: PushLog, sockets: SocketLog, enter: float) -> dict:
    """Where the new I*'s time goes after Enter (ms, epoch clocks of one machine): the server's
    push, its websocket frame, the page's main thread getting it from viser's worker, the <img>'s
    new src (viser's image widget sets it in an effect, after a render) and its ``load``."""

    def first(times, after):
        return next((t for t in times if t >= after), None)

    out: dict[str, float | None] = {}
    k = next((i for i, t in enumerate(pushes.desired_pushed) if 1e3 * t >= enter), None)
    push = None if k is None else 1e3 * pushes.desired_pushed[k]
    sent = None if push is None else first((1e3 * t for t in sockets.sent), push)
    size = None if k is None else pushes.desired_bytes[k]
    batch = next((t for t, imgs in batches if t >= enter and [pushes.desired_uuid, size] in imgs), None)
    src = first(page_state["desired"]["srclog"], enter)
    for name, t in (("desired_sent_ms", sent), ("desired_batch_ms", batch), ("desired_src_ms", src)):
        out[name] = None if t is None else t - enter
    return out


def commit_latencies(app, page, pushes: PushLog, sockets: SocketLog, edits: int) -> list[dict]:
    """Type a new x target, press Enter, and time (page clock) the first new I* and the first
    I - I* against it the page loaded, with the I*'s stages (:func:`desired_stages`)."""
    from webapp.panels.controls import axis_label

    label = axis_label(0)
    row = page.locator("label", has_text=label).first.locator("xpath=../../..")
    box = row.locator("input:not([type=hidden])").first
    pushes.hashing = True
    page.evaluate("window.__hvslab.hashing = true")
    x = app.panels.desired[0]
    committed: list[float] = []  # when (epoch s) the box applied typed text: Enter reached the server
    commit = x.commit

    def timed_commit(commit=commit):
        if x.pending:
            committed.append(time.time())
        commit()

    x.commit = timed_commit  # instrumentation: the box's form calls box.commit() on Enter
    settle, x.settle_s = x.settle_s, 60.0  # only Enter applies the text, however slow the machine
    out = []
    for k in range(edits):
        version = app.lab.snapshot().desired_version
        target = 20.0 if k % 2 == 0 else 0.0
        n_desired = page.evaluate("window.__hvslab.desired.log.length")
        box.fill(f"{target:g}")
        time.sleep(0.1)  # the keystrokes reach the server (one would type, then press Enter)
        n_enter = page.evaluate("window.__hvslab.enter.length")
        box.press("Enter")
        deadline = time.monotonic() + 5
        result = None
        while time.monotonic() < deadline and result is None:
            time.sleep(0.1)
            c = page.evaluate("window.__hvslab")
            if len(c["enter"]) <= n_enter:
                continue
            enter = c["enter"][n_enter]
            desired = next((e["t"] for e in c["desired"]["log"][n_desired:] if e["t"] >= enter), None)
            error = next(
                (
                    e["t"]
                    for e in c["error"]["log"]
                    if e["t"] >= enter and e["h"] is not None and pushes.error_version.get(e["h"], -1) > version
                ),
                None,
            )
            if desired is not None and error is not None:
                server = next((1e3 * t - enter for t in committed if 1e3 * t >= enter), None)
                pushed = next((1e3 * t - enter for t in pushes.desired_pushed if 1e3 * t >= enter), None)
                batches = page.evaluate("window.__hvslabBatches")
                result = {
                    "desired_ms": desired - enter,
                    "error_ms": error - enter,
                    "committed_ms": server,
                    "desired_pushed_ms": pushed,
                    **desired_stages(c, batches, pushes, sockets, enter),
                }
        out.append(result or {"desired_ms": None, "error_ms": None})
        time.sleep(0.4)
    pushes.hashing = False
    page.evaluate("window.__hvslab.hashing = false")
    del x.commit
    x.settle_s = settle
    return out


LAYOUT_OVERRIDES = ("image_scale", "jpeg_quality", "status_hz", "plot_hz")
RATE_OVERRIDES = ("frame_hz", "scene_hz", "scene_live")
STYLE_OVERRIDES = ("unlit",)


def run(n_browsers: int, seconds: float, edits: int, overrides: dict, windows: tuple[str, ...]) -> dict:
    import viser
    from playwright.sync_api import sync_playwright

    from core.servo.stop import StopRule
    from webapp.app import AppSettings, build_app
    from webapp.lab.commands import SetSpeed
    from webapp.lab.settings import LabSettings
    from webapp.panels.layout import PanelLayout
    from webapp.scene import SceneStyle

    never = StopRule(min_iterations=10**9, divergence_window=10**9)
    layout = PanelLayout(**{k: v for k, v in overrides.items() if k in LAYOUT_OVERRIDES})
    rates = {k: v for k, v in overrides.items() if k in RATE_OVERRIDES}
    style = SceneStyle(**{k: v for k, v in overrides.items() if k in STYLE_OVERRIDES})
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = None
    sockets = SocketLog()
    load_before = os.getloadavg()[0]
    steal0, total0 = cpu_ticks()
    try:
        lab_settings = LabSettings(
            scenario="paper-compare", iterations_per_s=None, max_iterations=10**7, stop_rule=never
        )
        app = build_app(server, AppSettings(lab=lab_settings, layout=layout, style=style, **rates))
        lab = app.lab
        pushes = PushLog(app.panels._images)
        lab.wait_for(lambda s: s.z_sweep is not None and s.busy is None, 30)
        with sync_playwright() as pw:
            browsers: list[Browser] = []
            try:
                for _ in range(n_browsers):
                    browsers.append(open_browser(pw, f"http://127.0.0.1:{server.get_port()}"))
                browsers[0].page.get_by_role("button", name="Start", exact=True).click()
                s = lab.wait_for(lambda s: len(s.record_times) >= 40 or s.done, 120)
                transient = rate(s.record_times[:40])
                if s.done:
                    raise RuntimeError(f"the trial stopped: {s.stop_reason}")
                time.sleep(1.0)
                flat = measure_window(app, browsers, pushes, seconds) if "flat" in windows else None
                lab.post(SetSpeed(25.0))
                time.sleep(0.5)
                capped = measure_window(app, browsers, pushes, seconds) if "capped" in windows else None
                latencies = commit_latencies(app, browsers[0].page, pushes, sockets, edits)
            finally:
                for b in browsers:
                    b.ctx.close()
        return {
            "image": "659x494",
            "browsers": n_browsers,
            "overrides": overrides,
            "iterations_per_s_transient": transient,
            "flat_out": flat,
            "capped_25": capped,
            "commit_to_image_ms": latencies,
            "seconds": seconds,
            "load_average_1min_before": load_before,
            "load_average_1min_after": os.getloadavg()[0],
            "cpu_steal_percent": 100.0 * (cpu_ticks()[0] - steal0) / max(cpu_ticks()[1] - total0, 1),
            "cpus": os.cpu_count(),
        }
    finally:
        if app is not None:
            app.close()
        server.stop()
        sockets.close()


def describe(name: str, w: dict) -> list[str]:
    lines = [
        f"{name}: servo {w['iterations_per_s']:.1f} it/s, server pushed {w['frames_pushed_per_s']:.1f} frames/s, "
        f"server process {w['server_cpu_percent']:.0f}% CPU ("
        + ", ".join(f"{k} {v:.0f}%" for k, v in sorted(w["server_threads_cpu_percent"].items()))
        + f"), load {w['load_average_1min']:.1f}"
    ]
    for i, b in enumerate(w["browsers"]):
        per = b["cpu_ms_per_frame_shown"]
        lines.append(
            f"  browser {i + 1}: {b['frames_shown_per_s']:.1f} frames/s shown, {b['frames_received_per_s']:.1f} "
            f"received, 3D view rendered {b['frames_3d_per_s']:.1f} frames/s; chromium {b['cpu_percent']:.0f}% CPU ("
            + ", ".join(f"{k} {v:.0f}%" for k, v in sorted(b["cpu_percent_by_process"].items()))
            + "); its page's main thread busy "
            + ", ".join(f"{k} {v:.0f}%" for k, v in b["main_thread_percent"].items())
            + (f", {per:.0f} ms CPU per frame shown" if per else "")
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--browsers", type=int, default=2)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--edits", type=int, default=6, help="typed targets committed with Enter")
    p.add_argument("--image-scale", type=float)
    p.add_argument("--jpeg-quality", type=int)
    p.add_argument("--status-hz", type=float)
    p.add_argument("--plot-hz", type=float)
    p.add_argument("--frame-hz", type=float)
    p.add_argument("--scene-hz", type=float)
    p.add_argument(
        "--3d-frozen",
        dest="scene_live",
        action="store_false",
        default=None,
        help='the "3D view live" checkbox off: no scene updates while servoing',
    )
    p.add_argument("--lit", dest="unlit", action="store_false", default=None, help="lit solids, as before 24 Dec 2026")
    p.add_argument("--windows", default="flat,capped", help="which windows to measure: flat, capped or both")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    names = LAYOUT_OVERRIDES + RATE_OVERRIDES + STYLE_OVERRIDES
    overrides = {k: getattr(a, k) for k in names if getattr(a, k) is not None}
    r = run(a.browsers, a.seconds, a.edits, overrides, tuple(a.windows.split(",")))
    if a.json:
        print(json.dumps(r))
        return 0
    print(
        f"{r['browsers']} browser(s), image {r['image']}, overrides {r['overrides'] or 'none'}; servo "
        f"{r['iterations_per_s_transient']:.1f} it/s over the first 40 iterations (goal >= 50 flat out)"
    )
    for name, key in (("flat out", "flat_out"), ("capped at 25 it/s", "capped_25")):
        if r[key] is not None:
            print("\n".join(describe(name, r[key])))
    lat = r["commit_to_image_ms"]
    both = [max(x["desired_ms"], x["error_ms"]) for x in lat if x["desired_ms"] is not None]
    if both:
        print(
            f"Enter in the x box -> new I* and I - I* shown: median {statistics.median(both):.0f} ms, worst "
            f"{max(both):.0f} ms over {len(both)} of {len(lat)} edits (I* alone: median "
            f"{statistics.median(x['desired_ms'] for x in lat if x['desired_ms'] is not None):.0f} ms; goal < 100 ms)"
        )
        for name, key in (
            ("the server applied the box", "committed_ms"),
            ("the server pushed I*", "desired_pushed_ms"),
            ("its websocket frame was sent", "desired_sent_ms"),
            ("the page got it from viser's websocket worker", "desired_batch_ms"),
            ("viser's image widget set the <img>'s src", "desired_src_ms"),
            ("the <img> loaded it (shown)", "desired_ms"),
        ):
            got = [x[key] for x in lat if x.get(key) is not None]
            if got:
                print(f"  {name} after a median {statistics.median(got):.0f} ms (worst {max(got):.0f} ms)")
    else:
        print(f"Enter in the x box: no new image within 5 s in any of {len(lat)} edits")
    print(
        f"machine: {r['cpus']} CPUs, 1-min load average {r['load_average_1min_before']:.1f} before, "
        f"{r['load_average_1min_after']:.1f} after; {r['cpu_steal_percent']:.0f}% of the CPU time stolen"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
