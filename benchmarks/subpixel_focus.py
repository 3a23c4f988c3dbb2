"""How much G depends on the die's sub-pixel position, and what that does to the focus-peak fit.

    python benchmarks/subpixel_focus.py [--dies 0,1,2] [--seeds 2] [--variants vibration|all]
                                        [--readings linear,spline,cubic,lanczos4]
                                        [--no-trials] [--synthetic] [--plot FILE]

Part 1, the renderer alone (noiseless, no disturbance, the die at its taught pose, the
microscope focused there): G (eqs. 16-17, float frames in grey levels, before the 8-bit
rounding) against a lateral stage shift of 0 .. 1 object pixel in x and in y (0.05 px steps),
around the taught pose within +-0.02 px (the floor vibration's 0.1 um rms on 5 um pixels),
and against z (+-5 um, 1 um steps), on the claims' bench lens (paper-zoom, disk PSF) and on
the ideal rig's (ideal-gaussian), each with the texture read bilinearly (the default) and by
a cubic B-spline (``Optics.texture_interpolation = "spline"``), or by the readings given
(``--readings``: also OpenCV's bicubic and Lanczos-4 warps, "cubic" and "lanczos4").

Part 2, closed-loop trials: the exploratory stop rule's condition (claims' bench rig,
``StopRule.measured_noise``, the IV-B start) on development seeds 1000.. x the dies, with the
default texture reading and with the spline (each variant's own list; ``--readings``: those on
every variant), under floor vibration alone (``--variants all``: also no disturbance,
vibration on z only, on x, y only, without its 12.5 Hz band, which the 25 Hz loop samples at
its Nyquist rate, and every disturbance). For each trial with vibration the die's exposure
poses behind its last 20 focus-peak samples are rendered again, noiseless, with z held at the
taught focus, under each compared reading: what the die's lateral motion alone does to G; and
the trial's own focus-peak fit is run again on noiseless G of those poses, with the die at the
taught x, y (z alone) and at its own: the fit's error without sensor noise. The trial's frames'
render time (the scene, :meth:`SimulatedMicroscope.defocused_albedo`, one a frame; median over
the trial's frames, then over the trials) is printed beside them.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE))

import core.hardware.disturbances.stage as stage_module  # noqa: E402
from core.hardware.disturbances import BENCH, FloorVibration  # noqa: E402
from core.hardware.disturbances.stage import VC_BANDS_HZ, BenchStage  # noqa: E402
from core.hardware.microscope import TEXTURE_READINGS, SimulatedMicroscope  # noqa: E402
from core.hardware.sample import DieSpec, procedural_die  # noqa: E402
from core.servo.config import TrialConfig  # noqa: E402
from core.servo.features import gradient_energy  # noqa: E402
from core.servo.zdrive.peak import FocusPeak  # noqa: E402
from core.studies.scenarios import offsets_from_um_deg  # noqa: E402
from core.trial import ServoRunner, build_microscope  # noqa: E402
from core.units import UM  # noqa: E402

RIGS = {"bench": {"preset": "paper-zoom", "psf": ""}, "ideal": {"preset": "ideal-gaussian", "psf": "gaussian"}}
"""The claims' lens (its own disk PSF) and the ideal rig's, as TrialConfig fields."""
READINGS = ("linear", "spline")
"""The readings compared unless ``--readings`` says otherwise."""
VIBRATION_PX = 0.02
"""The floor vibration's rms per axis (0.10 um, docs/simulator.md) on 5 um object pixels."""
WINDOW_SAMPLES = 20


def microscope(rig: str, die: int, interpolation: str, **fields) -> SimulatedMicroscope:
    """The rig's microscope over procedural die ``die``, noiseless unless ``fields`` say otherwise."""
    config = TrialConfig.build(**{"noise": 0.0, **RIGS[rig], **fields})
    m = build_microscope(config, procedural_die(DieSpec(seed=die)))
    if interpolation != m.config.optics.texture_interpolation:
        optics = replace(m.config.optics, texture_interpolation=interpolation)
        m = SimulatedMicroscope(m.die, replace(m.config, optics=optics), pivot_m=m.pivot_m)
    return m


def relative_G(m: SimulatedMicroscope, offsets: np.ndarray, axis: int) -> np.ndarray:
    """G at the pose 0 + offset along ``axis`` (m or rad) over G at pose 0: float frames in grey."""
    gain = np.float32(m._electrons_per_albedo() * m.config.sensor.grey_per_e)
    q = np.zeros(6)
    values = []
    for d in offsets:
        q[axis] = d
        values.append(gradient_energy(m.defocused_albedo(m.die_in_camera(q)) * gain))
    q[axis] = 0.0
    return np.array(values) / gradient_energy(m.defocused_albedo(m.die_in_camera(q)) * gain)


def renderer_figures(rig: str, die: int, interpolation: str) -> dict:
    m = microscope(rig, die, interpolation)
    m.focus_at(np.zeros(6))
    pixel = m.config.optics.pixel_m
    shifts_px = np.round(np.arange(0.0, 1.0 + 1e-9, 0.05), 4)
    near_px = np.linspace(-VIBRATION_PX, VIBRATION_PX, 9)
    out: dict = {"curve_x": relative_G(m, shifts_px * pixel, 0), "curve_y": relative_G(m, shifts_px * pixel, 1)}
    for name, axis in (("x", 0), ("y", 1)):
        curve = out[f"curve_{name}"]
        out[f"ptp_{name}"] = float(np.ptp(curve))
        # the steepest 0.04 px (2 x the vibration's rms) of the 0.05 px curve, as a slope
        out[f"steep_{name}"] = float(np.max(np.abs(np.diff(curve)))) * (2 * VIBRATION_PX / 0.05)
        out[f"near_{name}"] = float(np.ptp(relative_G(m, near_px * pixel, axis)))
    zs = np.arange(-5.0, 5.0 + 1e-9, 1.0)
    gz = relative_G(m, zs * UM, 2)
    c2, c1, c0 = np.polyfit(zs, gz, 2)
    peak = -c1 / (2 * c2)
    g_peak = c0 - c1**2 / (4 * c2)
    out.update(peak_um=float(peak), drop_3um=float(-c2 * 9.0 / g_peak), curve_z=gz)
    return out


def print_renderer(dies: list[int], interpolations: tuple[str, ...]) -> dict:
    print("## 1. G against the die's sub-pixel position and against z (noiseless, in focus)\n")
    print(
        "| rig | texture | die | x: peak-to-peak over 0-1 px | y: same | within +-0.02 px (x, y) "
        "| steepest 0.04 px (x, y) | 1 - G(3 um off peak) / G max | G peak at z |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    results = {}
    for rig in RIGS:
        for interpolation in interpolations:
            for die in dies:
                r = results[rig, interpolation, die] = renderer_figures(rig, die, interpolation)
                print(
                    f"| {rig} | {interpolation} | {die} | {r['ptp_x']:.2e} | {r['ptp_y']:.2e} "
                    f"| {r['near_x']:.1e}, {r['near_y']:.1e} | {r['steep_x']:.1e}, {r['steep_y']:.1e} "
                    f"| {r['drop_3um']:.1e} | {r['peak_um']:+.2f} um |"
                )
    print("\nG(x) / G(0) - 1 in 1e-4, die 0, x = 0, 0.05 .. 1 px:")
    for rig in RIGS:
        for interpolation in interpolations:
            curve = results[rig, interpolation, dies[0]]["curve_x"]
            print(f"  {rig:5s} {interpolation:8s} " + " ".join(f"{1e4 * (g - 1):+.1f}" for g in curve))
    return results


class ShapedVibration(FloorVibration):
    """The bench's vibration with axes or bands switched off (``AXES``, ``BANDS``: 0/1 masks)."""

    AXES = np.ones(3)
    BANDS = np.ones(len(VC_BANDS_HZ))

    def __init__(self, velocity_m_per_s: float, exposure_s: float, rng: np.random.Generator):
        super().__init__(velocity_m_per_s, exposure_s, rng)
        self.amplitude = self.amplitude * self.BANDS

    def offset(self, t_s: float) -> np.ndarray:
        return super().offset(t_s) * np.concatenate([self.AXES, np.zeros(3)])


@contextmanager
def vibration_shape(axes, bands):
    ShapedVibration.AXES, ShapedVibration.BANDS = np.asarray(axes, float), np.asarray(bands, float)
    stage_module.FloorVibration = ShapedVibration  # BenchStage builds the vibration by this name
    try:
        yield
    finally:
        stage_module.FloorVibration = FloorVibration


TRIAL_START = (500.0, 1000.0, 2000.0, 0.1, 0.0, 2.0)
"""The claims' IV-B start (x, y, z um; rx, ry, rz degrees)."""
TRIAL_VARIANTS = {
    "vibration": ("vibration", (1, 1, 1), (), ("linear", "spline")),
    "none": ((), (1, 1, 1), (), ("linear", "spline")),
    "vibration z only": ("vibration", (0, 0, 1), (), ("linear",)),
    "vibration x, y only": ("vibration", (1, 1, 0), (), ("linear",)),
    "vibration without 12.5 Hz": ("vibration", (1, 1, 1), (12.5,), ("linear",)),
    "every disturbance": (None, (1, 1, 1), (), ("linear", "spline")),
}
"""Name: (disturbances on: one name, none, or None for every one; vibration axes x, y, z; its
bands switched off (Hz); the texture readings run)."""


@contextmanager
def render_clock():
    """The wall time (ms) of every :meth:`SimulatedMicroscope.defocused_albedo` call meanwhile,
    one a frame on the bench rig (:class:`core.hardware.disturbances.camera.BenchCamera`)."""
    scene = SimulatedMicroscope.defocused_albedo
    times_ms: list[float] = []

    def timed(m, T_cD):
        start = time.perf_counter()
        out = scene(m, T_cD)
        times_ms.append(1e3 * (time.perf_counter() - start))
        return out

    SimulatedMicroscope.defocused_albedo = timed  # type: ignore[method-assign]
    try:
        yield times_ms
    finally:
        SimulatedMicroscope.defocused_albedo = scene  # type: ignore[method-assign]


class SampleLog:
    """The exposure pose behind each focus-peak sample of one trial (patched into the rig)."""

    def __init__(self) -> None:
        self.last_pose = np.zeros(6)
        self.samples: list[tuple[np.ndarray, float]] = []

    @contextmanager
    def recording(self):
        exposure, add = BenchStage.exposure_pose, FocusPeak.add
        log = self

        def exposure_pose(stage, t_s=None):
            log.last_pose = exposure(stage, t_s)
            return log.last_pose

        def peak_add(peak, z_m, G, sigma_px):
            if sigma_px <= peak.sigma_max_px:
                log.samples.append((log.last_pose.copy(), z_m))
            return add(peak, z_m, G, sigma_px)

        BenchStage.exposure_pose, FocusPeak.add = exposure_pose, peak_add
        try:
            yield self
        finally:
            BenchStage.exposure_pose, FocusPeak.add = exposure, add


def lateral_G(m: SimulatedMicroscope, poses: np.ndarray, z_m: float) -> np.ndarray:
    """Noiseless G at each pose's x, y, rotations with its z replaced by ``z_m``, over their mean."""
    gain = np.float32(m._electrons_per_albedo() * m.config.sensor.grey_per_e)
    values = []
    for q in poses:
        q = np.array(q, float)
        q[2] = z_m
        values.append(gradient_energy(m.defocused_albedo(m.die_in_camera(q)) * gain))
    return np.array(values) / np.mean(values)


def trial(variant: str, interpolation: str, die: int, seed: int, readings: tuple[str, ...] = READINGS) -> dict:
    """One trial of the exploratory stop rule's condition on the bench rig with ``variant``'s
    disturbances; and, over its last window of focus-peak samples, G of the die's lateral
    exposure poses alone (z held at the taught focus), under each of ``readings``."""
    names, axes, bands_off, _ = TRIAL_VARIANTS[variant]
    bench = BENCH if names is None else BENCH.only(*((names,) if isinstance(names, str) else names))
    config = TrialConfig.build(
        seed=seed,
        bench=bench,
        method="hybrid",
        max_iterations=300,
        measured_noise=True,
        start_offset=offsets_from_um_deg(TRIAL_START),
        **RIGS["bench"],
    )
    bands = [0.0 if f in bands_off else 1.0 for f in VC_BANDS_HZ]
    m = microscope("bench", die, interpolation, seed=seed, noise=config.noise)
    with vibration_shape(axes, bands), SampleLog().recording() as log, render_clock() as frames_ms:
        runner = ServoRunner(config, microscope=m, one_core=True)
        taught_z = float(runner.observer.physical(runner.desired_pose)[2])
        for _ in runner.run():
            pass
    runner.close()
    out = {
        "converged": runner.converged,
        "iterations": runner.iteration,
        "z_um": float(runner.stage_error()[2]),
        "render_ms": float(np.median(frames_ms)),
    }
    window = log.samples[-WINDOW_SAMPLES:]
    if "vibration" in bench.enabled and window:
        poses = np.array([p for p, _ in window])
        z = np.array([z for _, z in window])
        upper = z > np.median(z)  # the dither's upper samples
        taught = np.array(runner.observer.physical(runner.desired_pose), float)
        z_alone = np.where(np.arange(6) == 2, poses, taught)  # the die at the taught x, y and angles
        for reading in readings:
            lens = microscope("bench", die, reading, seed=seed)
            lens.focus_depth_m = runner.microscope.focus_depth_m
            g = lateral_G(lens, poses, taught_z)
            out[f"lateral_std_{reading}"] = float(np.std(g))
            out[f"lateral_step_{reading}"] = float(np.mean(g[upper]) - np.mean(g[~upper]))
            for key, at in (("refit_z", z_alone), ("refit", poses)):
                out[f"{key}_{reading}"] = refit(runner.loop.reference.peak, lens, at, taught_z)
    return out


def refit(peak: FocusPeak, m: SimulatedMicroscope, poses: np.ndarray, taught_z: float) -> float:
    """The trial's focus-peak fit (its model, m and s) on noiseless G at ``poses``: the peak
    less the taught z (um), NaN where the fit cannot place it."""
    gain = np.float32(m._electrons_per_albedo() * m.config.sensor.grey_per_e)
    peak.clear()
    for q in poses:
        peak.add(float(q[2]), gradient_energy(m.defocused_albedo(m.die_in_camera(q)) * gain), 0.0)
    fit = peak.fit()
    return math.nan if fit is None else (fit[0] - taught_z) / UM


def per_reading(rows: list[tuple[int, dict]], readings: tuple[str, ...], key: str, form: str, signed=False) -> str:
    """The trials' median of ``key`` (of its magnitude unless ``signed``) per reading, " / "-joined."""
    values = [[r[f"{key}_{k}"] for _, r in rows] for k in readings]
    return " / ".join(format(np.nanmedian(v if signed else np.abs(v)), form) for v in values)


def print_trials(
    variants: list[tuple[str, str]], dies: list[int], seeds: list[int], readings: tuple[str, ...] = READINGS
) -> None:
    print("\n## 2. Trials: the exploratory stop rule's IV-B condition on the bench rig, noise on\n")
    print("stage z error at the stop (um); lateral G: over the last 20 focus-peak samples, G of the die's")
    print("x, y (and rotations) at each exposure with z held at the taught focus, noiseless, over their mean:")
    print("its std, and upper-dither samples' mean less lower ones' (each compared reading); refit: the")
    print("trial's focus-peak fit on noiseless G of those poses with the die at the taught x, y (z alone)")
    print("and at its own (whole poses), the peak less the taught z in um (medians over the trials);")
    print("render ms: the scene's time a frame (median over the trial's frames, then over the trials)\n")
    names = " / ".join(readings)
    print(
        "| disturbances | texture | converged | median abs z | p90 | signed median z | median per die "
        f"| render ms | lateral G std, {names} | abs(upper - lower), {names} "
        f"| refit, z alone, {names} | refit, whole poses, {names} |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for variant, interpolation in variants:
        rows = [(die, trial(variant, interpolation, die, seed, readings)) for die in dies for seed in seeds]
        z = np.array([r["z_um"] for _, r in rows])
        per_die = ", ".join(f"{np.median([r['z_um'] for d, r in rows if d == die]):+.2f}" for die in dies)
        lateral = "-- | -- | -- | --"
        if f"lateral_std_{readings[0]}" in rows[0][1]:
            lateral = " | ".join(
                (
                    per_reading(rows, readings, "lateral_std", ".1e"),
                    per_reading(rows, readings, "lateral_step", ".1e"),
                    per_reading(rows, readings, "refit_z", "+.2f", signed=True),
                    per_reading(rows, readings, "refit", "+.2f", signed=True),
                )
            )
        print(
            f"| {variant} | {interpolation} | {sum(r['converged'] for _, r in rows)} of {len(rows)} "
            f"| {np.median(np.abs(z)):.2f} | {np.percentile(np.abs(z), 90):.2f} | {np.median(z):+.2f} "
            f"| {per_die} | {np.median([r['render_ms'] for _, r in rows]):.1f} | {lateral} |"
        )


SYNTHETIC_NOISE = (0.0, 1.3e-4, 4e-4, 6e-4)
"""Relative G scatter added in quadrature to the sensor's in part 3: none, the spline's and the
bilinear reading's lateral scatter with vibration, and the bilinear one's on the whole bench."""


def synthetic_loop(dies: list[int], runs: int = 40, ticks: int = 120) -> None:
    """Part 3: the focus-peak fit alone with white G noise. The noiseless G(z) of the bench lens
    at the taught pose (0.25 um steps) with white relative noise (the sensor's, from the
    feature's own model, and SYNTHETIC_NOISE more); the dither's centre follows the fit each
    tick, as the loop's z does; no stop rule. Seeded (numpy default_rng(0))."""
    print("\n## 3. The fit alone: white G noise, the dither following the fit (bench lens, no stop rule)\n")
    print("| die | noiseless fit's peak, window centred -3, -1.5, 0, 1.5, 3 um off | G noise | final: median, abs |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(0)
    for die in dies:
        config = TrialConfig.build(seed=1000, bench=BENCH.only(), method="hybrid", **RIGS["bench"])
        runner = ServoRunner(config, microscope=microscope("bench", die, "linear", noise=1.0), one_core=True)
        ref, peak = runner.loop.reference, runner.loop.reference.peak
        sensor = ref.gradient.noise(runner.loop.camera.grab()) / ref.gradient.G_desired
        lens = microscope("bench", die, "linear")
        lens.focus_depth_m = runner.microscope.focus_depth_m
        runner.close()
        zs = np.arange(-12.0, 12.0 + 1e-9, 0.25) * UM
        q = np.array(ref.pose, float)
        G = []
        for z in zs:
            q[2] = ref.pose[2] + z
            G.append(gradient_energy(lens.defocused_albedo(lens.die_in_camera(q))))
        curve = np.array(G) / max(G)

        def fitted(samples: list[tuple[float, float]], peak: FocusPeak = peak) -> float | None:
            peak.clear()
            for z, g in samples:
                peak.add(z, g, 0.0)
            fit = peak.fit()
            return None if fit is None else fit[0]

        dither = [peak.dither_m * (1 if k % 2 else -1) for k in range(WINDOW_SAMPLES)]
        centres = np.array([-3.0, -1.5, 0.0, 1.5, 3.0]) * UM
        offsets = [fitted([(c + d, float(np.interp(c + d, zs, curve))) for d in dither]) for c in centres]
        first = " ".join("--" if z is None else f"{z / UM:+.2f}" for z in offsets)
        for extra in SYNTHETIC_NOISE:
            sd = math.hypot(sensor, extra)
            finals = []
            for _ in range(runs):
                centre, samples = 0.0, []
                for k in range(ticks):
                    z = centre + peak.dither_m * (1 if k % 2 else -1)
                    samples.append((z, float(np.interp(z, zs, curve)) * (1.0 + sd * rng.standard_normal())))
                    if len(samples) >= WINDOW_SAMPLES:
                        z0 = fitted(samples[-WINDOW_SAMPLES:])
                        centre = centre if z0 is None else z0
                finals.append(centre / UM)
            print(f"| {die} | {first} | {sd:.1e} | {np.median(finals):+.2f}, {np.median(np.abs(finals)):.2f} |")
            first = ""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dies", default="0,1,2")
    p.add_argument("--seeds", type=int, default=2, help="part 2's development seeds, 1000 .. 1000 + N - 1")
    p.add_argument("--variants", default="vibration", help=f"comma-separated, or all: {', '.join(TRIAL_VARIANTS)}")
    p.add_argument(
        "--readings",
        help="comma-separated texture readings compared in parts 1 and 2 (default: linear,spline; part 2 each "
        "variant's own), of " + ", ".join(TEXTURE_READINGS),
    )
    p.add_argument("--no-trials", action="store_true", help="no part 2")
    p.add_argument("--synthetic", action="store_true", help="part 3: the fit alone with white G noise")
    p.add_argument("--plot", type=Path, help="a figure of G against x for die 0")
    args = p.parse_args()
    dies = [int(d) for d in args.dies.split(",")]
    readings = READINGS if args.readings is None else tuple(args.readings.split(","))
    unknown = [r for r in readings if r not in TEXTURE_READINGS]
    if unknown:
        p.error(f"unknown reading {unknown[0]!r}")
    start, cpu = time.time(), time.process_time()
    print(f"load average at start: {os.getloadavg()[0]:.2f}\n")
    with threadpool_limits(1):
        results = print_renderer(dies, readings)
        if not args.no_trials:
            names = list(TRIAL_VARIANTS) if args.variants == "all" else args.variants.split(",")
            unknown = [n for n in names if n not in TRIAL_VARIANTS]
            if unknown:
                p.error(f"unknown variant {unknown[0]!r}")
            variants = [(n, t) for n in names for t in (TRIAL_VARIANTS[n][3] if args.readings is None else readings)]
            print_trials(variants, dies, [1000 + k for k in range(args.seeds)], readings)
        if args.synthetic:
            synthetic_loop(dies)
    print(
        f"\n{time.time() - start:.0f} s wall, {time.process_time() - cpu:.0f} s CPU, "
        f"load average at the end: {os.getloadavg()[0]:.2f}"
    )
    if args.plot:
        plot(results, dies[0], args.plot)
    return 0


def plot(results: dict, die: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    x = np.arange(0.0, 1.0 + 1e-9, 0.05)
    styles = dict(zip(dict.fromkeys(k[1] for k in results), ("-", "--", "-.", ":")))
    for (rig, interpolation, d), r in results.items():
        if d == die:
            style = styles[interpolation]
            ax.plot(x, 1e4 * (r["curve_x"] - 1), style, marker=".", label=f"{rig}, {interpolation}")
    drop = next(r["drop_3um"] for (rig, _, d), r in results.items() if rig == "bench" and d == die)
    ax.axhspan(-1e4 * drop, 0.0, color="0.85", label="3 um of defocus (bench lens)")
    ax.set_xlabel("stage x shift (object pixels)")
    ax.set_ylabel("G / G(0) - 1  (1e-4)")
    ax.set_title(f"G against the die's sub-pixel position, die {die}, noiseless, in focus")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")


if __name__ == "__main__":
    raise SystemExit(main())
