"""Tests for ``hvslab calibrate``: m and the focus from a simulated z-stack, and bad input as one
line on stderr with exit code 2 (tolerances as in tests/core/studies/test_calibrate.py)."""

from __future__ import annotations

import json

import pytest

from core.studies.calibrate import write_simulated_zstack
from tests.hvslab.test_cli import _run

STEP_M = 20e-6


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """m = 30 px/mm, 0.6 px of blur a step, focus at z = 0 between two frames."""
    folder = tmp_path_factory.mktemp("zstack")
    write_simulated_zstack(folder, -0.31e-3, 0.31e-3, STEP_M, 30e3, noise=1.0, seed=3)
    return folder


def test_calibrate_json_and_plot(stack, tmp_path):
    plot = tmp_path / "fig3.png"
    rc, out, err = _run(["calibrate", "--zstack", str(stack), "--json", "--plot", str(plot)])
    assert rc == 0 and err == "", err
    r = json.loads(out.splitlines()[-1])
    assert abs(r["m_px_per_mm"] / 30.0 - 1.0) <= 0.05, r["m_px_per_mm"]
    assert abs(r["focus_um"]) <= STEP_M * 1e6, r["focus_um"]
    assert r["model_m_px_per_mm"] > 0 and r["residual_px"] < 0.1
    assert r["frames"] == 32 and 10 <= r["frames_used"] <= r["frames"]
    assert len(r["z_um"]) == len(r["G_per_pixel"]) == len(r["sigma_px"]) == len(r["used"]) == 32
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_calibrate_prints_m_focus_and_residual(stack):
    rc, out, err = _run(["calibrate", "--zstack", str(stack)])
    assert rc == 0 and err == ""
    assert "px/mm" in out and "µm" in out and "residual" in out


@pytest.mark.parametrize("argv", [
    ["calibrate"],
    ["calibrate", "--zstack"],
    ["calibrate", "--zstack", "/nonexistent/zstack"],
    ["calibrate", "--zstack", "{empty}"],
    ["calibrate", "--zstack", "{empty}/notes.txt"],
    ["calibrate", "--zstack", "{stack}", "--plot", "{empty}/fig.jpg"],
    ["calibrate", "--zstack", "{stack}", "--plot", "/nonexistent/fig.png"],
    ["calibrate", "--zstack", "{stack}", "--plot", "{empty}/folder.png"],
])
def test_bad_input_is_one_line_and_exit_2(argv, stack, tmp_path):
    (tmp_path / "notes.txt").write_text("no images here")
    (tmp_path / "folder.png").mkdir()
    argv = [a.format(empty=tmp_path, stack=stack) for a in argv]
    rc, _, err = _run(argv)
    assert rc == 2, (argv, rc, err)
    assert len(err.splitlines()) == 1 and err.startswith("hvslab: error:"), err
