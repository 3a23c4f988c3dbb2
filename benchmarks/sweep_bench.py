"""Throughput of ``hvslab sweep`` on 1 and on 2 local Dask workers (goal: >= 1.8x on 2).

    /work/venv/bin/python benchmarks/sweep_bench.py [--trials 24] [--max-iter 60] [--workers 1,2] [--json]

Each configuration gets a fresh LocalCluster (127.0.0.1, processes, one thread each). Before
the clock starts every worker builds the die and imports the servo (``client.run``), so the
figure is the steady-state rate of the sweep machinery itself: scheduling, the trials, and the
atomic write of every result in the client. The trials are the sweep's own (paper box, both
methods, same seed), with a small iteration cap so the benchmark runs in about a minute.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _warm() -> bool:
    from core.hardware.sample import procedural_die

    procedural_die()
    return True


def measure(workers: int, trials: int, max_iterations: int, seed: int = 0) -> dict:
    from core.studies.sweep import default_boxes, local_cluster, make_specs, run_sweep

    boxes = [b for b in default_boxes() if b.name == "paper"]
    specs = make_specs((trials + 1) // 2, boxes, seed=seed, max_iterations=max_iterations)[:trials]
    with tempfile.TemporaryDirectory() as tmp, local_cluster(workers) as client:
        client.run(_warm)
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = run_sweep(specs, Path(tmp) / "bench.parquet", client=client, progress=False)
        wall = time.perf_counter() - t0
    busy = sum(r["elapsed_s"] for r in res.records)
    cpu = sum(r["cpu_s"] for r in res.records)
    return {
        "workers": workers,
        "trials": len(specs),
        "wall_s": wall,
        "trials_per_s": len(specs) / wall,
        "trial_s_mean": busy / len(specs),
        "trial_cpu_s_mean": cpu / len(specs),
        "iterations": sum(r["iterations"] for r in res.records),
        "load_before": load,
        "load_after": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=24)
    p.add_argument("--max-iter", type=int, default=60)
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    p.add_argument("--repeat", type=int, default=2, help="rounds over the worker counts; the best round counts")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    counts = [int(w) for w in args.workers.split(",")]
    best: dict[int, dict] = {}
    for _ in range(max(1, args.repeat)):  # interleaved, so slow spells of other load hit every count
        for w in counts:
            r = measure(w, args.trials, args.max_iter)
            if w not in best or r["wall_s"] < best[w]["wall_s"]:
                best[w] = r
    rows = [best[w] for w in counts]
    base = rows[0]["trials_per_s"]
    for r in rows:
        r["speedup"] = r["trials_per_s"] / base
    if args.json:
        print(json.dumps(rows))
    else:
        print(
            f"best of {max(1, args.repeat)} interleaved rounds; {rows[0]['trials']} trials each, "
            f"iteration cap {args.max_iter}"
        )
        print(
            f"{'workers':>7} {'wall s':>7} {'trials/s':>9} {'s/trial':>8} {'cpu s/trial':>11} {'speed-up':>8}"
            f"  load avg before/after ({rows[0]['cpus']} CPUs)"
        )
        for r in rows:
            print(
                f"{r['workers']:>7} {r['wall_s']:>7.2f} {r['trials_per_s']:>9.3f} {r['trial_s_mean']:>8.3f} "
                f"{r['trial_cpu_s_mean']:>11.3f} {r['speedup']:>7.2f}x  {r['load_before']:.2f}/{r['load_after']:.2f}"
            )
        print(
            "s/trial: mean wall time of a trial on its worker; cpu s/trial: its CPU time. When s/trial grows "
            "with the worker count but cpu s/trial does not, the workers are waiting for a CPU (each other "
            "or other load on the machine)."
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
