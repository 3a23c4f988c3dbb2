"""Tests for the hvslab command line (hvslab.cli): bad input -> one line on stderr and exit code 2."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.servo.record import IterationRecord
from hvslab.cli import main


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse must never exit on its own
            rc = ("SystemExit", exc.code)
    return rc, out.getvalue(), err.getvalue()


def _assert_usage_error(argv):
    rc, out, err = _run(argv)
    assert rc == 2, (argv, rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), (argv, err)
    assert lines[0].startswith("hvslab: error:"), (argv, err)
    return lines[0], out


@pytest.mark.parametrize("argv", [
    [],
    ["nonsense"],
    ["trial", "--start=1,2,3"],
    ["trial", "--start=1,2,3,4,5,6,7"],
    ["trial", "--start=a,b,c,d,e,f"],
    ["trial", "--start=1;2;3;4;5;6"],
    ["trial", "--start="],
    ["trial", "--start=nan,0,0,0,0,0"],
    ["trial", "--start=0,0,inf,0,0,0"],
    ["trial", "--desired=0,0,0,0,0"],
    ["trial", "--lambda=-1"],
    ["trial", "--lambda=nan"],
    ["trial", "--lambda-z=-0.5"],
    ["trial", "--mu=inf"],
    ["trial", "--noise=-1"],
    ["trial", "--max-iter=0"],
    ["trial", "--max-iter=2.5"],
    ["trial", "--seed=x"],
    ["trial", "--method=newton"],
    ["trial", "--interaction=median"],
    ["trial", "--defocus-gain=0"],
    ["trial", "--defocus-gain=-40"],
    ["trial", "--projection-distance=5"],
    ["trial", "--projection-distance=20000"],
    ["trial", "--projection-distance=nan"],
    ["trial", "--projection-distance=abc"],
    ["sweep-z", "--defocus-gain=nan"],
    ["trial", "--scenario=no-such-scenario"],
    ["trial", "--light-step=garbage"],
    ["trial", "--light-step=8"],
    ["trial", "--light-step=8:x"],
    ["trial", "--light-step=8:1.5:2"],
    ["trial", "--light-step=-1:1.5"],
    ["trial", "--light-step=8:0"],
    ["trial", "--light-step=8:nan"],
    ["trial", "--light-step=1.5:8"],
    ["trial", "--bogus-flag"],
    ["sweep-z", "--noise=abc"],
    ["bench", "--max-iter=-3"],
    ["bench", "--repeat=0"],
    ["trial", "--plot=trial.jpg"],
    ["trial", "--plot=/no/such/folder/trial.png"],
], ids=lambda a: " ".join(a) or "<no args>")
def test_bad_arguments(argv):
    _assert_usage_error(argv)


def test_start_outside_the_stage_travel():
    line, _ = _assert_usage_error(["trial", "--start=0,0,5000,0,0,0", "--json"])
    assert "z" in line  # names the offending axis


def test_desired_outside_the_stage_travel():
    _assert_usage_error(["trial", "--desired=0,0,0,0,0,25", "--json"])


def test_too_slanted_a_target_or_a_view_off_the_die_is_refused():
    line, _ = _assert_usage_error(["trial", "--desired=0,0,0,5,0,0", "--json"])
    assert "corners blur by 4.32 px" in line and "at most 4 px" in line
    line, _ = _assert_usage_error(["trial", "--desired=0,0,0,3,0,0", "--method=intensity", "--json"])
    assert "corners blur by 2.59 px" in line and "at most 1.5 px" in line
    line, _ = _assert_usage_error(["trial", "--desired=2000,-1500,1000,0,0,0", "--json"])
    assert "would not fill the microscope's field of view" in line
    line, _ = _assert_usage_error(["trial", "--start=0,2000,0,0,0,0", "--json"])
    assert line.endswith("at the start pose the die would not fill the microscope's field of view")


def test_bad_out_extension(tmp_path):
    line, _ = _assert_usage_error(["trial", "--max-iter=1", "--json", f"--out={tmp_path / 'records.txt'}"])
    assert ".csv" in line and ".parquet" in line
    assert not (tmp_path / "records.txt").exists()


_token = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr),
    st.sampled_from(["nan", "inf", "-inf", "1e400", "", "x", "1..2", "--", "0x10", " "]),
)


def _malformed(tokens):
    values = []
    for t in tokens:
        try:
            values.append(float(t))
        except ValueError:
            return True
    return len(values) != 6 or not all(math.isfinite(v) for v in values)


@settings(derandomize=True, deadline=None, max_examples=60)
@given(tokens=st.lists(_token, min_size=0, max_size=9), flag=st.sampled_from(["--start", "--desired"]))
def test_malformed_vectors(tokens, flag):
    if not _malformed(tokens):
        tokens = tokens + ["0"]  # 7 numbers
    _assert_usage_error(["trial", f"{flag}={','.join(tokens)}"])


@settings(derandomize=True, deadline=None, max_examples=30)
@given(text=st.text(alphabet="0123456789:.-en x", max_size=8))
def test_malformed_light_steps(text):
    try:
        it, level = text.split(":")
        ok = int(it) >= 0 and math.isfinite(float(level)) and float(level) > 0
    except ValueError:
        ok = False
    if ok:
        text = text + ":"  # one colon too many
    _assert_usage_error(["trial", f"--light-step={text}"])


def test_trial_json_and_csv(tmp_path):
    out_path = tmp_path / "records.csv"
    rc, out, err = _run(["trial", "--json", "--max-iter", "3", "--out", str(out_path)])
    assert rc == 0, err
    assert err == ""
    summary = json.loads(out.strip().splitlines()[-1])
    assert {"converged", "iterations", "stop_reason", "method", "scenario", "final_error"} <= summary.keys()
    assert summary["iterations"] == 3 and summary["converged"] is False
    assert summary["method"] == "hybrid" and summary["scenario"] == "paper-6dof"
    assert "max iterations" in summary["stop_reason"]
    assert set(summary["final_error"]) == {"x_um", "y_um", "z_um", "rx_deg", "ry_deg", "rz_deg"}
    assert all(math.isfinite(v) for v in summary["final_error"].values())
    # three iterations from 2 mm defocus have not converged: the reported error is still large
    assert abs(summary["final_error"]["z_um"]) > 100
    with open(out_path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == IterationRecord.FIELDS
    assert len(rows) == 4 and [int(float(r[0])) for r in rows[1:]] == [0, 1, 2]


def test_trial_plot(tmp_path):
    path = tmp_path / "trial.png"
    rc, out, err = _run(["trial", "--json", "--max-iter", "3", "--plot", str(path)])
    assert rc == 0 and err == ""
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 20_000


def test_plot_saved_records(tmp_path):
    records = tmp_path / "run.csv"
    assert _run(["trial", "--json", "--max-iter", "3", "--out", str(records)])[0] == 0
    rc, out, err = _run(["plot", str(records)])
    assert rc == 0 and err == "" and (tmp_path / "run.png").read_bytes()[:4] == b"\x89PNG"
    (tmp_path / "other.txt").write_text("not records\n")
    for argv in (["plot", str(tmp_path / "missing.csv")], ["plot", str(tmp_path / "other.txt")],
                 ["plot", str(records), "--out", str(tmp_path / "fig.gif")]):
        _assert_usage_error(argv)


_HEADER = ",".join(IterationRecord.FIELDS)


@settings(derandomize=True, deadline=None, max_examples=40)
@given(body=st.one_of(st.binary(max_size=300),
                      st.text(max_size=300).map(lambda t: (_HEADER + "\n" + t).encode("utf-8", "surrogatepass")),
                      st.lists(st.one_of(st.lists(st.floats().map(repr), min_size=28, max_size=28),
                                         st.lists(st.sampled_from(["1", "x", "", "1e999"]), min_size=27, max_size=29)),
                               min_size=1, max_size=3).map(
                          lambda rows: (_HEADER + "\n" + "\n".join(",".join(r) for r in rows) + "\n").encode())))
def test_plot_of_any_file_is_a_figure_or_one_clear_error(body):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "records.csv"
        path.write_bytes(body)
        rc, out, err = _run(["plot", str(path), "--out", str(Path(d) / "fig.png")])
        assert "Traceback" not in err
        if rc == 0:
            assert (Path(d) / "fig.png").stat().st_size > 0
        else:
            assert rc == 2 and err.startswith("hvslab: error: ") and err.count("\n") == 1


def test_an_interrupted_trial_keeps_the_iterations_it_ran(tmp_path, monkeypatch):
    from core.trial import ServoRunner

    step = ServoRunner.step

    def step_then_interrupt(self):
        if self.iteration == 4:
            raise KeyboardInterrupt
        return step(self)

    monkeypatch.setattr(ServoRunner, "step", step_then_interrupt)
    out_path = tmp_path / "records.csv"
    rc, out, err = _run(["trial", "--json", "--max-iter", "50", "--out", str(out_path)])
    assert rc == 130 and "interrupted; the 4 iterations run are in" in err and "Traceback" not in err
    with open(out_path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == IterationRecord.FIELDS and [int(float(r[0])) for r in rows[1:]] == [0, 1, 2, 3]


def test_sweep_z_json():
    rc, out, err = _run(["sweep-z", "--json"])
    assert rc == 0, err
    data = json.loads(out.strip().splitlines()[-1])
    assert set(data) == {"z_um", "G_per_pixel"}
    z, G = data["z_um"], data["G_per_pixel"]
    assert len(z) == len(G) == 111
    assert z[0] == pytest.approx(-2300.0) and z[-1] == pytest.approx(2100.0)
    assert all(b - a == pytest.approx(40.0) for a, b in zip(z, z[1:]))
    peak = max(range(len(G)), key=G.__getitem__)
    assert abs(z[peak]) <= 40.0  # Fig. 3: a single optimum at focus
    assert G[peak] > 5 * max(G[0], G[-1])


def test_bench_json_keys():
    """Not a timing test: the documented keys, and the refinement phase absent from a short trial."""
    rc, out, err = _run(["bench", "--json", "--max-iter=12", "--repeat=2", "--one-core"])
    assert rc == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert set(result) == {"659x494", "320x240"}
    for r in result.values():
        assert all(r[k] > 0 for k in ("render_ms", "features_ms", "control_ms", "total_ms", "approach_total_ms"))
        assert r["step_ms"] > r["total_ms"]  # a whole step also moves the simulated stage
        assert r["refine_total_ms"] is None and r["iterations"] == 9 and r["repeat"] == 2
        assert r["cpu_steal_pct"] is None or 0.0 <= r["cpu_steal_pct"] <= 100.0


def test_trial_switches_map_onto_the_trial_config():
    from hvslab.cli import build_parser, trial_config

    args = build_parser().parse_args(["trial", "--scenario", "paper-compare", "--focus-wobble", "--no-light-compensation"])
    cfg = trial_config(args)
    assert cfg.focus_wobble and not cfg.light_compensation and cfg.scenario.name == "paper-compare"
    assert not trial_config(build_parser().parse_args(["trial"])).focus_wobble
