"""Microscope study: which depth of field and perspective reproduce the paper's Sec. IV-B and IV-C.

``hvslab dof-study [--microscope M:D ...] [--seeds N] [--interaction current|desired|mean]
[--max-iter N] [--workers W] [--out dof_study.parquet] [--resume] [--json]``

A microscope here is a defocus gain m (eq. 15, blur px per mm of defocus) and a projection
distance d (mm: eq. 8's depth Z, the perspective centre above the focal plane). For each
microscope and seed five trials run on the sweep engine (:func:`core.studies.sweep.run_sweep`: every
finished trial saved at once, ``--resume``, Dask workers):

* ``6dof``: the hybrid from the paper-6dof start (Sec. IV-B);
* ``compare-hybrid``, ``compare-intensity``: both laws from the paper-compare start (Sec. IV-C);
* ``far-hybrid``, ``far-intensity``: both from 2.8 mm z, 2° rz (the end of Sec. IV-C).

Three verdicts are drawn from them, the paper's claims as the issue states them:

* **IV-B**: the 6dof trial converged within :data:`IVB_BOUNDS`;
* **IV-C**: both compare trials converged (``compare_both_converge``), the hybrid with the
  smaller |z| error in fewer iterations;
* **far**: from 2.8 mm the hybrid converged and the intensity-only law did not.

Beside the parquet file (one row per trial) it writes ``STEM_verdicts.json`` and the map
``STEM_map.png``: one marker per microscope, coloured by how many verdicts hold for every seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from core.studies.reproduce import HEAVY_BLUR_START_UM_DEG, PAPER_IVB_ERROR
from core.studies.scenarios import offsets_from_um_deg, scenario_config
from core.studies.sweep import TrialSpec

IVB_BOUNDS = {
    "err_x_um": 0.2,
    "err_y_um": 0.2,
    "err_z_um": 0.2,
    "err_rx_deg": PAPER_IVB_ERROR["rx_deg"],
    "err_ry_deg": PAPER_IVB_ERROR["ry_deg"],
    "err_rz_deg": PAPER_IVB_ERROR["rz_deg"],
}
"""|final error| bounds of the IV-B verdict: the paper's z accuracy (0.17 µm, rounded up) on every
translation and its rotations (0.027°, 0.036°, 0.003°), all from Sec. IV-B."""

CASES = ("6dof", "compare-hybrid", "compare-intensity", "far-hybrid", "far-intensity")
DEFAULT_MICROSCOPES = (
    (40.0, 100.0),
    (20.0, 100.0),
    (17.5, 100.0),
    (10.0, 100.0),
    (40.0, 300.0),
    (10.0, 300.0),
    (6.0, 300.0),
    (40.0, 600.0),
    (10.0, 600.0),
    (3.0, 600.0),
)
"""(m px/mm, d mm): hvslab's default microscope (40, 100), deeper depths of field and farther
perspective centres, and three points at m d = 1750-1800 px, near where the intensity-only
baseline's blur bias overtakes its scale cue between 2 and 2.8 mm of defocus."""
DEFAULT_MAX_ITERATIONS = 400


@dataclass(frozen=True)
class Microscope:
    """Defocus gain (blur px per mm, eq. 15) and projection distance (mm)."""

    m_px_per_mm: float
    distance_mm: float

    @property
    def label(self) -> str:
        return f"m{self.m_px_per_mm:g}-d{self.distance_mm:g}"


def study_specs(
    microscopes: list[Microscope],
    seeds: int = 1,
    interaction: str = "current",
    max_iterations: int = DEFAULT_MAX_ITERATIONS,
) -> list[TrialSpec]:
    """The five trials of each microscope and seed (the intensity-only law with ``interaction``)."""
    if len({mc.label for mc in microscopes}) != len(microscopes):
        raise ValueError("each microscope may be given once")
    far = offsets_from_um_deg(HEAVY_BLUR_START_UM_DEG)
    specs = []
    for mc in microscopes:
        for seed in range(seeds):
            for case in CASES:
                method = "intensity" if case.endswith("intensity") else "hybrid"
                extra = {"start_offset": far, "scenario": "heavy-blur"} if case.startswith("far") else {}
                cfg = scenario_config(
                    "paper-6dof" if case == "6dof" else "paper-compare",
                    method=method,
                    interaction=interaction if method == "intensity" else "desired",
                    defocus_px_per_m=mc.m_px_per_mm * 1e3,
                    projection_distance_m=mc.distance_mm * 1e-3,
                    seed=seed,
                    max_iterations=max_iterations,
                    **extra,
                )
                specs.append(TrialSpec(f"{mc.label}-s{seed}-{case}", mc.label, seed, cfg))
    return specs


def _case(trial_id: str) -> str:
    return next(c for c in CASES if trial_id.endswith("-" + c))


def verdicts(records: list[dict]) -> list[dict]:
    """Per (microscope, seed): the IV-B, IV-C and far verdicts, each with its evidence."""
    groups: dict[tuple[str, int], dict[str, dict]] = {}
    for r in records:
        groups.setdefault((r["box"], int(r["start_index"])), {})[_case(r["trial_id"])] = r
    out = []
    for (label, seed), g in groups.items():
        missing = [c for c in CASES if c not in g]
        if missing:
            raise ValueError(f"{label} seed {seed}: no record of {', '.join(missing)}")
        b, ch, ci, fh, fi = (g[c] for c in CASES)
        over = [c for c, bound in IVB_BOUNDS.items() if not abs(b[c]) <= bound]
        ivb = bool(b["converged"]) and not over
        zh, zi = abs(ch["err_z_um"]), abs(ci["err_z_um"])
        both = bool(ch["converged"] and ci["converged"])
        better = both and zh < zi and ch["iterations"] < ci["iterations"]
        far = bool(fh["converged"] and not fi["converged"])
        out.append(
            {
                "microscope": label,
                "seed": seed,
                "ivb": ivb,
                "compare": better,
                "far": far,
                "all": ivb and better and far,
                "compare_both_converge": both,
                "ivb_evidence": (
                    _outcome(b)
                    if not b["converged"]
                    else f"{b['iterations']} it."
                    + ("" if not over else ", over: " + ", ".join(f"{c[4:]} {b[c]:+.3g}" for c in over))
                ),
                "compare_evidence": f"hybrid {_outcome(ch)}; intensity {_outcome(ci)}",
                "far_evidence": f"hybrid {_outcome(fh)}; intensity {_outcome(fi)}",
            }
        )
    return out


def _outcome(r: dict) -> str:
    if r["converged"]:
        return f"{r['iterations']} it., |z| {abs(r['err_z_um']):.3f} µm"
    reason = r["stop_reason"].split(":")[0].split(" (")[0]
    return f"fails after {r['iterations']} it. ({reason}; z {r['err_z_um']:+.0f} µm)"


def format_verdicts(rows: list[dict]) -> str:
    """A Markdown table, one row per microscope and seed."""
    mark = {True: "yes", False: "no"}
    lines = [
        "| microscope | seed | IV-B (6dof) | IV-C (compare) | far (2.8 mm) | all |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for v in rows:
        lines.append(
            f"| {v['microscope']} | {v['seed']} | {mark[v['ivb']]}: {v['ivb_evidence']} | "
            f"{mark[v['compare']]}: {v['compare_evidence']} | {mark[v['far']]}: {v['far_evidence']} | "
            f"{mark[v['all']]} |"
        )
    return "\n".join(lines)


def verdict_map(path: Path, rows: list[dict], microscopes: list[Microscope]) -> None:
    """One marker per microscope at (d, m), coloured by the verdicts that hold for every seed."""
    from matplotlib import colormaps
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    by: dict[str, list[dict]] = {}
    for v in rows:
        by.setdefault(v["microscope"], []).append(v)
    fig = Figure(figsize=(7.0, 4.8), dpi=110, layout="constrained")
    ax = fig.subplots()
    cmap = colormaps["RdYlGn"]
    points = {mc.label: mc for mc in microscopes}
    for label, vs in by.items():
        m, d = points[label].m_px_per_mm, points[label].distance_mm
        held = {k: all(v[k] for v in vs) for k in ("ivb", "compare_both_converge", "compare", "far")}
        n = held["ivb"] + held["compare"] + held["far"]
        ax.scatter([d], [m], s=200, color=cmap(n / 3), edgecolor="k", zorder=3)
        text = " ".join(k if ok else "-" for k, ok in zip(("B", "2", "C", "F"), held.values()))
        ax.annotate(text, (d, m), textcoords="offset points", xytext=(11, 0), ha="left", va="center", fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis, values in (
        (ax.xaxis, [mc.distance_mm for mc in microscopes]),
        (ax.yaxis, [mc.m_px_per_mm for mc in microscopes]),
    ):
        axis.set_ticks(sorted(set(values)), [f"{v:g}" for v in sorted(set(values))])
        axis.set_minor_formatter(NullFormatter())
    ax.margins(0.12)
    for n in range(4):
        ax.scatter([], [], s=80, color=cmap(n / 3), edgecolor="k", label=f"{n} of 3 hold")
    ax.legend(fontsize=7, loc="best")
    ax.set_xlabel("projection distance d (mm)")
    ax.set_ylabel("defocus gain m (blur px per mm)")
    ax.grid(True, which="major", alpha=0.3)
    seeds = len({v["seed"] for v in rows})
    ax.set_title(
        f"Which claims hold for all of {seeds} seed(s): B = IV-B (6dof), 2 = both laws converge from "
        "2 mm,\nC = IV-C (2 and the hybrid has the smaller |z| in fewer iterations), F = only the hybrid "
        "converges from 2.8 mm",
        fontsize=8,
    )
    fig.savefig(path)


def companion_paths(out: Path) -> tuple[Path, Path]:
    """(verdicts JSON, map PNG) beside the parquet file."""
    return out.with_name(out.stem + "_verdicts.json"), out.with_name(out.stem + "_map.png")
