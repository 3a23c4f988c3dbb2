"""The ``hvslab`` command line: trials, the z sweep, benchmarks, and the web lab.

Offsets and poses at this edge are in µm and degrees; everything inside is SI.
Bad input gives one line on stderr and exit code 2, never a traceback; every numeric option
states its range in ``--help`` and is checked while parsing, every output before any work
(:mod:`hvslab.outputs`). A closed stdout (``hvslab trial | head -1``) ends the command quietly
with 141, as a Unix tool killed by SIGPIPE does. The servo commands run with one BLAS thread.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from core.servo.laws import LAWS
from hvslab.arguments import (
    MAX_ITERATIONS,
    NOISE,
    SEED,
    Bounded,
    Number,
    UsageError,
    WholeNumber,
    add_bench_options,
    add_microscope_options,
    add_sample_options,
    given_rig,
    sample_die,
)
from hvslab.outputs import RULE, check_file, check_folder, make_parent

MAX_OFFSET_UM, MAX_OFFSET_DEG = 100_000.0, 180.0
"""Bounds of a pose given on the command line (the stage's travel is far smaller, and says so)."""
MAX_LIGHT_LEVEL = 100.0
SIGPIPE_EXIT = 128 + 13
ONE_BLAS_THREAD = ("trial", "sweep-z", "bench", "reproduce", "sweep", "dof-study", "ablation")
"""Commands that run the servo loop: numpy's BLAS threads would compete with its worker thread."""


class _Exit(Exception):
    """argparse's own exit (``--help``): main returns its status instead of raising SystemExit."""

    def __init__(self, status: int):
        self.status = status


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):
        raise UsageError(message)

    def exit(self, status: int = 0, message: str | None = None):
        if message:
            sys.stderr.write(message)
        raise _Exit(status)

    def add_argument(self, *args, **kwargs):
        """An option whose type has a ``range_text`` gets it appended to its help."""
        rng = getattr(kwargs.get("type"), "range_text", None)
        if rng is not None:
            kwargs["help"] = f"{kwargs.get('help', '')} [{rng}]".lstrip()
        return super().add_argument(*args, **kwargs)


def _vector(text: str) -> tuple[float, ...]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:60]!r} is not 6 comma-separated numbers") from None
    if (
        len(values) != 6
        or not np.all(np.isfinite(values))
        or max(map(abs, values[:3])) > MAX_OFFSET_UM
        or max(map(abs, values[3:])) > MAX_OFFSET_DEG
    ):
        raise argparse.ArgumentTypeError(
            f"{text[:60]!r} must be 6 finite numbers x,y,z (µm, |v| <= "
            f"{MAX_OFFSET_UM:g}),rx,ry,rz (deg, |v| <= {MAX_OFFSET_DEG:g})"
        )
    return tuple(values)


def _light_step(text: str) -> tuple[int, float]:
    try:
        it, level = text.split(":")
        step = int(it), float(level)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text[:60]!r} is not ITER:LEVEL, e.g. 8:1.5") from None
    if not (0 <= step[0] <= MAX_ITERATIONS.high and np.isfinite(step[1]) and 0 < step[1] <= MAX_LIGHT_LEVEL):
        raise argparse.ArgumentTypeError(
            f"{text[:60]!r}: iteration must be 0-{MAX_ITERATIONS.high} and level "
            f"a number > 0 and <= {MAX_LIGHT_LEVEL:g}"
        )
    return step


def _suffixed(*suffixes: str):
    def parse(text: str) -> Path:
        path = Path(text)
        if path.suffix.lower() not in suffixes:
            choices = f"{', '.join(suffixes[:-1])} or {suffixes[-1]}"
            raise argparse.ArgumentTypeError(f"{path.name[:60]!r} must end in {choices}")
        return path

    return parse


_plot_path = _suffixed(".png", ".pdf", ".svg")
"""Where a figure goes: a .png, .pdf or .svg path."""
_records_path = _suffixed(".csv", ".parquet")
_config_path = _suffixed(".toml")
"""Where per-iteration records go: a .csv or .parquet path."""


def _gain_range() -> Bounded:
    from core.servo.laws import Gains

    return Number(0.0, 1.0 / Gains().dt_s)  # above 1/dt one step overshoots the error


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hvslab", description="Hybrid defocus visual servoing lab (Cui et al., ICRA 2015).", epilog=RULE)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    _add_trial_parser(sub)
    _add_sweep_z_parser(sub)
    _add_bench_parser(sub)
    _add_plot_parser(sub)
    _add_calibrate_parser(sub)
    _add_serve_parser(sub)

    from hvslab.studies import (
        add_ablation_parser,
        add_dof_study_parser,
        add_reproduce_parser,
        add_sweep_parser,
    )

    add_reproduce_parser(sub)
    add_sweep_parser(sub)
    add_dof_study_parser(sub)
    add_ablation_parser(sub)
    return p


def _add_trial_parser(sub) -> None:
    """The ``trial`` subcommand."""
    from core.studies.scenarios import SCENARIOS

    t = sub.add_parser("trial", help="run one servo trial", epilog=RULE)
    t.add_argument(
        "--scenario",
        choices=tuple(SCENARIOS),
        default=None,
        help="start, target and light schedule (default paper-6dof, or the --config file's)",
    )
    t.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="the trial's whole configuration from a TOML file (written by --save-config or the web lab); "
        "the other options given override it",
    )
    t.add_argument(
        "--save-config",
        type=_config_path,
        metavar="FILE",
        help="write the trial's whole configuration to this TOML file before it runs",
    )
    t.add_argument(
        "--method",
        choices=tuple(LAWS),
        default=None,
        help="the control law: the paper's hybrid (eqs. 27-28), intensity only (eq. 5) or "
        "Gauss-Newton (eq. 3, ViSP's vpServo)",
    )
    t.add_argument(
        "--start",
        type=_vector,
        metavar="X,Y,Z,RX,RY,RZ",
        help=f"start offset from the desired pose: x,y,z µm (|v| <= {MAX_OFFSET_UM:g}), "
        f"rx,ry,rz deg (|v| <= {MAX_OFFSET_DEG:g})",
    )
    t.add_argument(
        "--desired",
        type=_vector,
        metavar="X,Y,Z,RX,RY,RZ",
        help="desired stage pose: x,y,z µm, rx,ry,rz deg (same bounds)",
    )
    t.add_argument(
        "--light-step",
        type=_light_step,
        action="append",
        metavar="ITER:LEVEL",
        help=f"from iteration ITER (0-{MAX_ITERATIONS.high}) the light is LEVEL "
        f"(> 0 and <= {MAX_LIGHT_LEVEL:g}); repeatable",
    )
    t.add_argument("--noise", type=NOISE, default=None, help="sensor noise scale (1 = data sheet, 0 = off; default 1)")
    t.add_argument("--seed", type=SEED, default=None, help="sensor-noise seed (default 0)")
    t.add_argument("--max-iter", type=MAX_ITERATIONS, default=None, help="iteration cap (default: the scenario's)")
    add_bench_options(t)
    add_sample_options(t)
    _add_trial_law_and_output_options(t)


def _add_trial_law_and_output_options(t) -> None:
    """The trial's gains, law and microscope options, and its outputs."""
    from core.servo.config import BLUR_SLOPE_CHOICES, MAX_PROJECTION_DISTANCE_M, MIN_PROJECTION_DISTANCE_M

    gain = _gain_range()
    t.add_argument("--lambda", dest="lam", type=gain, default=None, help="gain of eq. 5 (1/s)")
    t.add_argument("--lambda-z", dest="lam_z", type=gain, default=None, help="gain of eq. 28 (1/s)")
    t.add_argument("--mu", type=Number(0.0, 1e6), default=None, help="LM damping of eq. 5")
    t.add_argument(
        "--interaction",
        choices=("desired", "current", "mean"),
        default=None,
        help="where L_I is built: at I*, at the current image, or their mean",
    )
    t.add_argument("--no-light-compensation", action="store_true", help="the paper's raw intensity error")
    t.add_argument(
        "--measured-noise",
        action="store_true",
        help="stop rule (beyond the paper): judge the focus-peak fit and the residual against the noise "
        "measured on the rig, not the sensor model alone (StopRule.measured_noise)",
    )
    t.add_argument(
        "--plain",
        action="store_true",
        help="the paper's scheme alone (eqs. 5, 27, 28): every addition of docs/method.md off, no "
        "refinement phase; the other options given override it",
    )
    t.add_argument(
        "--focus-wobble",
        action="store_true",
        help="hybrid: read the tilt from the blur of the focus dither (beyond the paper; ~2 ms an iteration)",
    )
    add_microscope_options(t)
    t.add_argument(
        "--blur-slope",
        choices=BLUR_SLOPE_CHOICES,
        default=None,
        help="the controller's m: the simulator's true value, or measured at teaching from the z response "
        "(default: true for ideal-gaussian, measured for a physical preset, as on a real rig)",
    )
    t.add_argument(
        "--projection-distance",
        metavar="MM",
        default=None,
        type=Number(MIN_PROJECTION_DISTANCE_M * 1e3, MAX_PROJECTION_DISTANCE_M * 1e3),
        help="the microscope's perspective centre above the focal plane in mm (default 100)",
    )
    t.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    t.add_argument("--out", type=_records_path, metavar="FILE", help="per-iteration records: .csv or .parquet")
    t.add_argument(
        "--plot",
        type=_plot_path,
        metavar="FILE",
        help="the trial as a Fig. 4-style figure (.png, .pdf, .svg): velocities, pose error, "
        "e_I and e_G, the die's trajectory",
    )


def _add_sweep_z_parser(sub) -> None:
    """The ``sweep-z`` subcommand."""
    s = sub.add_parser("sweep-z", help="G per pixel against stage z (Fig. 3), and where its peak is")
    s.add_argument("--noise", type=NOISE, default=1.0, help="sensor noise scale (1 = data sheet, 0 = off)")
    s.add_argument("--seed", type=SEED, default=0, help="sensor-noise seed")
    add_microscope_options(s)
    s.add_argument("--json", action="store_true", help="print z and G as one JSON line")


def _add_bench_parser(sub) -> None:
    """The ``bench`` subcommand."""
    b = sub.add_parser("bench", help="median ms per iteration over a paper-6dof trial, with CPU time and load")
    b.add_argument("--json", action="store_true", help="print the results as one JSON line")
    b.add_argument("--max-iter", type=MAX_ITERATIONS, default=150, help="iteration cap (default 150)")
    b.add_argument(
        "--repeat",
        type=WholeNumber(1, 100),
        default=1,
        help="run the same seeded trial N times; each iteration keeps its fastest run",
    )
    b.add_argument(
        "--one-core",
        action="store_true",
        help="run the loop's side work inline instead of on a worker thread (for comparison)",
    )
    b.add_argument(
        "--rigs",
        action="store_true",
        help="instead: paper-6dof at 659x494 on the Gaussian ideal rig and on the bench rig (disk PSF, every "
        "disturbance), alternately in one run (--repeat times, default 3), and their ratio",
    )


def _add_plot_parser(sub) -> None:
    """The ``plot`` subcommand."""
    pl = sub.add_parser(
        "plot", help="a Fig. 4-style figure of saved records (the web lab's or trial --out's CSV)", epilog=RULE
    )
    pl.add_argument("records", type=Path, help="a records CSV (with the web lab's JSON beside it, if any)")
    pl.add_argument(
        "--out", type=_plot_path, metavar="FILE", help="the figure (.png, .pdf, .svg; default: beside the CSV, .png)"
    )


def _add_calibrate_parser(sub) -> None:
    """The ``calibrate`` subcommand."""
    c = sub.add_parser("calibrate", help="m of eq. 15 and the focus from a z-stack (a folder of images or a video)")
    c.add_argument(
        "--zstack",
        type=Path,
        required=True,
        metavar="DIR_OR_VIDEO",
        help="images named by z (e.g. z_-0.120mm.png) or listed in zstack.csv (file,z_um); "
        "a video with NAME.csv beside it (frame,z_um)",
    )
    c.add_argument("--plot", type=_plot_path, metavar="FILE", help="a Fig. 3-style figure of G against z")
    c.add_argument("--json", action="store_true", help="print the result as JSON")
    c.set_defaults(func=cmd_calibrate)


def _add_serve_parser(sub) -> None:
    """The ``serve`` subcommand."""
    w = sub.add_parser("serve", help="start the web lab", epilog=RULE)
    w.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    w.add_argument("--port", type=WholeNumber(0, 65535), default=8080, help="port (default 8080; 0 = any free)")
    w.add_argument(
        "--records",
        metavar="DIR",
        default="hvslab-records",
        help="save every trial's records there as it runs, one CSV + JSON per trial "
        "(default: ./hvslab-records); at start, journals a killed server left "
        "running are marked interrupted",
    )
    w.add_argument("--no-records", action="store_true", help="keep the records in memory only")
    w.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="another web origin (e.g. http://lab.example:8000) whose pages may drive the lab; "
        "the page's own origin always may (repeatable)",
    )
    add_sample_options(w)


def trial_config(args: argparse.Namespace):
    from core.servo.config import BENCH_RIG, TrialConfig
    from core.servo.laws import Gains
    from core.studies.scenarios import SCENARIOS, offsets_from_um_deg, scenario_config

    given = (("method", args.method), ("noise", args.noise), ("seed", args.seed))
    overrides: dict = {name: value for name, value in given if value is not None}
    if args.start is not None:
        overrides["start_offset"] = offsets_from_um_deg(args.start)
    if args.desired is not None:
        overrides["desired"] = offsets_from_um_deg(args.desired)
    if args.light_step:
        overrides["light_steps"] = tuple(args.light_step)
    if args.max_iter is not None:
        overrides["max_iterations"] = args.max_iter
    if args.interaction is not None:
        overrides["interaction"] = args.interaction
    if args.no_light_compensation:
        overrides["light_compensation"] = False
    if args.focus_wobble:
        overrides["focus_wobble"] = True
    if args.measured_noise:
        overrides["measured_noise"] = True
    overrides.update(given_rig(args))
    if args.blur_slope is not None:
        overrides["blur_slope"] = args.blur_slope
    if args.projection_distance is not None:
        overrides["projection_distance_m"] = args.projection_distance * 1e-3
    gains = {k: getattr(args, k) for k in ("lam", "lam_z", "mu") if getattr(args, k) is not None}
    if gains:
        overrides["gains"] = replace(Gains(), **gains)
    if args.config is None:
        base = scenario_config(args.scenario or "paper-6dof").updated(**BENCH_RIG)
    else:
        base = TrialConfig.load(args.config)  # ValueError (one line) on a bad file
    if args.config is not None and args.scenario is not None:
        s = SCENARIOS[args.scenario]
        base = base.updated(scenario=s.name, start_offset=s.start_offset, light_steps=s.light_steps)
    return (base.plain() if args.plain else base).updated(**overrides)


def write_records(path: Path, runner) -> None:
    """A runner's records to ``path`` (:func:`core.records.write_records`), ending with the pose
    after the last move once the trial has stopped (:meth:`core.trial.ServoRunner.saved_records`);
    a bad suffix is a UsageError."""
    from core.records import write_records as write

    try:
        write(_records_path(str(path)), runner.saved_records())
    except argparse.ArgumentTypeError as exc:
        raise UsageError(str(exc)) from None


def cmd_trial(args) -> int:
    from core.trial import ServoRunner

    for option, path in (("--out", args.out), ("--plot", args.plot), ("--save-config", args.save_config)):
        if path is not None:
            check_file(path, option)
    config = trial_config(args)
    if args.save_config is not None:
        config.save(make_parent(args.save_config))
    runner = ServoRunner(config, die=sample_die(args))
    try:
        for rec in runner.run():
            if not args.json:
                e = rec.error_um_deg
                print(
                    f"{rec.iteration:4d}  err x {e[0]:9.3f} y {e[1]:9.3f} z {e[2]:9.3f} µm  "
                    f"rx {e[3]:8.4f} ry {e[4]:8.4f} rz {e[5]:8.4f} deg  eI {rec.eI_per_pixel:9.2f}  "
                    f"sigma {rec.sigma_px:6.2f}px"
                )
    except (KeyboardInterrupt, BrokenPipeError) as stop:
        if args.out is not None and runner.records:  # keep what has run
            write_records(args.out, runner)
            why = "interrupted" if isinstance(stop, KeyboardInterrupt) else "stdout closed"
            print(f"hvslab: {why}; the {len(runner.records)} iterations run are in {args.out}", file=sys.stderr)
        raise
    summary = runner.summary()
    if args.out is not None:
        write_records(args.out, runner)
    if args.plot is not None:
        from core.studies.reproduce import fig4, trial_result

        c = runner.config
        fig4(
            make_parent(args.plot),
            trial_result("trial", "hvslab trial", runner),
            title=f"{c.scenario.name} · {c.method} (seed {c.seed})",
        )
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['stop_reason']} after {summary['iterations']} iterations")
        for label, e in (("true error", summary["final_error"]), ("stage sensors", summary["stage_error"])):
            x, y, z, rx, ry, rz = e.values()
            print(f"{label:>13s}: x {x:.3f} y {y:.3f} z {z:.3f} µm  rx {rx:.4f} ry {ry:.4f} rz {rz:.4f} deg")
    return 0


def cmd_sweep_z(args) -> int:
    from core.servo.config import TrialConfig
    from core.studies.scenarios import z_sweep
    from core.trial import build_microscope

    zs, G = z_sweep(build_microscope(TrialConfig.build(noise=args.noise, seed=args.seed, **given_rig(args))))
    if args.json:
        print(json.dumps({"z_um": [round(z * 1e6, 3) for z in zs], "G_per_pixel": [float(g) for g in G]}))
    else:
        for z, g in zip(zs, G):
            print(f"{z * 1e6:8.1f} µm  G/px {g:10.4f}")
        k = int(np.argmax(G))
        print(f"peak: G/px {G[k]:.4f} at z = {zs[k] * 1e6:.1f} µm (step {(zs[1] - zs[0]) * 1e6:.0f} µm)")
    return 0


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _pct(value: float | None) -> str:
    return "not reported" if value is None else f"{value:.0f} %"


def _load_text(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def cmd_bench(args) -> int:
    from core.studies.bench import iteration_benchmark, rig_comparison

    if args.rigs:
        rigs = rig_comparison(max_iterations=args.max_iter, repeat=max(args.repeat, 3))
        print(
            json.dumps(rigs)
            if args.json
            else f"659x494 median ms per iteration: Gaussian ideal rig {rigs['gaussian_ideal_total_ms']:.2f}, "
            f"disk PSF on the bench {rigs['disk_bench_total_ms']:.2f}: ratio {rigs['ratio']:.2f} "
            f"(fastest of {rigs['repeat']} alternating runs per iteration); CPU ms per step "
            f"{rigs['gaussian_ideal_step_cpu_ms']:.2f} and {rigs['disk_bench_step_cpu_ms']:.2f}: "
            f"ratio {rigs['cpu_ratio']:.2f}; load average {_load_text(rigs['load_1min'])}"
        )
        return 0
    result = iteration_benchmark(max_iterations=args.max_iter, repeat=args.repeat, one_core=args.one_core)
    if args.json:
        print(json.dumps(result))
    else:
        for size, r in result.items():
            runs = "" if r["repeat"] == 1 else f", fastest of {r['repeat']} runs"
            print(
                f"{size:>8}: render {r['render_ms']:.2f} ms, features {r['features_ms']:.2f} ms, "
                f"control {r['control_ms']:.2f} ms, total {r['total_ms']:.2f} ms (median of {r['iterations']}{runs}; "
                f"whole step with the simulated stage {r['step_ms']:.2f} ms wall, {r['step_cpu_ms']:.2f} ms CPU; "
                f"approach {_ms(r['approach_total_ms'])}, refinement {_ms(r['refine_total_ms'])}; "
                f"machine: other processes used {_pct(r['others_cpu_pct'])} of its {r['cpus']} cores, "
                f"load {_load_text(r['load_1min'])}; CPU stolen by the hypervisor {_pct(r['cpu_steal_pct'])})"
            )
    return 0


def cmd_calibrate(args) -> int:
    """Fit eq. 15 to a z-stack with the servo's own G and defocus model; µm and px/mm at this edge."""
    from core.studies.calibrate import calibrate_path, plot_calibration

    r = calibrate_path(args.zstack)
    if args.plot is not None:
        try:
            plot_calibration(r, args.plot)
        except OSError as exc:
            raise UsageError(f"--plot {args.plot}: cannot write it ({exc.strerror or exc})") from None
    if args.json:
        print(
            json.dumps(
                {
                    "m_px_per_mm": r.m_px_per_mm,
                    "model_m_px_per_mm": r.model_m_px_per_m * 1e-3 if np.isfinite(r.model_m_px_per_m) else None,
                    "focus_um": r.focus_z_m * 1e6,
                    "peak_um": r.peak_z_m * 1e6,
                    "residual_px": r.residual_px,
                    "frames": len(r.z_m),
                    "frames_used": int(r.used.sum()),
                    "z_um": [round(z * 1e6, 3) for z in r.z_m],
                    "G_per_pixel": r.G_per_pixel.tolist(),
                    **{
                        k: [s if np.isfinite(s) else None for s in v.tolist()]
                        for k, v in (("sigma_px", r.sigma_px), ("model_sigma_px", r.model_sigma_px))
                    },
                    "used": r.used.tolist(),
                },
                allow_nan=False,
            )
        )
    else:
        print(
            f"m = {r.m_px_per_mm:.3f} px/mm (eq. 15; {r.model_m_px_per_m * 1e-3:.3f} by the controller's "
            f"defocus model), focus z = {r.focus_z_m * 1e6:.2f} µm "
            f"(G peaks at {r.peak_z_m * 1e6:.2f} µm), residual {r.residual_px:.3f} px rms "
            f"over {int(r.used.sum())} of {len(r.z_m)} frames"
        )
        if args.plot is not None:
            print(f"wrote {args.plot}")
    return 0


def cmd_serve(args) -> int:
    from core.records import mark_interrupted
    from webapp.app import AppSettings, serve

    if not 0 <= args.port <= 65535:
        raise UsageError(f"port {args.port} is outside 0-65535")
    for origin in args.allow_origin:
        if not origin.startswith(("http://", "https://")):
            raise UsageError(f"--allow-origin {origin}: an origin is http://HOST[:PORT] or https://HOST[:PORT]")
    settings = AppSettings()
    if not args.no_records:
        folder = check_folder(Path(args.records).expanduser().resolve(), "--records")
        folder.mkdir(parents=True, exist_ok=True)
        for path in mark_interrupted(folder):
            print(f"hvslab: {path.name}: a trial a stopped server left running, marked interrupted", file=sys.stderr)
        settings = replace(settings, lab=replace(settings.lab, records_dir=str(folder)))
    die = sample_die(args)
    serve(host=args.host, port=args.port, settings=settings, allowed_origins=tuple(args.allow_origin), die=die)
    return 0


def cmd_plot(args) -> int:
    """Re-plot saved records; the JSON beside a web-lab CSV gives the trial's status."""
    from core.records import journal_status, read_meta, read_records
    from core.servo.config import TrialConfig
    from core.studies.reproduce import TrialResult, fig4

    out = args.out if args.out is not None else args.records.with_suffix(".png")
    try:
        if not args.records.is_file():
            raise UsageError(f"{args.records}: no such file")
        check_file(out, "--out")
        records = read_records(args.records)
        meta_path = args.records.with_suffix(".json")
        meta = read_meta(meta_path) if meta_path.is_file() else {}
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"{args.records}: {exc}" if isinstance(exc, OSError) else str(exc)) from None
    if not records:
        raise UsageError(f"{args.records}: no iterations in it")
    summary = meta.get("summary") or {"converged": False, "iterations": sum(not r.is_final for r in records)}
    status = journal_status(meta, records)
    title = f"{args.records.stem}" + (f" · {status}" if status else "")
    errors_m = np.array([r.error_um_deg[:3] for r in records]) * 1e-6
    trial = TrialResult(
        "plot", str(args.records), TrialConfig(), summary, records, errors_m, np.zeros((1, 1), np.float32), None
    )
    fig4(make_parent(out), trial, title=title, trajectory_title="(d) die position from the target (camera frame)")
    print(f"wrote {out}")
    return 0


COMMANDS = {"trial": cmd_trial, "sweep-z": cmd_sweep_z, "bench": cmd_bench, "serve": cmd_serve, "plot": cmd_plot}


def _blas_threads(command: str):
    """One BLAS thread for the servo commands (restored afterwards), none changed for the rest."""
    if command not in ONE_BLAS_THREAD:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _quiet_stdout() -> None:
    """After a broken pipe: point stdout at /dev/null so the interpreter's last flush is silent."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)


def _one_line(exc: Exception, limit: int = 2000) -> str:
    """The message as one printable line: control characters escaped, at most ``limit`` characters."""
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(exc))
    return text if len(text) <= limit else text[: limit - 3] + "..."


def main(argv: list[str] | None = None) -> int:
    from core.hardware.stage import UnreachablePose

    argv = list(sys.argv[1:] if argv is None else argv)
    # "--start -500,0,..." would read as an option: glue vector values to their flag.
    for i in range(len(argv) - 1, 0, -1):
        if argv[i - 1] in ("--start", "--desired") and argv[i].startswith("-"):
            argv[i - 1 : i + 1] = [f"{argv[i - 1]}={argv[i]}"]
    try:
        args = build_parser().parse_args(argv)
        handler = getattr(args, "func", None) or COMMANDS[args.command]
        with _blas_threads(args.command):
            rc = handler(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return rc
    except _Exit as exc:
        return exc.status
    except (UsageError, UnreachablePose, ValueError) as exc:
        print(f"hvslab: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _quiet_stdout()
        return SIGPIPE_EXIT
    except OSError as exc:  # an output that passed its check and failed later (a full disk, ...)
        print(f"hvslab: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("hvslab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
