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


@pytest.mark.parametrize(
    "argv",
    [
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
        ["trial", "--preset=no-such-lens"],
        ["trial", "--psf=airy"],
        ["trial", "--blur-slope=guessed"],
        ["sweep-z", "--preset=no-such-lens"],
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
        ["trial", "--plot=/proc/no/such/folder/trial.png"],
    ],
    ids=lambda a: " ".join(a) or "<no args>",
)
def test_bad_arguments(argv):
    _assert_usage_error(argv)


def test_start_outside_the_stage_travel():
    line, _ = _assert_usage_error(["trial", "--start=0,0,5000,0,0,0", "--json"])
    assert "z" in line  # names the offending axis


def test_desired_outside_the_stage_travel():
    _assert_usage_error(["trial", "--desired=0,0,0,0,0,25", "--json"])


REGRESSION = ["--ideal", "--preset", "ideal-gaussian", "--psf", "gaussian"]
"""The rig of the records before issue 17 (m = 40 px/mm: a 5 degree tilt blurs the corners by 4 px)."""


def test_too_slanted_a_target_or_a_view_off_the_die_is_refused():
    line, _ = _assert_usage_error(["trial", "--desired=0,0,0,5,0,0", "--json", *REGRESSION])
    assert "corners blur by 4.32 px" in line and "at most 4 px" in line
    line, _ = _assert_usage_error(["trial", "--desired=0,0,0,3,0,0", "--method=intensity", "--json", *REGRESSION])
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
    assert len(rows) == 5 and [int(float(r[0])) for r in rows[1:]] == [0, 1, 2, 3]
    # the last row is the pose after the last move: no command, the errors the JSON reports
    last = IterationRecord.from_row(rows[-1])
    assert last.v == (0.0,) * 6 and math.isnan(last.eI_per_pixel) and last.is_final
    assert not any(IterationRecord.from_row(r).is_final for r in rows[1:-1])
    assert last.error_um_deg == tuple(summary["final_error"].values())
    assert last.stage_error_um_deg == tuple(summary["stage_error"].values())
    assert last.error_um_deg != IterationRecord.from_row(rows[-2]).error_um_deg  # not the last iteration's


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
    for argv in (
        ["plot", str(tmp_path / "missing.csv")],
        ["plot", str(tmp_path / "other.txt")],
        ["plot", str(records), "--out", str(tmp_path / "fig.gif")],
    ):
        _assert_usage_error(argv)


_HEADER = ",".join(IterationRecord.FIELDS)


@settings(derandomize=True, deadline=None, max_examples=40)
@given(
    body=st.one_of(
        st.binary(max_size=300),
        st.text(max_size=300).map(lambda t: (_HEADER + "\n" + t).encode("utf-8", "surrogatepass")),
        st.lists(
            st.one_of(
                st.lists(st.floats().map(repr), min_size=28, max_size=28),
                st.lists(st.sampled_from(["1", "x", "", "1e999"]), min_size=27, max_size=29),
            ),
            min_size=1,
            max_size=3,
        ).map(lambda rows: (_HEADER + "\n" + "\n".join(",".join(r) for r in rows) + "\n").encode()),
    )
)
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
        assert 0 < r["step_cpu_ms"] < 10 * r["step_ms"]  # the CPU time of all the process's threads
        assert r["others_cpu_pct"] is None or 0.0 <= r["others_cpu_pct"] <= 100.0
        assert r["load_1min"] is None or r["load_1min"] >= 0.0
        assert r["cpus"] >= 1


def test_bench_rigs_times_both_rigs_side_by_side():
    """Not a timing test: both rigs ran (in one process) and the ratio is theirs."""
    rc, out, err = _run(["bench", "--rigs", "--json", "--max-iter=8"])
    assert rc == 0, err
    r = json.loads(out.strip().splitlines()[-1])
    assert r["repeat"] == 3 and r["gaussian_ideal_total_ms"] > 0 and r["disk_bench_total_ms"] > 0
    assert r["ratio"] == r["disk_bench_total_ms"] / r["gaussian_ideal_total_ms"]
    assert r["gaussian_ideal_step_cpu_ms"] > 0 and r["disk_bench_step_cpu_ms"] > 0
    assert r["cpu_ratio"] == r["disk_bench_step_cpu_ms"] / r["gaussian_ideal_step_cpu_ms"]


def test_trial_switches_map_onto_the_trial_config():
    from hvslab.cli import build_parser, trial_config

    args = build_parser().parse_args(
        ["trial", "--scenario", "paper-compare", "--focus-wobble", "--no-light-compensation", "--measured-noise"]
    )
    cfg = trial_config(args)
    assert cfg.focus_wobble and not cfg.light_compensation and cfg.scenario.name == "paper-compare"
    assert cfg.measured_noise
    default = trial_config(build_parser().parse_args(["trial"]))
    assert not default.focus_wobble and not default.measured_noise


def test_bench_and_ideal_switch_the_disturbance_profile(tmp_path):
    from core.hardware.disturbances import BENCH, IDEAL
    from hvslab.arguments import UsageError
    from hvslab.cli import build_parser, trial_config

    parse = build_parser().parse_args
    assert trial_config(parse(["trial"])).bench == BENCH  # the command line's default rig
    assert trial_config(parse(["trial", "--ideal"])).bench == IDEAL
    assert trial_config(parse(["trial", "--bench"])).bench == BENCH
    saved = tmp_path / "bench.toml"
    trial_config(parse(["trial", "--bench"])).save(saved)
    assert trial_config(parse(["trial", "--config", str(saved)])).bench == BENCH  # the file's profile
    assert trial_config(parse(["trial", "--config", str(saved), "--ideal"])).bench == IDEAL
    with pytest.raises(UsageError, match="not allowed with"):
        parse(["trial", "--bench", "--ideal"])


def test_the_microscope_options_map_onto_the_trial_config(tmp_path):
    from core.servo.config import TrialConfig
    from hvslab.cli import build_parser, trial_config

    default = trial_config(build_parser().parse_args(["trial"])).microscope
    assert (default.preset, default.psf, default.blur_slope) == ("paper-zoom", "", "")  # the default rig
    assert default.defocus_px_per_m is None
    argv = ["trial", "--preset", "paper-zoom", "--psf", "gaussian", "--blur-slope", "ideal", "--defocus-gain", "7"]
    m = trial_config(build_parser().parse_args(argv)).microscope
    assert (m.preset, m.psf, m.blur_slope, m.defocus_px_per_m) == ("paper-zoom", "gaussian", "ideal", 7e3)
    path = tmp_path / "zoom.toml"
    TrialConfig.build(preset="telecentric-1x", psf="disk").save(path)
    m = trial_config(build_parser().parse_args(["trial", "--config", str(path), "--psf", "gaussian"])).microscope
    assert (m.preset, m.psf) == ("telecentric-1x", "gaussian")  # the file's preset, the option's PSF


def test_an_unknown_preset_in_a_configuration_file_is_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[microscope]\npreset = 'no-such-lens'\n")
    line, _ = _assert_usage_error(["trial", "--config", str(path)])
    assert "unknown microscope preset 'no-such-lens'; known: ideal-gaussian" in line


# -- issue 18 ------------------------------------------------------------------------------


class _ClosedPipe(io.TextIOBase):
    """A stdout whose reader has gone (``| head -1``): every write raises BrokenPipeError."""

    def write(self, text):
        raise BrokenPipeError(32, "Broken pipe")

    def fileno(self):
        raise io.UnsupportedOperation("no descriptor")


def test_a_closed_stdout_ends_quietly_and_keeps_the_records(tmp_path):
    out_path = tmp_path / "records.csv"
    err = io.StringIO()
    with contextlib.redirect_stdout(_ClosedPipe()), contextlib.redirect_stderr(err):
        rc = main(["trial", "--max-iter=3", f"--out={out_path}"])
    assert rc == 141 and "Traceback" not in err.getvalue()
    assert len(out_path.read_text().splitlines()) == 2  # the first iteration ran, then its line failed


def test_a_real_broken_pipe_exits_like_a_unix_tool():
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "hvslab", "sweep-z"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and err == "", err


def _numeric_options():
    from hvslab.cli import build_parser

    for name, sub in build_parser()._subparsers._group_actions[0].choices.items():
        for action in sub._actions:
            if getattr(action.type, "range_text", None) is not None:
                yield name, action


def test_every_numeric_option_states_its_range_and_only_ranged_types_take_numbers():
    found = list(_numeric_options())
    assert len(found) >= 24
    for name, action in found:
        assert action.help.endswith(f"[{action.type.range_text}]"), (name, action.option_strings)
    from hvslab.cli import build_parser

    for sub in build_parser()._subparsers._group_actions[0].choices.values():
        assert not [a for a in sub._actions if a.type in (int, float)], sub.prog


@pytest.mark.parametrize(
    "name,option", [(n, a.option_strings[-1]) for n, a in _numeric_options()], ids=lambda v: str(v)
)
@pytest.mark.parametrize("value", ["1e308", "-1e308", "9" * 40, "9" * 400])
def test_a_huge_number_is_refused_while_parsing(name, option, value, monkeypatch):
    from core.trial import ServoRunner

    monkeypatch.setattr(ServoRunner, "__init__", lambda *a, **k: pytest.fail("a trial ran"))
    line, _ = _assert_usage_error([name, f"{option}={value}"])
    assert option in line


@pytest.mark.parametrize(
    "argv",
    [
        ["trial", "--noise=1e308"],
        ["trial", "--defocus-gain=1e300"],
        ["trial", "--light-step=0:1e300"],
        ["trial", "--start=1e308,0,0,0,0,0"],
        ["sweep", "--n=999999999999999999999999999999"],
        ["serve", "--port=70000"],
        ["trial", "--seed=-1"],
        ["bench", "--repeat=1000000"],
    ],
    ids=" ".join,
)
def test_the_issue_s_overflows_are_usage_errors(argv):
    _assert_usage_error(argv)


def _good_records(tmp_path):
    path = tmp_path / "good.csv"
    rc, _, err = _run(["trial", "--json", "--max-iter=2", f"--out={path}"])
    assert rc == 0, err
    return path


@pytest.fixture()
def captured_figure(monkeypatch):
    """cmd_plot's figure call, captured instead of drawn: (path, trial, title)."""
    import core.studies.reproduce as R

    calls = []
    monkeypatch.setattr(R, "fig4", lambda path, trial, title="", **kw: calls.append((path, trial, title)))
    return calls


@pytest.mark.parametrize(
    "what",
    [
        "json-list",
        "json-summary-text",
        "json-bad-converged",
        "json-invalid",
        "huge-values",
        "huge-iteration",
        "long-field",
        "nul-byte",
        "infinite",
    ],
)
def test_plot_refuses_a_malformed_file_in_one_line(what, tmp_path, captured_figure):
    good = _good_records(tmp_path)
    lines = good.read_text().splitlines()
    path = tmp_path / "bad.csv"
    body = {
        "huge-values": [lines[0], ",".join(["1e308"] * 28)],
        "huge-iteration": [lines[0], "1e308," + lines[1].split(",", 1)[1]],
        "long-field": [lines[0], "1" * 200_000],
        "nul-byte": [lines[0], lines[1].replace(",", "\0", 1)],
        "infinite": [lines[0], lines[1].rsplit(",", 1)[0] + ",inf"],
    }.get(what, lines)
    path.write_text("\n".join(body) + "\n")
    meta = {
        "json-list": "[1,2,3]",
        "json-summary-text": '{"summary": "x"}',
        "json-invalid": "{",
        "json-bad-converged": '{"summary": {"converged": "yes", "iterations": 2}}',
    }
    if what in meta:
        path.with_suffix(".json").write_text(meta[what])
    line, _ = _assert_usage_error(["plot", str(path), f"--out={tmp_path / 'fig.png'}"])
    assert str(path.with_suffix("")) in line and not captured_figure


def test_plot_titles_a_killed_trial_interrupted(tmp_path, captured_figure):
    from core.records import TrialJournal
    from core.servo.config import TrialConfig
    from core.trial import ServoRunner

    cfg = TrialConfig.build(width_px=320, height_px=240, max_iterations=3)
    journal = TrialJournal(tmp_path, "killed", cfg)
    for rec in ServoRunner(cfg).run():
        journal.append(rec)  # never closed: as after kill -9
    rc, out, err = _run(["plot", str(journal.csv_path)])
    assert rc == 0, err
    assert captured_figure[0][2] == "killed · interrupted at iteration 3"


def test_serve_marks_stale_journals_before_the_lab_starts(tmp_path, monkeypatch):
    import subprocess
    import sys

    import webapp.app
    from core.records import read_meta
    from tests.core.test_records import _journal

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    killed = _journal(tmp_path, "killed", pid=int(dead.stdout))
    seen = []
    monkeypatch.setattr(webapp.app, "serve", lambda **kw: seen.append(read_meta(killed.meta_path)["status"]))
    assert main(["serve", f"--records={tmp_path}", "--port=0"]) == 0
    assert seen == ["interrupted at iteration 2"]


def test_a_refusal_says_by_how_much_a_limit_is_passed():
    line, _ = _assert_usage_error(["trial", "--json", "--start=0,0,-3000.0001,0,0,0"])
    assert "z = -3000.000 µm below lower limit -3000.000 µm by 0.0001 µm" in line


def test_the_servo_commands_run_with_one_blas_thread(monkeypatch):
    from threadpoolctl import threadpool_info, threadpool_limits

    import hvslab.cli as cli

    seen = {}

    def record(name):
        def handler(args):
            seen[name] = {m["num_threads"] for m in threadpool_info() if m["user_api"] == "blas"}
            return 0

        return handler

    for name in ("trial", "bench", "sweep-z"):
        monkeypatch.setitem(cli.COMMANDS, name, record(name))
    import hvslab.studies as studies

    monkeypatch.setattr(studies, "cmd_reproduce", record("reproduce"))
    monkeypatch.setattr(studies, "cmd_sweep", record("sweep"))
    with threadpool_limits(limits=2, user_api="blas"):  # as numpy starts on a 2-core machine
        for argv in (["trial"], ["bench"], ["sweep-z"], ["reproduce", "--out=/tmp"], ["sweep", "--workers=0"]):
            assert _run(argv)[0] == 0
        after = {m["num_threads"] for m in threadpool_info() if m["user_api"] == "blas"}
    assert seen == {k: {1} for k in ("trial", "bench", "sweep-z", "reproduce", "sweep")}
    assert after == {2} or after == {1}  # restored (a 1-core BLAS stays 1)


def test_help_lists_the_scenarios_and_helps_every_option():
    from core.studies.scenarios import SCENARIOS
    from hvslab.cli import build_parser

    rc, out, _ = _run(["trial", "--help"])
    assert rc == 0 and all(name in out for name in SCENARIOS)
    assert "Missing folders of an output are made" in out
    for name, sub in build_parser()._subparsers._group_actions[0].choices.items():
        for action in sub._actions:
            assert action.help, (name, action.option_strings or action.dest)


def test_sweep_z_text_says_where_the_peak_is():
    rc, out, err = _run(["sweep-z", "--noise=0"])
    assert rc == 0, err
    last = out.splitlines()[-1]
    assert last.startswith("peak: G/px ") and "at z = " in last
    z = float(last.split("at z = ")[1].split()[0])
    assert abs(z) <= 40.0


def test_a_trial_saves_its_configuration_and_runs_again_from_it(tmp_path):
    """--save-config writes the whole configuration as TOML; --config runs the same trial from
    it (the same summary); options given with --config override the file's."""
    from core.servo.config import TrialConfig

    saved = tmp_path / "deeper" / "trial.toml"
    argv = [
        "trial",
        "--scenario",
        "paper-compare",
        "--method",
        "intensity",
        "--noise",
        "0.5",
        "--max-iter",
        "3",
        "--json",
    ]
    rc, out, err = _run([*argv, "--save-config", str(saved)])
    assert rc == 0, err
    config = TrialConfig.load(saved)
    assert (
        config.law.method == "intensity" and config.microscope.noise == 0.5 and config.scenario.name == "paper-compare"
    )
    assert config.stop.max_iterations == 3
    first = json.loads(out.strip().splitlines()[-1])
    rc, out, err = _run(["trial", "--config", str(saved), "--json"])
    assert rc == 0, err
    assert json.loads(out.strip().splitlines()[-1]) == first
    rc, out, err = _run(["trial", "--config", str(saved), "--method", "hybrid", "--max-iter", "2", "--json"])
    assert rc == 0, err
    again = json.loads(out.strip().splitlines()[-1])
    assert again["method"] == "hybrid" and again["iterations"] == 2 and again["scenario"] == "paper-compare"


@pytest.mark.parametrize(
    "text, message",
    [("[law]\nmethod = 3\n", "law.method"), ("nonsense", "not a TOML file"), ("[lab]\n", "unknown section")],
)
def test_a_bad_configuration_file_is_one_line_and_exit_2(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    rc, out, err = _run(["trial", "--config", str(path)])
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_save_config_is_checked_before_the_trial_runs(monkeypatch):
    import core.trial

    monkeypatch.setattr(core.trial.ServoRunner, "__init__", lambda *a, **k: pytest.fail("the trial ran"))
    rc, out, err = _run(["trial", "--save-config", "/proc/hvslab-nope/c.toml"])
    assert rc == 2 and "--save-config" in err
    rc, out, err = _run(["trial", "--save-config", "c.txt"])
    assert rc == 2 and ".toml" in err
