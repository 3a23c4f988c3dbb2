"""Web-lab benchmark with one real browser attached (headless Debian chromium via Playwright).

    /work/venv/bin/python benchmarks/webapp_bench.py [--seconds 10] [--presses 10] [--json]

One paper-compare trial at 659x494, as fast as possible, with a stop rule that never fires so
the servo keeps running: first it converges (the transient), then it holds the target. Prints
  * servo iterations per second while the browser watches (goal >= 50/s), over the transient
    (first 40 iterations: large blur) and over the steady state (holding the target);
  * image frames per second the browser received and decoded for the live microscope image
    (a page-side counter of the <img>'s load events; goal >= 20), and what the server pushed;
  * the delay from typing a light level in the browser to the first servo iteration that used
    it, median and worst of several edits: it includes the pause after which a typed number
    applies (webapp.panels.number_box.SETTLE_S, 0.6 s); ``callback_to_servo_ms`` is the lab's
    part alone, from the box posting the level to its first iteration (goal < 100 ms).
It also prints the machine's load: on a shared 2-CPU machine other work changes every figure.
Everything started here (server, lab threads, browser) is stopped before it exits.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
]

FRAME_COUNTER_JS = """(label) => {
  const text = [...document.querySelectorAll('p')].find(e => e.textContent.trim() === label);
  if (!text) return false;
  const box = text.parentElement;
  const c = window.__hvslabFrames = {loads: 0, srcs: 0};
  box.addEventListener('load', (e) => { if (e.target.tagName === 'IMG') c.loads++; }, true);
  new MutationObserver((ms) => { for (const m of ms) if (m.attributeName === 'src') c.srcs++; })
    .observe(box, {subtree: true, attributes: true, attributeFilter: ['src']});
  return true;
}"""


def box_for(page, label: str):
    """The text input of the number box labelled ``label`` (in the label's Flex row)."""
    row = page.locator("label", has_text=label).first.locator("xpath=../../..")
    return row.locator("input:not([type=hidden])").first


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs from /proc/stat (0, 0 where unavailable)."""
    try:
        fields = [int(v) for v in open("/proc/stat").readline().split()[1:]]
    except OSError:
        return 0, 0
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def rate(times) -> float:
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else float("nan")


def run(seconds: float, presses: int) -> dict:
    import viser
    from playwright.sync_api import sync_playwright

    from core.servo.stop import StopRule
    from webapp.app import AppSettings, build_app
    from webapp.lab.commands import SetLight, SetSpeed
    from webapp.lab.settings import LabSettings

    never = StopRule(min_iterations=10**9, divergence_window=10**9)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    app = None
    load_before = os.getloadavg()[0]
    steal0, total0 = cpu_ticks()
    try:
        app = build_app(
            server,
            AppSettings(
                lab=LabSettings(scenario="paper-compare", iterations_per_s=None, max_iterations=10**7, stop_rule=never)
            ),
        )
        lab = app.lab
        lab.wait_for(lambda s: s.z_sweep is not None and s.busy is None, 30)
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                tempfile.mkdtemp(prefix="hvslab-bench-"),
                executable_path=CHROMIUM,
                headless=True,
                args=CHROMIUM_ARGS,
                viewport={"width": 1400, "height": 900},
            )
            try:
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                page.goto(f"http://127.0.0.1:{server.get_port()}")
                deadline = time.monotonic() + 30
                while not server.get_clients():
                    if time.monotonic() > deadline:
                        raise RuntimeError("the browser never connected")
                    time.sleep(0.05)
                start = page.get_by_role("button", name="Start", exact=True)
                start.wait_for(timeout=30_000)
                page.get_by_text("Microscope image I", exact=True).wait_for(timeout=30_000)
                if not page.evaluate(FRAME_COUNTER_JS, "Microscope image I"):
                    raise RuntimeError("could not find the live image in the page")
                start.click()

                # 1. The transient: the first 40 iterations (defocused, converging).
                s = lab.wait_for(lambda s: len(s.record_times) >= 40 or s.done, 120)
                transient = rate(s.record_times[:40])
                if s.done:
                    raise RuntimeError(f"the trial stopped: {s.stop_reason}")
                time.sleep(1.0)

                # 2. The steady state: iterations and frames over a fixed window, flat out, then at
                # the lab's default real-time cap (25/s: the core's dt = 40 ms).
                def window():
                    s0, f0, p0, t0 = (
                        lab.snapshot(),
                        page.evaluate("window.__hvslabFrames.loads"),
                        app.presenter.frames,
                        time.monotonic(),
                    )
                    time.sleep(seconds)
                    s1, f1, p1, t1 = (
                        lab.snapshot(),
                        page.evaluate("window.__hvslabFrames.loads"),
                        app.presenter.frames,
                        time.monotonic(),
                    )
                    new = s1.records[len(s0.records) :]
                    core_ms.extend(r.render_ms + r.features_ms + r.control_ms for r in new)
                    return (
                        (len(s1.record_times) - len(s0.record_times)) / (t1 - t0),
                        (f1 - f0) / (t1 - t0),
                        (p1 - p0) / (t1 - t0),
                    )

                core_ms: list[float] = []
                steady, frames, pushed = window()
                steady_core_ms = statistics.median(core_ms)
                lab.post(SetSpeed(25.0))
                capped, capped_frames, capped_pushed = window()

                # 3. Box -> servo: a light level typed until an iteration uses it
                # (half the edits at the real-time cap, half flat out).
                light = box_for(page, "Light level")
                latencies: dict[str, list[float]] = {"capped": [], "flat out": []}
                server_side: list[float] = []
                posted: list[tuple[float, float]] = []  # when the GUI callback posted each SetLight
                post = lab.post

                def timed_post(cmd, post=post):
                    if isinstance(cmd, SetLight):
                        posted.append((time.monotonic(), float(cmd.level)))
                    return post(cmd)

                lab.post = timed_post  # instrumentation: the panels call lab.post at click time
                for k in range(presses):
                    if k == presses // 2:
                        lab.post(SetSpeed(None))
                        time.sleep(0.5)
                    before = float(light.input_value())
                    target = round(before - 0.01, 2) if k % 2 else round(before + 0.01, 2)
                    pressed = time.monotonic()
                    light.fill(f"{target:g}")

                    def first_use(x, target=target, pressed=pressed):
                        for rec, t in zip(x.records[-50:], x.record_times[-50:]):
                            if t >= pressed and abs(rec.light_level - target) < 1e-9:
                                return t
                        return None

                    x = lab.wait_for(lambda x: first_use(x) is not None, 10)
                    used = first_use(x)
                    latencies["capped" if k < presses // 2 else "flat out"].append((used - pressed) * 1e3)
                    t_post = next((t for t, lv in posted if t >= pressed and abs(lv - target) < 1e-9), None)
                    if t_post is not None:
                        server_side.append((used - t_post) * 1e3)
                    time.sleep(0.2)
            finally:
                ctx.close()
        return {
            "image": "659x494",
            "iterations_per_s_transient": transient,
            "iterations_per_s_steady": steady,
            "core_ms_per_iteration_steady": steady_core_ms,
            "frames_per_s_browser": frames,
            "frames_pushed_per_s_server": pushed,
            "iterations_per_s_capped": capped,
            "frames_per_s_browser_capped": capped_frames,
            "frames_pushed_per_s_server_capped": capped_pushed,
            "slider_to_servo_ms_median": statistics.median(latencies["capped"] + latencies["flat out"]),
            "slider_to_servo_ms_max": max(latencies["capped"] + latencies["flat out"]),
            "slider_to_servo_ms_median_capped": statistics.median(latencies["capped"]),
            "slider_to_servo_ms_median_flat_out": statistics.median(latencies["flat out"]),
            "callback_to_servo_ms_median": statistics.median(server_side) if server_side else None,
            "callback_to_servo_ms_max": max(server_side) if server_side else None,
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--presses", type=int, default=10, help="split between the 25 it/s cap and flat out")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = run(a.seconds, a.presses)
    if a.json:
        print(json.dumps(r))
        return 0
    print(
        f"servo iterations/s at {r['image']} with one browser: {r['iterations_per_s_steady']:.1f} holding the "
        f"target, {r['iterations_per_s_transient']:.1f} over the first 40 iterations (goal >= 50); the core's "
        f"render+features+control took {r['core_ms_per_iteration_steady']:.1f} ms per iteration (median)"
    )
    print(
        f"image frames/s received by the browser: {r['frames_per_s_browser']:.1f} with the servo flat out, "
        f"{r['frames_per_s_browser_capped']:.1f} at the real-time cap of 25 it/s "
        f"({r['iterations_per_s_capped']:.1f} it/s) (goal >= 20; the server pushed "
        f"{r['frames_pushed_per_s_server']:.1f} and {r['frames_pushed_per_s_server_capped']:.1f}/s)"
    )
    print(
        f"slider -> servo delay: median {r['slider_to_servo_ms_median']:.0f} ms, max {r['slider_to_servo_ms_max']:.0f} ms "
        f"over {a.presses} presses; median {r['slider_to_servo_ms_median_capped']:.0f} ms at 25 it/s, "
        f"{r['slider_to_servo_ms_median_flat_out']:.0f} ms flat out (goal < 100 ms)"
    )
    if r["callback_to_servo_ms_median"] is not None:
        print(
            f"  of which server side (the slider's callback on the server -> the servo using the value): "
            f"median {r['callback_to_servo_ms_median']:.0f} ms, max {r['callback_to_servo_ms_max']:.0f} ms; "
            "the rest is the browser handling the key press"
        )
    print(
        f"machine: {r['cpus']} CPUs, 1-min load average {r['load_average_1min_before']:.1f} before, "
        f"{r['load_average_1min_after']:.1f} after (the benchmark itself adds about 3-4); "
        f"{r['cpu_steal_percent']:.0f}% of the CPU time was stolen by the hypervisor"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
