"""Side-by-side benchmark: ``hvslab bench`` of this checkout against another one, interleaved.

    python benchmarks/compare_bench.py OTHER_CHECKOUT [--rounds 3] [--repeat 3]

Each round runs the other checkout's bench, then this one's, in fresh processes with numpy's
BLAS held to one thread, and prints the median total ms per iteration at each size; the last
lines give the median over rounds and the ratio (this / other). A benchmark, not a test: it
prints figures. The other checkout may be an older layout (``core.cli``) or this one's
(``hvslab.cli``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
RUNNER = (
    "import importlib, os, sys; "
    "cli = importlib.import_module('hvslab.cli' if os.path.isdir('hvslab') else 'core.cli'); "
    "sys.exit(cli.main(['bench', '--json', '--repeat', sys.argv[1]]))"
)


def bench(checkout: Path, repeat: int) -> dict[str, float]:
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "PYTHONPATH": str(checkout),
    }
    out = subprocess.run(
        [sys.executable, "-c", RUNNER, str(repeat)], cwd=checkout, env=env, check=True, capture_output=True, text=True
    ).stdout
    result = json.loads(out.strip().splitlines()[-1])
    return {size: r["total_ms"] for size, r in result.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("other", type=Path, help="the other checkout (e.g. a git worktree of an older commit)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--repeat", type=int, default=3, help="hvslab bench --repeat (each iteration's fastest run)")
    args = p.parse_args()
    if not (args.other / "core").is_dir():
        p.error(f"{args.other} is not an hvslab checkout (no core/ folder)")
    runs: dict[str, list[dict[str, float]]] = {"other": [], "this": []}
    for k in range(args.rounds):
        for name, checkout in (("other", args.other.resolve()), ("this", HERE)):
            r = bench(checkout, args.repeat)
            runs[name].append(r)
            print(f"round {k + 1} {name:5s} " + "  ".join(f"{s} {v:.2f} ms" for s, v in r.items()), flush=True)
    for size in runs["this"][0]:
        this = statistics.median(r[size] for r in runs["this"])
        other = statistics.median(r[size] for r in runs["other"])
        print(f"{size}: median total {this:.2f} ms here, {other:.2f} ms there, ratio {this / other:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
