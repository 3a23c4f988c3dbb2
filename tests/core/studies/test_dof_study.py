"""Tests for core.studies.dof_study: microscope parsing, the trial plan, the verdict logic and the CLI.

The verdict logic is checked on synthetic records (each condition flipped on its own); the one
end-to-end run is tiny (a 3-iteration cap) and tests the machinery, not the verdicts.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.studies import dof_study as D
from core.units import UM
from hvslab.cli import main
from hvslab.studies import parse_microscope


def test_parse_microscope_reads_px_per_mm_and_mm():
    mc = parse_microscope("6.5:600")
    assert (mc.m_px_per_mm, mc.distance_mm, mc.label) == (6.5, 600.0, "m6.5-d600")


@pytest.mark.parametrize("text", ["40", "40:100:3", "a:100", "0:100", "-5:100", "nan:100", "40:10", "40:20000",
                                  "40:inf"])
def test_bad_microscopes_are_refused_with_a_reason(text):
    with pytest.raises(argparse.ArgumentTypeError, match=repr(text)):
        parse_microscope(text)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=20))
def test_any_text_is_a_microscope_or_an_argument_error(text):
    try:
        mc = parse_microscope(text)
    except argparse.ArgumentTypeError:
        return
    assert mc.m_px_per_mm > 0 and 20 <= mc.distance_mm <= 10_000


def test_plan_has_five_trials_per_microscope_and_seed():
    mcs = [D.Microscope(40, 100), D.Microscope(6.5, 600)]
    specs = D.study_specs(mcs, seeds=2, interaction="mean", max_iterations=50)
    assert len(specs) == 2 * 2 * 5 and len({s.trial_id for s in specs}) == len(specs)
    for s in specs:
        c, case = s.config, D._case(s.trial_id)
        mc = mcs[0] if s.box == "m40-d100" else mcs[1]
        assert c.defocus_px_per_m == mc.m_px_per_mm * 1e3 and c.projection_distance_m == mc.distance_mm * 1e-3
        assert c.method == ("intensity" if case.endswith("intensity") else "hybrid")
        assert c.interaction == ("mean" if c.method == "intensity" else "desired")
        assert c.seed == s.start_index and c.max_iterations == 50
        z_um = c.start_offset[2] / UM
        assert z_um == pytest.approx(2800 if case.startswith("far") else 2000)
        assert (c.start_offset[0] > 0) == (case == "6dof")
    with pytest.raises(ValueError, match="once"):
        D.study_specs([D.Microscope(40, 100)] * 2)


def _record(case: str, converged=True, iterations=50, z_um=0.01, **errors) -> dict:
    r = {"trial_id": f"m40-d100-s0-{case}", "box": "m40-d100", "start_index": 0, "converged": converged,
         "iterations": iterations, "stop_reason": "converged: ..." if converged else "max iterations (400) reached",
         **dict.fromkeys(D.IVB_BOUNDS, 0.0)}
    r["err_z_um"] = z_um
    r.update(errors)
    return r


def _paper_like(**changes) -> list[dict]:
    """Records where every claim holds, with ``changes[case]`` applied to that case's record."""
    base = {"6dof": {}, "compare-hybrid": {"iterations": 80, "z_um": 0.2}, "compare-intensity": {"iterations": 120, "z_um": 1.6},
            "far-hybrid": {}, "far-intensity": {"converged": False, "z_um": -2000}}
    return [_record(c, **{**base[c], **changes.get(c.replace("-", "_"), {})}) for c in D.CASES]


def test_the_paper_like_outcome_holds_every_verdict():
    (v,) = D.verdicts(_paper_like())
    assert v["ivb"] and v["compare"] and v["far"] and v["all"]


@pytest.mark.parametrize("changes, failing", [
    ({"6dof": {"converged": False}}, "ivb"),
    ({"6dof": {"err_rx_deg": 0.03}}, "ivb"),
    ({"6dof": {"z_um": -0.25}}, "ivb"),
    ({"compare_intensity": {"converged": False}}, "compare"),
    ({"compare_hybrid": {"converged": False}}, "compare"),
    ({"compare_hybrid": {"z_um": -1.7}}, "compare"),
    ({"compare_hybrid": {"iterations": 120}}, "compare"),
    ({"far_intensity": {"converged": True}}, "far"),
    ({"far_hybrid": {"converged": False}}, "far"),
])
def test_each_condition_fails_its_verdict_alone(changes, failing):
    (v,) = D.verdicts(_paper_like(**changes))
    assert not v[failing] and not v["all"]
    assert all(v[k] for k in ("ivb", "compare", "far") if k != failing)
    converge_too = changes.get("compare_hybrid", {}).get("converged", True) and \
        changes.get("compare_intensity", {}).get("converged", True)
    assert v["compare_both_converge"] == converge_too


def test_evidence_names_what_failed():
    (v,) = D.verdicts(_paper_like(**{"6dof": {"err_ry_deg": -0.05}}))
    assert "ry_deg -0.05" in v["ivb_evidence"]
    assert "fails after 50 it. (max iterations" in v["far_evidence"]
    table = D.format_verdicts([v])
    assert table.count("\n") == 2 and "| m40-d100 | 0 | no:" in table


def test_a_missing_case_is_an_error():
    with pytest.raises(ValueError, match="far-intensity"):
        D.verdicts(_paper_like()[:-1])


def test_cli_runs_writes_the_verdicts_and_the_map(tmp_path, capsys):
    out = tmp_path / "s.parquet"
    assert main(["dof-study", "--microscope", "40:100", "--max-iter", "3", "--workers", "0", "--out", str(out),
                 "--no-progress", "--json"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    rows = json.loads(printed[-1])["verdicts"]
    assert [(r["microscope"], r["all"]) for r in rows] == [("m40-d100", False)]  # 3 iterations converge nothing
    saved = json.loads((tmp_path / "s_verdicts.json").read_text())
    assert saved["verdicts"] == rows and saved["interaction"] == "current"
    assert (tmp_path / "s_map.png").stat().st_size > 1000
    assert np.any(["| m40-d100 | 0 |" in line for line in printed])


@pytest.mark.parametrize("args", [["--microscope", "40"], ["--microscope", "40:5"], ["--seeds", "0"],
                                  ["--interaction", "sharp"], ["--out", "x.csv", "--max-iter", "1", "--workers", "0"]])
def test_cli_bad_input_is_one_line_and_exit_2(args, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["dof-study", *args, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hvslab: error:")
