"""Benchmark: median milliseconds per servo iteration, split by stage of the loop."""

from __future__ import annotations

import time

import numpy as np

from core.hardware.sample import procedural_die
from core.studies.scenarios import scenario_config
from core.trial import ServoRunner

SIZES = ((659, 494), (320, 240))
"""The paper's image size (Sec. IV-A) and a smaller one. At 320 x 240 the view is 1.6 x 1.2 mm
(same 5 µm object pixel): the paper-6dof start, 1.1 mm off-axis, is outside its basin and the
trial stops unconverged, so that median covers the approach only (refine_total_ms is null)."""


def iteration_benchmark(
    max_iterations: int = 150, warmup: int = 3, repeat: int = 1, one_core: bool = False
) -> dict[str, dict[str, float | None]]:
    """Run a paper-6dof trial at each size; return median render/features/control/total ms.

    With ``repeat`` > 1 the same seeded trial runs that many times (identical work, iteration
    for iteration) and each iteration keeps its fastest run before the median: on a shared
    machine that filters out time stolen by other tenants. ``approach_total_ms`` and
    ``refine_total_ms`` split the total median at the start of the refinement phase (see
    :class:`core.servo.StopRule`): the approach has the blurred frames, the reference rebuilds
    and the coarse-to-fine smoothing; the refinement is in focus. ``cpu_steal_pct``: the share
    of the machine's CPU time its hypervisor gave to others during the runs (None where the
    kernel does not report it); above a few percent the figures are slowed by it.
    ``step_ms``: the median wall time of a whole :meth:`ServoRunner.step`, which adds the
    simulated stage's move (reachability, leg lengths) and the record's true pose error.
    """
    if repeat < 1:
        raise ValueError("repeat must be >= 1")
    die = procedural_die()
    out: dict[str, dict[str, float | None]] = {}
    for w, h in SIZES:
        before = cpu_times()
        runs = [
            _timed_trial(
                scenario_config("paper-6dof", width_px=w, height_px=h, max_iterations=max_iterations),
                die,
                warmup,
                one_core,
            )
            for _ in range(repeat)
        ]
        if len({t.shape for t, _ in runs}) != 1:
            raise ValueError(f"the repeated {w}x{h} trials differ in length: not the same work")
        times = np.min([t for t, _ in runs], axis=0)  # (iterations, 5): render, features, control, total, step
        refining = runs[0][1]
        r, f, c, total, step = times.T
        out[f"{w}x{h}"] = {
            "render_ms": float(np.median(r)),
            "features_ms": float(np.median(f)),
            "control_ms": float(np.median(c)),
            "total_ms": float(np.median(total)),
            "step_ms": float(np.median(step)),
            "iterations": len(total),
            "repeat": repeat,
            "approach_total_ms": _median(total[~refining]),
            "refine_total_ms": _median(total[refining]),
            "cpu_steal_pct": steal_percent(before, cpu_times()),
        }
    return out


def _timed_trial(config, die, warmup: int, one_core: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per-iteration (render, features, control, total, whole step) ms after ``warmup``, and
    which iterations refine."""
    runner = ServoRunner(config, die, one_core=one_core)
    recs, step_ms = [], []
    while not runner.done:
        t0 = time.perf_counter()
        rec = runner.step()
        assert rec is not None  # step() returns None only once the runner is done
        step_ms.append((time.perf_counter() - t0) * 1e3)
        recs.append(rec)
    recs, step_ms = recs[warmup:], step_ms[warmup:]
    if not recs:
        raise ValueError(f"the {config.width_px}x{config.height_px} trial stopped before the benchmark could time it")
    t = np.array([(rec.render_ms, rec.features_ms, rec.control_ms) for rec in recs])
    refining = np.array([runner.refining_since is not None and rec.iteration >= runner.refining_since for rec in recs])
    return np.column_stack([t, t.sum(axis=1), step_ms]), refining


def _median(values: np.ndarray) -> float | None:
    """Median, or None (JSON null) for a phase the trial never reached."""
    return float(np.median(values)) if values.size else None


def cpu_times(stat: str = "/proc/stat") -> tuple[int, int] | None:
    """(steal, total) CPU time in clock ticks since boot from Linux's ``/proc/stat``, or None."""
    try:
        with open(stat) as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    ticks = [int(v) for v in fields[1:]]
    return ticks[7], sum(ticks[:8])  # user .. steal; guest time is already inside user


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Percentage of CPU time stolen between two :func:`cpu_times` readings."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])
