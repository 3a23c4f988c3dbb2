"""The ``hvslab`` command line: trials, the z sweep, benchmarks, and the web lab.

Offsets and poses at this edge are in µm and degrees; everything inside is SI.
Bad input gives one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from core.servo.laws import LAWS
from hvslab.arguments import finite_number, whole_number


class UsageError(Exception):
    """A bad argument or an impossible request: reported as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # noqa: D401 - argparse hook
        raise UsageError(message)


def _vector(text: str) -> tuple[float, ...]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not 6 comma-separated numbers") from None
    if len(values) != 6 or not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"{text!r} must be 6 finite numbers x,y,z (µm),rx,ry,rz (deg)")
    return tuple(values)


def _light_step(text: str) -> tuple[int, float]:
    try:
        it, level = text.split(":")
        step = int(it), float(level)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not ITER:LEVEL, e.g. 8:1.5") from None
    if step[0] < 0 or not (np.isfinite(step[1]) and step[1] > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: iteration must be >= 0 and level a number > 0")
    return step


def _plot_path(text: str) -> Path:
    """Where a trial's figure goes: a .png, .pdf or .svg path in an existing folder."""
    path = Path(text)
    if path.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise argparse.ArgumentTypeError(f"{path.name!r} must end in .png, .pdf or .svg")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{str(path.parent)!r} is not an existing folder")
    return path


def _records_path(text: str) -> Path:
    """Where per-iteration records go: a .csv or .parquet path (checked before any trial runs)."""
    path = Path(text)
    if path.suffix.lower() not in (".csv", ".parquet"):
        raise argparse.ArgumentTypeError(f"{path.name!r} must end in .csv or .parquet")
    return path


_nonneg = finite_number(0.0)
_positive_int = whole_number(1)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hvslab", description="Hybrid defocus visual servoing lab (Cui et al., ICRA 2015).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("trial", help="run one servo trial")
    t.add_argument("--scenario", default="paper-6dof")
    t.add_argument(
        "--method",
        choices=tuple(LAWS),
        default="hybrid",
        help="the control law (default hybrid: the paper's eqs. 27-28)",
    )
    t.add_argument("--start", type=_vector, help="start offset from the desired pose: x,y,z µm, rx,ry,rz deg")
    t.add_argument("--desired", type=_vector, help="desired stage pose: x,y,z µm, rx,ry,rz deg")
    t.add_argument("--light-step", type=_light_step, action="append", help="ITER:LEVEL, repeatable")
    t.add_argument("--noise", type=_nonneg, default=1.0, help="sensor noise scale (1 = data sheet, 0 = off)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--max-iter", type=_positive_int, default=None)
    t.add_argument("--lambda", dest="lam", type=_nonneg, default=None, help="gain of eq. 5 (1/s)")
    t.add_argument("--lambda-z", dest="lam_z", type=_nonneg, default=None, help="gain of eq. 28 (1/s)")
    t.add_argument("--mu", type=_nonneg, default=None, help="LM damping of eq. 5")
    t.add_argument("--interaction", choices=("desired", "current", "mean"), default=None)
    t.add_argument("--no-light-compensation", action="store_true", help="the paper's raw intensity error")
    t.add_argument(
        "--focus-wobble",
        action="store_true",
        help="hybrid: read the tilt from the blur of the focus dither (beyond the paper; ~2 ms an iteration)",
    )
    t.add_argument(
        "--defocus-gain",
        type=finite_number(0.0, strict=True),
        default=None,
        metavar="PX_PER_MM",
        help="m of eq. 15 in blur px per mm of defocus (default 40): the microscope's depth of field",
    )
    t.add_argument(
        "--projection-distance",
        type=finite_number(0.0, strict=True),
        default=None,
        metavar="MM",
        help="the microscope's perspective centre above the focal plane in mm (default 100)",
    )
    t.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    t.add_argument("--out", type=_records_path, help="per-iteration records: .csv or .parquet")
    t.add_argument(
        "--plot",
        type=_plot_path,
        metavar="FILE",
        help="the trial as a Fig. 4-style figure (.png, .pdf, .svg): velocities, pose error, "
        "e_I and e_G, the die's trajectory",
    )

    s = sub.add_parser("sweep-z", help="G per pixel against stage z (Fig. 3)")
    s.add_argument("--noise", type=_nonneg, default=1.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--defocus-gain", type=finite_number(0.0, strict=True), default=40.0, metavar="PX_PER_MM")
    s.add_argument("--json", action="store_true")

    b = sub.add_parser("bench", help="median ms per iteration over a paper-6dof trial")
    b.add_argument("--json", action="store_true")
    b.add_argument("--max-iter", type=_positive_int, default=150)
    b.add_argument(
        "--repeat",
        type=_positive_int,
        default=1,
        help="run the same seeded trial N times; each iteration keeps its fastest run",
    )
    b.add_argument(
        "--one-core",
        action="store_true",
        help="run the loop's side work inline instead of on a worker thread (for comparison)",
    )

    pl = sub.add_parser("plot", help="a Fig. 4-style figure of saved records (the web lab's or trial --out's CSV)")
    pl.add_argument("records", type=Path, help="a records CSV")
    pl.add_argument("--out", type=_plot_path, help="the figure (.png, .pdf, .svg; default: beside the CSV, .png)")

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

    w = sub.add_parser("serve", help="start the web lab")
    w.add_argument("--host", default="127.0.0.1")
    w.add_argument("--port", type=int, default=8080)
    w.add_argument(
        "--records",
        metavar="DIR",
        default="hvslab-records",
        help="save every trial's records there as it runs, one CSV + JSON per trial (default: ./hvslab-records)",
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

    from hvslab.studies import (
        add_dof_study_parser,
        add_reproduce_parser,
        add_sweep_parser,
    )

    add_reproduce_parser(sub)
    add_sweep_parser(sub)
    add_dof_study_parser(sub)
    return p


def trial_config(args: argparse.Namespace):
    from core.servo.laws import Gains
    from core.studies.scenarios import offsets_from_um_deg, scenario_config

    overrides: dict = {"method": args.method, "noise": args.noise, "seed": args.seed}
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
    if args.defocus_gain is not None:
        overrides["defocus_px_per_m"] = args.defocus_gain * 1e3
    if args.projection_distance is not None:
        overrides["projection_distance_m"] = args.projection_distance * 1e-3
    gains = {k: getattr(args, k) for k in ("lam", "lam_z", "mu") if getattr(args, k) is not None}
    if gains:
        overrides["gains"] = replace(Gains(), **gains)
    return scenario_config(args.scenario, **overrides)


def write_records(path: Path, runner) -> None:
    from core.servo.record import IterationRecord

    try:
        path = _records_path(str(path))
    except argparse.ArgumentTypeError as exc:
        raise UsageError(str(exc)) from None
    rows = [r.row() for r in runner.records]
    if path.suffix.lower() == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = list(zip(*rows)) if rows else [() for _ in IterationRecord.FIELDS]
        pq.write_table(pa.table({k: list(c) for k, c in zip(IterationRecord.FIELDS, cols)}), path)
        return
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(IterationRecord.FIELDS)
        w.writerows(rows)


def cmd_trial(args) -> int:
    from core.trial import ServoRunner

    runner = ServoRunner(trial_config(args))
    try:
        for rec in runner.run():
            if not args.json:
                e = rec.error_um_deg
                print(
                    f"{rec.iteration:4d}  err x {e[0]:9.3f} y {e[1]:9.3f} z {e[2]:9.3f} µm  "
                    f"rx {e[3]:8.4f} ry {e[4]:8.4f} rz {e[5]:8.4f} deg  eI {rec.eI_per_pixel:9.2f}  "
                    f"sigma {rec.sigma_px:6.2f}px"
                )
    except KeyboardInterrupt:
        if args.out is not None and runner.records:  # keep what has run
            write_records(args.out, runner)
            print(f"hvslab: interrupted; the {len(runner.records)} iterations run are in {args.out}", file=sys.stderr)
        raise
    summary = runner.summary()
    if args.out is not None:
        write_records(args.out, runner)
    if args.plot is not None:
        from core.studies.reproduce import fig4, trial_result

        c = runner.config
        fig4(
            args.plot,
            trial_result("trial", "hvslab trial", runner),
            title=f"{c.scenario.name} · {c.method} (seed {c.seed})",
        )
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['stop_reason']} after {summary['iterations']} iterations")
    return 0


def cmd_sweep_z(args) -> int:
    from core.servo.config import TrialConfig
    from core.studies.scenarios import z_sweep
    from core.trial import build_microscope

    zs, G = z_sweep(
        build_microscope(TrialConfig.build(noise=args.noise, seed=args.seed, defocus_px_per_m=args.defocus_gain * 1e3))
    )
    if args.json:
        print(json.dumps({"z_um": [round(z * 1e6, 3) for z in zs], "G_per_pixel": [float(g) for g in G]}))
    else:
        for z, g in zip(zs, G):
            print(f"{z * 1e6:8.1f} µm  G/px {g:10.4f}")
    return 0


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def _pct(value: float | None) -> str:
    return "not reported" if value is None else f"{value:.0f} %"


def cmd_bench(args) -> int:
    from core.studies.bench import iteration_benchmark

    result = iteration_benchmark(max_iterations=args.max_iter, repeat=args.repeat, one_core=args.one_core)
    if args.json:
        print(json.dumps(result))
    else:
        for size, r in result.items():
            runs = "" if r["repeat"] == 1 else f", fastest of {r['repeat']} runs"
            print(
                f"{size:>8}: render {r['render_ms']:.2f} ms, features {r['features_ms']:.2f} ms, "
                f"control {r['control_ms']:.2f} ms, total {r['total_ms']:.2f} ms (median of {r['iterations']}{runs}; "
                f"whole step with the simulated stage {r['step_ms']:.2f} ms; "
                f"approach {_ms(r['approach_total_ms'])}, refinement {_ms(r['refine_total_ms'])}; "
                f"CPU stolen by the hypervisor {_pct(r['cpu_steal_pct'])})"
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
    from webapp.app import AppSettings, serve

    if not 0 <= args.port <= 65535:
        raise UsageError(f"port {args.port} is outside 0-65535")
    for origin in args.allow_origin:
        if not origin.startswith(("http://", "https://")):
            raise UsageError(f"--allow-origin {origin}: an origin is http://HOST[:PORT] or https://HOST[:PORT]")
    settings = AppSettings()
    if not args.no_records:
        folder = Path(args.records).expanduser().resolve()
        if folder.exists() and not folder.is_dir():
            raise UsageError(f"--records {args.records}: not a directory")
        try:  # a real write, not os.access: that one answers for the real uid, and yes for root
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=folder):
                pass
        except OSError as exc:
            raise UsageError(
                f"--records {args.records}: cannot write there ({exc.strerror or exc}); "
                "use another folder or --no-records"
            ) from None
        settings = replace(settings, lab=replace(settings.lab, records_dir=str(folder)))
    serve(host=args.host, port=args.port, settings=settings, allowed_origins=tuple(args.allow_origin))
    return 0


def cmd_plot(args) -> int:
    """Re-plot saved records; the JSON beside a web-lab CSV gives the trial's status."""
    from core.records import read_records
    from core.servo.config import TrialConfig
    from core.studies.reproduce import TrialResult, fig4

    if not args.records.is_file():
        raise UsageError(f"{args.records}: no such file")
    try:
        records = read_records(args.records)
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{args.records}: {exc}") from None
    if not records:
        raise UsageError(f"{args.records}: no iterations in it")
    meta_path = args.records.with_suffix(".json")
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    summary = meta.get("summary") or {"converged": False, "iterations": len(records)}
    title = f"{args.records.stem}" + (f" · {meta['status']}" if "status" in meta else "")
    errors_m = np.array([r.error_um_deg[:3] for r in records]) * 1e-6
    trial = TrialResult(
        "plot", str(args.records), TrialConfig(), summary, records, errors_m, np.zeros((1, 1), np.float32), None
    )
    out = args.out if args.out is not None else args.records.with_suffix(".png")
    fig4(out, trial, title=title, trajectory_title="(d) die position from the target (camera frame)")
    print(f"wrote {out}")
    return 0


COMMANDS = {"trial": cmd_trial, "sweep-z": cmd_sweep_z, "bench": cmd_bench, "serve": cmd_serve, "plot": cmd_plot}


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
        return handler(args)
    except (UsageError, UnreachablePose, ValueError) as exc:
        print(f"hvslab: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hvslab: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
