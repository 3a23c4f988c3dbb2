"""Record identity: the regression trials of this checkout against another checkout's, column by column.

    python benchmarks/record_identity.py OTHER_CHECKOUT [--out DIR]

Runs each trial below with ``hvslab trial ... --json --out`` in both checkouts (an older layout
with ``core.cli`` works too), then compares every CSV column but the timings, and the JSON
summaries (gains aside). Prints one line per trial; exits 1 when any differs. Run it after a
refactoring that must not change behaviour.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE))  # this checkout's core (for the final row's definition)
TRIALS = {
    "paper-6dof": ["--scenario", "paper-6dof"],
    "compare-hybrid": ["--scenario", "paper-compare"],
    "compare-intensity": ["--scenario", "paper-compare", "--method", "intensity"],
    "start-2.8mm": ["--scenario", "paper-6dof", "--start", "0,0,2800,0,0,2"],
    "start-minus-2mm": ["--start", "0,0,-2000,0,0,2"],
    "light-step": ["--scenario", "paper-light"],
    "tilted-target": ["--scenario", "paper-6dof", "--desired", "0,0,0,0,1.2,0"],
    "focus-wobble": ["--scenario", "paper-6dof", "--focus-wobble"],
    "current-interaction": [
        "--scenario",
        "paper-6dof",
        "--interaction",
        "current",
        "--noise",
        "0",
        "--max-iter",
        "120",
    ],
    "far-perspective": [
        "--scenario",
        "paper-compare",
        "--projection-distance",
        "600",
        "--defocus-gain",
        "20",
        "--max-iter",
        "200",
    ],
}
TIMING = {"render_ms", "features_ms", "control_ms"}
REGRESSION = ["--ideal", "--preset", "ideal-gaussian", "--psf", "gaussian"]
"""The rig of the records before issue 17, for checkouts whose default rig is the bench's."""
RUNNER = (
    "import importlib, os, sys; "
    "cli = importlib.import_module('hvslab.cli' if os.path.isdir('hvslab') else 'core.cli'); "
    "sys.exit(cli.main(sys.argv[1:]))"
)


def run(checkout: Path, name: str, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    csv_path = out / f"{name}.csv"
    rig = REGRESSION if (checkout / "core" / "hardware" / "disturbances").is_dir() else []
    args = [sys.executable, "-c", RUNNER, "trial", *TRIALS[name], *rig, "--json", "--out", str(csv_path)]
    text = subprocess.run(args, cwd=checkout, env=env, check=True, capture_output=True, text=True).stdout
    summary = json.loads(text.strip().splitlines()[-1])
    summary.pop("gains", None)
    summary.pop("held_axes", None)  # new in the redesign: the axes a settled trial held
    summary.pop("stage_error", None)  # new with issue 17: the stage sensors' error
    return summary


def iteration_rows(path: Path) -> list[dict]:
    """A records CSV's iteration rows: without the final row (the pose after the last move, no
    image measured) that ``hvslab trial --out`` ends with since 2026-12-24."""
    from core.servo.record import IterationRecord  # this checkout's: what makes a row the final one

    rows = list(csv.DictReader(path.open()))
    return rows[:-1] if rows and IterationRecord.from_row(list(rows[-1].values())).is_final else rows


def differences(a: Path, b: Path) -> str:
    ra, rb = iteration_rows(a), iteration_rows(b)
    if len(ra) != len(rb):
        return f"{len(ra)} rows against {len(rb)}"
    worst, where = 0.0, ""
    for x, y in zip(ra, rb):
        for k in x:
            if k not in TIMING and x[k] != y.get(k):
                d = abs(float(x[k]) - float(y[k]))
                if d >= worst:
                    worst, where = d, f"iteration {x['iteration']} {k}"
    return f"max |difference| {worst:.3g} at {where}" if where else ""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("other", type=Path)
    p.add_argument("--out", type=Path, default=None, help="keep the records here (default: a temporary folder)")
    args = p.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="hvslab-identity-"))
    bad = 0
    for name in TRIALS:
        folders = []
        for label, checkout in (("other", args.other.resolve()), ("this", HERE)):
            folder = root / label
            folder.mkdir(parents=True, exist_ok=True)
            folders.append((folder, run(checkout, name, folder)))
        (fa, sa), (fb, sb) = folders
        rows = differences(fa / f"{name}.csv", fb / f"{name}.csv")
        summary = "" if sa == sb else f"; summary: {sa.get('stop_reason')!r} -> {sb.get('stop_reason')!r}"
        print(f"{name:20s} {'records identical' if not rows else rows}{summary}", flush=True)
        bad += bool(rows or summary)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
