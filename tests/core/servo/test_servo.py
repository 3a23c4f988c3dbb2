"""Tests for core.servo.loop: whole trials (paper Sec. IV-C), stepping, light changes, teaching a new
desired pose, configuration validation and the per-iteration records."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import numpy as np
import pytest

from core.hardware.stage import AXES, UnreachablePose
from core.servo.config import TrialConfig
from core.servo.laws import Gains
from core.servo.record import IterationRecord
from core.servo.stop import StopRule
from core.servo.targets import pose_problem
from core.servo.teaching import z_step_frames
from core.servo.zdrive.focus import aligned
from core.studies.scenarios import offsets_from_um_deg, scenario_config
from core.trial import ServoRunner
from hvslab.cli import UsageError, write_records

SMALL = dict(width_px=320, height_px=240)
NEAR = (20e-6, -10e-6, 100e-6, 0.0, 0.0, 0.01)  # a start offset a few iterations cannot fix


def _converged_run(cfg: TrialConfig) -> ServoRunner:
    """Run ``cfg`` to its end and require convergence."""
    runner = ServoRunner(cfg)
    list(runner.run())
    assert runner.converged, runner.stop_reason
    return runner


def _assert_within_paper_ivb(err: dict) -> None:
    """|z|, |rx|, |ry| within the paper's Sec. IV-B accuracy (0.2 µm rounded up, 0.027°, 0.036°)."""
    assert abs(err["z_um"]) < 0.2 and abs(err["rx_deg"]) < 0.027 and abs(err["ry_deg"]) < 0.036


@pytest.fixture(scope="module")
def compare_trial():
    """Sec. IV-C, hybrid: start 2 mm z and 2 degrees rz from the in-focus desired pose."""
    runner = ServoRunner(scenario_config("paper-compare"))
    records = list(runner.run())
    return runner, records


@pytest.fixture
def small_runner():
    return ServoRunner(TrialConfig.build(start_offset=NEAR, max_iterations=50, **SMALL))


# ----------------------------------------------------------------------------------------
# a full trial
# ----------------------------------------------------------------------------------------

def test_hybrid_paper_compare_converges_accurately(compare_trial):
    runner, records = compare_trial
    assert runner.converged and runner.done and runner.z_source == "focus peak"
    assert runner.stop_reason.startswith("converged")
    assert len(records) == runner.iteration < runner.config.max_iterations
    err = runner.summary()["final_error"]
    assert abs(err["x_um"]) < 0.1 and abs(err["y_um"]) < 0.1
    assert abs(err["z_um"]) < 1.0  # the paper: 0.26 µm hybrid vs 1.66 µm intensity only
    assert abs(err["rz_deg"]) < 0.003
    assert abs(err["rx_deg"]) < 0.04 and abs(err["ry_deg"]) < 0.04  # the paper's Sec. IV-B bounds
    np.testing.assert_allclose(list(err.values()), runner.pose_error(), rtol=1e-12)
    # it really started far away: 2 mm defocus, 2 degrees
    first = records[0].error_um_deg
    assert abs(first[2]) == pytest.approx(2000.0, rel=0.01) and abs(first[5]) == pytest.approx(2.0, rel=0.01)
    assert records[0].sigma_px > 50 and records[-1].sigma_px < 1


def test_the_stage_sensors_error_is_the_pose_less_the_taught_one(compare_trial):
    """Issue 17 item 4: the error the paper could measure, beside the simulator's true one."""
    runner, records = compare_trial
    first = records[0].stage_error_um_deg
    # the start is 2 mm above and 2 degrees about z from the taught pose, on the stage's axes
    assert first[2] == pytest.approx(2000.0, abs=1e-6) and first[5] == pytest.approx(2.0, abs=6e-5)  # 1 µrad steps
    q, taught = np.asarray(runner.stage.pose()), np.asarray(runner.desired_pose)
    stage = runner.summary()["stage_error"]
    np.testing.assert_allclose(list(stage.values())[:3], (q - taught)[:3] * 1e6, atol=1e-9)
    np.testing.assert_allclose(list(stage.values())[3:], np.degrees(q - taught)[3:], atol=1e-12)
    # on an ideal rig the die is fixed to the stage: |true| and |stage| agree per axis magnitude
    true = np.abs(list(runner.summary()["final_error"].values()))
    np.testing.assert_allclose(np.abs(list(stage.values()))[:3], true[:3], atol=0.05)


def test_a_stopped_trial_stays_stopped(compare_trial):
    runner, records = compare_trial
    n = len(runner.records)
    assert runner.step() is None and runner.step() is None
    assert len(runner.records) == n and list(runner.run()) == []


def test_records_csv_has_the_documented_header(compare_trial, tmp_path):
    runner, _ = compare_trial
    path = tmp_path / "trial.csv"
    write_records(path, runner)
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == IterationRecord.FIELDS
    assert len(rows) == len(runner.records) + 2  # the header, the iterations, the pose after the last move
    assert all(len(r) == len(IterationRecord.FIELDS) for r in rows[1:])
    assert [int(float(r[0])) for r in rows[1:]] == list(range(len(runner.records) + 1))
    col = {name: i for i, name in enumerate(IterationRecord.FIELDS)}
    last = runner.records[-1]
    assert float(rows[-2][col["z_um"]]) == pytest.approx(last.error_um_deg[2])
    assert float(rows[-2][col["q_rz"]]) == pytest.approx(last.pose[5])
    assert float(rows[-2][col["light_level"]]) == last.light_level
    final = runner.summary()
    assert float(rows[-1][col["z_um"]]) == pytest.approx(final["final_error"]["z_um"], abs=1e-12)
    assert float(rows[-1][col["q_rz"]]) == pytest.approx(runner.stage.pose()[5], abs=1e-15)


def test_records_parquet_and_bad_extension(compare_trial, tmp_path):
    runner, _ = compare_trial
    pq = pytest.importorskip("pyarrow.parquet")
    write_records(tmp_path / "trial.parquet", runner)
    table = pq.read_table(tmp_path / "trial.parquet")
    assert tuple(table.column_names) == IterationRecord.FIELDS and table.num_rows == len(runner.saved_records())
    with pytest.raises(UsageError):
        write_records(tmp_path / "trial.json", runner)


def test_record_row_matches_fields(compare_trial):
    runner, _ = compare_trial
    for rec in runner.records[:3]:
        assert len(rec.row()) == len(IterationRecord.FIELDS)


def test_intensity_only_fails_from_heavy_blur():
    """Sec. IV-C: from a very blurred start the intensity-only law does not converge."""
    cfg = scenario_config("paper-compare", method="intensity",
                          start_offset=offsets_from_um_deg([0, 0, 2800, 0, 0, 2]), max_iterations=150)
    runner = ServoRunner(cfg)
    for _ in runner.run():
        pass
    assert runner.done and not runner.converged and runner.z_source == "intensity"
    assert runner.records[0].sigma_px > 100  # it started heavily blurred
    # It says why: the stage's z limit, reached by driving the die away from focus.
    r = runner.stop_reason
    assert r.startswith("stage refused the move: unreachable pose: z = ") and "above upper limit" in r, r
    moved = (runner.records[-1].pose[2] - runner.records[0].pose[2]) / 1e-6
    assert f"over {runner.iteration} iterations z moved {moved:.0f} µm up while G fell by " in r, r
    assert "the law drove the die away from focus" in r and "the die is still out of focus)" in r, r


def test_a_drift_out_of_focus_is_a_divergence_with_its_reason():
    """From the paper-compare start the intensity-only law drifts away from focus, ever faster:
    stopped once z has moved one way by > 100 µm over 100 iterations while G fell by > 20 %,
    not at the iteration limit (it ran to 400 and ended 2.67 mm off before)."""
    runner = ServoRunner(scenario_config("paper-compare", method="intensity"))
    list(runner.run())
    assert not runner.converged and runner.iteration < 400, runner.stop_reason
    assert runner.stop_reason.startswith("diverged: the die is drifting out of focus: over 100 iterations z moved")
    assert " up and G fell by " in runner.stop_reason
    window = runner.records[-100:]
    G = np.array([r.G_per_pixel for r in window])
    assert window[-1].pose[2] - window[0].pose[2] > 100e-6 and G[-10:].mean() < 0.8 * G[:10].mean()


# ----------------------------------------------------------------------------------------
# stepping and live changes
# ----------------------------------------------------------------------------------------

def test_runner_is_steppable():
    runner = ServoRunner(TrialConfig.build(start_offset=NEAR, max_iterations=3, **SMALL))
    assert not runner.done and runner.records == [] and runner.error_image() is None
    assert runner.residual_ratio is None
    poses = []
    for k in range(3):
        rec = runner.step()
        assert isinstance(rec, IterationRecord) and rec.iteration == k and runner.iteration == k + 1
        poses.append(rec.pose)
    assert runner.done and not runner.converged and "max iterations" in runner.stop_reason
    assert runner.step() is None and len(runner.records) == 3
    assert poses[0] != poses[1]  # the stage moved between iterations
    np.testing.assert_allclose(poses[0], np.asarray(runner.config.start), atol=1e-9)
    assert runner.error_image().shape == (240, 320)


@pytest.mark.parametrize("z_um, out_of_focus", [(5.0, False), (2000.0, True)])
def test_iteration_limit_says_what_was_missing(z_um, out_of_focus):
    offset = (20e-6, -10e-6, z_um * 1e-6, 0.0, 0.0, 0.01)
    runner = ServoRunner(TrialConfig.build(start_offset=offset, max_iterations=12, method="intensity", **SMALL))
    list(runner.run())
    reason = runner.stop_reason
    assert reason.startswith("max iterations (12) reached without convergence: not settled on ")
    named = reason.split("not settled on ")[1].split(" (")[0].split(", ")
    assert named == [AXES[i] for i, _ in runner.loop.stop.unsettled] and "rz" in named
    ratio = runner.records[-1].G_per_pixel / runner.loop.gradient.G_desired
    assert f"G at {100 * ratio:.0f} % of G*" in reason if ratio >= 0.1 else f"G at {100 * ratio:.2g} % of G*" in reason
    assert (ratio < 0.5) == out_of_focus == ("still out of focus" in reason)


def test_set_light_is_seen_in_the_records(small_runner):
    r0 = small_runner.step()
    mean0 = float(small_runner.last_image.mean())
    small_runner.set_light(1.5)
    r1 = small_runner.step()
    assert (r0.light_level, r1.light_level) == (1.0, 1.5)
    assert float(small_runner.last_image.mean()) > 1.3 * mean0
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            small_runner.set_light(bad)
    assert small_runner.microscope.light_level == 1.5


def test_light_steps_apply_at_their_iteration():
    runner = ServoRunner(TrialConfig.build(start_offset=NEAR, max_iterations=4, light_steps=((2, 0.7),), **SMALL))
    levels = [rec.light_level for rec in runner.run()]
    assert levels == [1.0, 1.0, 0.7, 0.7]


def test_a_light_step_that_clips_40_percent_of_the_die_still_converges():
    """Light 2 at iteration 8 (the web lab's brightest): 42 % of the die clips at 255. G is
    taken away from the clipping, and where G reaches G* (L_G = 0, e_G / L_G no longer moves
    z) the focus dither samples both sides of the peak until the fit can place it; before,
    the trial stalled 7.5 µm off focus with rx 0.13° off."""
    runner = ServoRunner(scenario_config("paper-light", light_steps=((8, 2.0),)))
    list(runner.run())
    assert runner.converged, runner.stop_reason
    err = runner.summary()["final_error"]
    assert abs(err["z_um"]) < 0.4 and abs(err["rx_deg"]) < 0.054 and abs(err["ry_deg"]) < 0.072


def test_an_off_home_target_with_little_noise_keeps_the_tilt():
    """Target at x 1.5, y 0.5 mm, sensor noise 0.3: under heavy blur the tilt estimate is
    model error, not noise, and a gate on noise alone drove rx, ry to the stage's limit; held
    to the fit's misfit too, the trial converges."""
    cfg = scenario_config("paper-compare", desired=(1.5e-3, 0.5e-3, 0.0, 0.0, 0.0, 0.0), noise=0.3)
    _assert_within_paper_ivb(_converged_run(cfg).summary()["final_error"])


def test_a_target_3_mm_off_home_converges():
    """Target at x 3, y 1 mm: about the pivot, now 3 mm from the view centre, a tilt moves the
    viewed point in depth. With the focus-peak fit on the stage's z the tilt wobble moved the
    peak under it and grew into a 0.6-1.6 deg oscillation (400 iterations, no convergence)."""
    runner = _converged_run(scenario_config("paper-compare", desired=(3e-3, 1e-3, 0.0, 0.0, 0.0, 0.0)))
    err = runner.summary()["final_error"]
    assert abs(err["rx_deg"]) < 0.027 and abs(err["ry_deg"]) < 0.036
    assert abs(runner.microscope.view_centre_depth(runner.stage.pose()) - runner.microscope.focus_depth_m) < 0.2e-6


def test_a_far_start_near_the_die_corner_keeps_rz():
    """paper-6dof start (1.1 mm, 2 deg off) to a target at (-3, -1) mm, 0.35 and 0.25 mm from two
    die edges: under heavy blur the rz estimate was model error (-25 to -38 deg against a true
    2 deg) and, gated on noise alone, ran rz to the stage's 20 deg limit."""
    runner = _converged_run(scenario_config("paper-6dof", desired=(-3e-3, -1e-3, 0.0, 0.0, 0.0, 0.0)))
    assert abs(runner.summary()["final_error"]["rz_deg"]) < 0.003


def test_a_far_perspective_centre_stops_on_the_dithered_estimates_own_scatter():
    """m = 9 px/mm, d = 0.3 m, seed 1: with a noise-only stop threshold the x, y, rz means,
    scattered by the focus dither, stayed just above it and the trial ran to the limit."""
    cfg = scenario_config("paper-6dof", seed=1, defocus_px_per_m=9e3, projection_distance_m=0.3).updated(
                  max_iterations=200)
    _assert_within_paper_ivb(_converged_run(cfg).summary()["final_error"])


@pytest.mark.parametrize("m_px_per_m", [3e3, 10e3])
def test_a_trial_that_settles_with_held_axes_is_not_converged_and_says_which(m_px_per_m):
    """At a 0.6 m perspective centre the image does not resolve the tilt (without the focus
    wobble): the trial settles in good time, but ``converged`` is false, the reason names the
    held axes and the summary lists them with their true errors."""
    cfg = scenario_config("paper-6dof", defocus_px_per_m=m_px_per_m, projection_distance_m=0.6).updated(
        max_iterations=150
    )
    runner = ServoRunner(cfg)
    list(runner.run())
    assert not runner.converged and runner.iteration < 100
    assert runner.stop_reason.startswith("settled, not converged: rx, ry not resolved by the image")
    summary = runner.summary()
    assert summary["converged"] is False and set(summary["held_axes"]) == {"rx_deg", "ry_deg"}
    assert summary["held_axes"]["rx_deg"] == summary["final_error"]["rx_deg"]


def test_a_converged_trial_holds_no_axis():
    runner = _converged_run(scenario_config("paper-compare", max_iterations=150))
    assert runner.summary()["held_axes"] == {} and runner.stop_reason.startswith("converged:")


def test_focus_height_follows_the_viewed_point_not_the_stage_z():
    runner = ServoRunner(TrialConfig.build(desired=(3e-3, 1e-3, 0.0, 0.0, 0.0, 0.0), max_iterations=1, **SMALL))
    q0 = runner.desired_pose
    depth0 = runner.microscope.view_centre_depth(q0)
    assert runner.loop.focus_height(q0) == pytest.approx(q0[2], abs=1e-12)
    for dq in ((0, 0, 2e-6, 0, 0, 0), (0, 0, 0, 0, 1e-3, 0), (0, 0, 0, -1e-3, 0, 0), (0, 0, 1e-6, 5e-4, -5e-4, 1e-3)):
        q = q0 + np.array(dq)
        lift = runner.loop.focus_height(q) - q0[2]
        # the stage looks up the optical axis: a lift of the viewed point is a shorter depth. The
        # two differ at second order (lever x angle^2, lateral shift x slope: ~1 nm at 1 mrad).
        assert lift == pytest.approx(depth0 - runner.microscope.view_centre_depth(q), abs=3e-9)
    # 1 mrad of ry about a pivot 3 mm away lifts the viewed point ~3 um, with q_z unchanged
    assert abs(runner.loop.focus_height(q0 + np.array([0, 0, 0, 0, 1e-3, 0])) - q0[2]) > 2e-6


def test_set_gains_reaches_the_law(small_runner):
    g = Gains(lam=5.0)
    small_runner.set_gains(g)
    assert small_runner.loop.law.gains is g and small_runner.gains is g


def test_set_desired_unreachable_leaves_the_trial_intact(small_runner):
    small_runner.step()
    before = dict(pose=small_runner.stage.pose(), desired=small_runner.desired_pose.copy(),
                  image=small_runner.desired_image.copy(), T=small_runner.T_cD_desired.copy(),
                  photometric=small_runner.loop.photometric, n=len(small_runner.records))
    with pytest.raises(UnreachablePose):
        small_runner.set_desired(np.array([0.0, 0.0, 5e-3, 0.0, 0.0, 0.0]))  # z travel is +-3 mm
    np.testing.assert_array_equal(small_runner.stage.pose(), before["pose"])
    np.testing.assert_array_equal(small_runner.desired_pose, before["desired"])
    np.testing.assert_array_equal(small_runner.desired_image, before["image"])
    np.testing.assert_array_equal(small_runner.T_cD_desired, before["T"])
    assert small_runner.loop.photometric is before["photometric"]
    assert not small_runner.done
    rec = small_runner.step()
    assert rec is not None and rec.iteration == before["n"] and len(small_runner.records) == before["n"] + 1


def test_set_desired_teaches_a_new_pose_and_comes_back(small_runner):
    small_runner.step()
    here = small_runner.stage.pose()
    new = np.array([10e-6, 0.0, 0.0, 0.0, 0.0, 0.0])
    small_runner.set_desired(new)
    np.testing.assert_allclose(small_runner.desired_pose, new, atol=1e-9)
    np.testing.assert_array_equal(small_runner.stage.pose(), here)
    np.testing.assert_allclose(small_runner.pose_error()[0], (here[0] - new[0]) * 1e6, atol=1e-3)


def test_set_desired_hands_over_the_new_desired_image_before_its_teaching_ends(small_runner):
    """A user interface shows the new I* as soon as it is grabbed (issue 19's latency)."""
    small_runner.step()
    old_reference = small_runner.loop.reference
    seen = []
    small_runner.set_desired(
        np.array([-10e-6, 0.0, 0.0, 0.0, 0.0, 0.0]),
        lambda image: seen.append((image, small_runner.loop.reference, small_runner.stage.pose())),
    )
    [(image, reference_then, pose_then)] = seen
    assert image is small_runner.desired_image and reference_then is old_reference
    np.testing.assert_allclose(pose_then, small_runner.desired_pose, atol=1e-12)  # grabbed at the target


def test_unreachable_start_is_refused():
    with pytest.raises(UnreachablePose):
        ServoRunner(TrialConfig.build(start_offset=(0.0, 0.0, 3.5e-3, 0.0, 0.0, 0.0), **SMALL))


def test_unusable_poses_are_refused_and_leave_the_trial_intact(small_runner):
    r = small_runner
    before = (r.config, r.stage.pose().copy(), r.desired_pose.copy())
    slanted = np.array([0.0, 0.0, 0.0, 0.0, np.deg2rad(8.0), 0.0])  # 320x240, 1.6 mm wide: 4.5 px
    assert "blur by" in r.pose_problem(slanted) and r.pose_problem(slanted, "start") == ""
    assert "field of view" in r.pose_problem(np.array([0.0, 2.0e-3, 0, 0, 0, 0]), "start")
    with pytest.raises(UnreachablePose, match="at most 4 px"):
        r.set_desired(slanted)
    # without the defocus term in L_I a law takes tilts up to 1.5 px only (ry 3°: 1.7 px)
    tilted = np.array([0.0, 0.0, 0.0, 0.0, np.deg2rad(3.0), 0.0])
    assert r.pose_problem(tilted) == ""
    for other in (r.config.updated(method="intensity"), r.config.updated(defocus_aware=False)):
        assert "at most 1.5 px" in pose_problem(r.stage, r.loop.calibration, other.law, tilted)
    with pytest.raises(UnreachablePose, match="field of view"):
        r.reset(r.config.updated(start_offset=(0.0, 2.0e-3, 0.0, 0.0, 0.0, 0.0)))
    assert r.config == before[0] and np.array_equal(r.stage.pose(), before[1])
    assert np.array_equal(r.desired_pose, before[2])
    # the limit is in px of blur: a deeper depth of field accepts the same tilt
    assert pose_problem(r.stage, replace(r.loop.calibration, m_px_per_m=20e3), r.config.law, slanted) == ""


@pytest.mark.parametrize("desired_deg", [(1.0, 0.0), (0.0, -1.3)])
def test_a_tilted_target_is_reached_by_handing_z_to_intensity(desired_deg):
    """A target tilted by 1° (0.86 px of blur at the view's corners) has only a band in focus:
    G peaks where the most textured band is sharpest, and z by the focus peak stalled ~5 µm off.
    Near it the hybrid hands z (and the other axes) to the 6-DoF intensity law."""
    desired = (0.0, 0.0, 0.0, np.deg2rad(desired_deg[0]), np.deg2rad(desired_deg[1]), 0.0)
    runner = ServoRunner(scenario_config("paper-compare", desired=desired))
    assert runner.target_blur_px > 0.5
    list(runner.run())
    assert runner.converged, runner.stop_reason
    assert runner.loop.handover.handed_over and runner.z_source == "intensity"
    err = runner.summary()["final_error"]
    assert abs(err["z_um"]) < 0.2 and abs(err["x_um"]) < 0.2 and abs(err["y_um"]) < 0.2
    assert abs(err["rx_deg"]) < 0.027 and abs(err["ry_deg"]) < 0.036 and abs(err["rz_deg"]) < 0.003


@pytest.mark.parametrize("scenario, desired_deg", [("paper-6dof", (0.0, 1.2)), ("paper-compare", (1.5, 0.0))])
def test_a_tilted_target_is_reached_through_its_blur(scenario, desired_deg):
    """Near a tilted target L_I carries the change of each pixel's blur (the defocus term),
    built from frames other than I*'s. Without the term the ry 1.2° target ended 0.42 µm off
    in z and 0.024° in rx; with the Laplacian from I*'s own frames the rx 1.5° one stalled at
    z 0.19 µm, rx -0.028° (seed 0, both measured)."""
    desired = (0.0, 0.0, 0.0, np.deg2rad(desired_deg[0]), np.deg2rad(desired_deg[1]), 0.0)
    runner = ServoRunner(scenario_config(scenario, desired=desired))
    list(runner.run())
    assert runner.converged, runner.stop_reason
    err = runner.summary()["final_error"]
    assert abs(err["z_um"]) < 0.03, err
    assert max(abs(err["rx_deg"]), abs(err["ry_deg"])) < 0.003 and abs(err["rz_deg"]) < 0.003, err


def test_a_target_3_mm_off_the_pivot_is_not_shaken_by_the_focus_dither():
    """From the paper-compare start to (-3, 1) mm (seed 1) the ry estimate alternated ±0.17°
    with the focus dither (true ry ±0.07°) and the trial ran to the iteration limit, 4.6 µm
    off: L_I's vz column took out only part of the dither's image change. With the measured z
    response it converges (measured: 69 iterations)."""
    desired = (-3e-3, 1e-3, 0.0, 0.0, 0.0, 0.0)
    runner = ServoRunner(scenario_config("paper-compare", desired=desired, seed=1))
    assert runner.loop.photometric.z_response_Lte is not None
    list(runner.run())
    assert runner.converged, runner.stop_reason
    assert runner.iteration < 150
    err = runner.summary()["final_error"]
    assert abs(err["rx_deg"]) < 0.027 and abs(err["ry_deg"]) < 0.036, err


def test_scale_slope_of_G_matches_a_finite_difference_of_noiseless_renders():
    """s = d ln G / dz (the image scale's share, FocusPeak's tilt of the G peak), measured at
    teaching from noisy frames 12.8 µm above and below focus, against a 1 µm central
    difference of G over noiseless, unquantised renders. G is light-compensated, as the fit
    takes it: the scale also moves the view's mean grey, so s is about -1.4/Z, not -2/Z."""
    runner = ServoRunner(TrialConfig.build(seed=0))
    m = runner.microscope
    q = np.asarray(runner.desired_pose, float)
    grey = m._electrons_per_albedo() * m.config.sensor.grey_per_e
    G = [runner.loop.gradient.energy(grey * m.defocused_albedo(m.die_in_camera(q + dz * np.eye(6)[2])))
         for dz in (1e-6, -1e-6)]
    truth = (G[0] - G[1]) / (2e-6 * 0.5 * (G[0] + G[1]))
    Z = m.config.optics.projection_distance_m
    assert -1.6 / Z < truth < -1.2 / Z
    assert runner.loop.peak.scale_slope_per_m == pytest.approx(truth, rel=0.4)


def test_coarse_registration_drives_a_shift_the_blurred_law_misreads():
    """From (0, -940, 1440) µm (a pure translation, 188 px of y shift under ~80 px of blur) the
    law's linear estimate of y was 21 µm and it drove x at 5 mm/s until the die left the view.
    The coarse registration drives y instead, hands over, and the trial converges."""
    runner = ServoRunner(TrialConfig.build(start_offset=(0.0, -940e-6, 1440e-6, 0.0, 0.0, 0.0), max_iterations=150))
    first = runner.step()
    assert abs(first.v[1]) > 4e-3 and abs(first.v[0]) < 1e-3  # y near the 5 mm/s limit; x was driven at it
    assert runner.xy_source == "coarse registration"
    list(runner.run())
    assert runner.loop.coarse.done and runner.converged, runner.stop_reason
    assert runner.xy_source == "intensity"
    err = runner.summary()["final_error"]
    assert abs(err["y_um"]) < 0.2 and abs(err["z_um"]) < 0.2, err


def test_no_z_response_where_the_stage_cannot_step_about_the_target(small_runner):
    """At z = 3 mm, the stage's upper limit, there is no room above the target to measure the
    response: the law falls back on L_I's vz column."""
    r = small_runner
    here = r.stage.pose()
    assert z_step_frames(r.loop.camera, r.stage, r.desired_pose, 12.8e-6, 2) is not None
    assert z_step_frames(r.loop.camera, r.stage, np.array([0.0, 0.0, 3e-3, 0.0, 0.0, 0.0]), 12.8e-6, 2) is None
    r.stage.move_to(here)


# ----------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs", [
    dict(method="newton"),
    dict(start_offset=(0.0, math.nan, 0.0, 0.0, 0.0, 0.0)),
    dict(start_offset=(0.0, 0.0, math.inf, 0.0, 0.0, 0.0)),
    dict(start_offset=(0.0,) * 5),
    dict(desired=(0.0,) * 7),
    dict(desired=(math.nan,) * 6),
    dict(noise=-0.1),
    dict(noise=math.nan),
    dict(light_level=0.0),
    dict(light_level=math.inf),
    dict(light_steps=((3, 0.0),)),
    dict(light_steps=((-1, 1.0),)),
    dict(max_iterations=0),
    dict(width_px=32),
    dict(height_px=10),
    dict(defocus_px_per_m=0.0),
    dict(defocus_px_per_m=math.nan),
    dict(projection_distance_m=0.01),
    dict(projection_distance_m=11.0),
    dict(projection_distance_m=math.inf),
], ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_trial_config_validation(kwargs):
    with pytest.raises(ValueError):
        TrialConfig.build(**kwargs)


@pytest.mark.parametrize("kwargs", [dict(refine_iterations=-1), dict(refine_gain=0.0), dict(refine_gain=1.5),
                                    dict(dither_px=0.0), dict(dither_px=0.3), dict(dither_px=math.nan),
                                    dict(drift_window=5), dict(drift_G_drop=0.0), dict(drift_G_drop=1.0),
                                    dict(drift_min_um=-1.0), dict(drift_min_um=math.nan),
                                    dict(residual_ratio=1.0), dict(residual_ratio=math.inf)])
def test_stop_rule_validation(kwargs):
    from core.servo.stop import StopRule

    with pytest.raises(ValueError):
        StopRule(**kwargs)


def test_the_wide_focus_dither_needs_the_refinement_phase():
    """0.128 px of dither while a refinement phase averages its image scaling; without one the
    runner keeps the dither at 0.016 px (0.4 µm at the default m)."""
    from dataclasses import replace

    from core.servo.stop import StopRule

    assert StopRule().focus_dither_px == 0.128
    assert StopRule(refine_iterations=0).focus_dither_px == 0.016
    assert StopRule(refine_iterations=0, dither_px=0.01).focus_dither_px == 0.01
    cfg = scenario_config("paper-compare", max_iterations=1)
    assert ServoRunner(cfg).loop.peak.dither_m == pytest.approx(3.2e-6)
    unrefined = cfg.updated(stop=replace(cfg.stop, refine_iterations=0))
    assert ServoRunner(unrefined).loop.peak.dither_m == pytest.approx(0.4e-6)


def test_trial_config_start_is_desired_plus_offset():
    cfg = TrialConfig.build(desired=(1e-3, 0, 0, 0, 0, 0), start_offset=(1e-6, 2e-6, 3e-6, 0, 0, 0.01))
    np.testing.assert_allclose(cfg.start, [1.001e-3, 2e-6, 3e-6, 0, 0, 0.01])
    assert scenario_config("paper-light").light_steps == ((8, 1.5),)
    with pytest.raises(ValueError):
        scenario_config("nope")


def test_hybrid_converges_to_an_off_home_target_from_the_wrong_focus_side_prior():
    """Target 1.5 mm up (the focus is set there, as in the paper), start 1 mm below it: the
    start is below focus although the stage is above its mid-travel, so the side prior is
    wrong and the focus-side tracker must flip it."""
    from core.studies.scenarios import offsets_from_um_deg, scenario_config
    from core.trial import ServoRunner

    runner = ServoRunner(scenario_config("paper-compare", desired=offsets_from_um_deg((0, 0, 1500, 0, 0, 0)),
                                         start_offset=offsets_from_um_deg((0, 0, -1000, 0, 0, 2))))
    assert runner.loop.side.side == 1.0  # the prior: stage z >= 0 means above focus
    list(runner.run())
    summary = runner.summary()
    assert summary["converged"], summary["stop_reason"]
    assert runner.loop.side.flips >= 1
    err = summary["final_error"]
    assert abs(err["z_um"]) < 0.5 and abs(err["x_um"]) < 0.1 and abs(err["y_um"]) < 0.1
    assert abs(err["rz_deg"]) < 0.003


def test_hybrid_converges_with_a_deeper_depth_of_field():
    """m = 20 px/mm (twice the depth of field of the default): the z stop rule is set in blur
    pixels and the focus-peak dither in blur pixels up to its 3.2 µm cap, so the hybrid still
    converges, within the paper's 0.17 µm x 2."""
    runner = ServoRunner(scenario_config("paper-compare", defocus_px_per_m=20e3))
    assert runner.microscope.config.optics.defocus_px_per_m == 20e3
    assert runner.loop.peak.dither_m == pytest.approx(3.2e-6)  # the cap: 0.128 px would be 6.4 µm
    list(runner.run())
    summary = runner.summary()
    assert summary["converged"], summary["stop_reason"]
    err = summary["final_error"]
    assert abs(err["z_um"]) < 0.34 and abs(err["x_um"]) < 0.1 and abs(err["y_um"]) < 0.1
    assert abs(err["rx_deg"]) < 0.027 and abs(err["ry_deg"]) < 0.036 and abs(err["rz_deg"]) < 0.003


def test_hybrid_settles_with_a_far_perspective_centre():
    """Perspective centre 0.6 m above the focal plane, m = 6.5 px/mm. The image resolves rx, ry
    to ~0.06° only (above the law's 0.05° gate): the trial settles with them held (so it is
    not "converged"), the focus-peak samples' alignment test skips them, and the dither's cap
    scales with the distance (19.2 µm keeps the same 1e-5-scale image change as 3.2 µm at 0.1 m)."""
    config = scenario_config("paper-compare", defocus_px_per_m=6.5e3, projection_distance_m=0.6)
    runner = ServoRunner(config)
    assert runner.microscope.config.optics.projection_distance_m == 0.6
    assert runner.loop.peak.dither_m == pytest.approx(19.2e-6)  # 0.128 px would be 19.7 µm
    list(runner.run())
    summary = runner.summary()
    assert summary["stop_reason"].startswith("settled, not converged: rx, ry"), summary["stop_reason"]
    assert not summary["converged"] and set(summary["held_axes"]) == {"rx_deg", "ry_deg"}
    err = summary["final_error"]
    assert abs(err["z_um"]) < 0.3 and abs(err["x_um"]) < 0.1 and abs(err["y_um"]) < 0.1


def test_a_new_projection_distance_gives_a_new_microscope_on_the_same_die(small_runner):
    die = small_runner.microscope.die
    small_runner.reset(small_runner.config.updated(projection_distance_m=0.3))
    m = small_runner.microscope
    assert m.die is die and m.config.optics.projection_distance_m == 0.3
    assert m.focus_depth_m == pytest.approx(0.3) and small_runner.loop.calibration.intrinsics.depth_m == pytest.approx(0.3)
    assert small_runner.loop.peak.dither_m == pytest.approx(min(0.128 / 40e3, 9.6e-6))
    assert small_runner.step() is not None


def test_focus_samples_need_alignment_only_on_the_axes_the_image_resolves():
    deg = math.pi / 180
    none, rx = np.zeros(6, bool), np.array([False, False, False, True, False, False])
    tilt = np.array([0.0, 0.0, 0.0, 0.02 * deg, 0.0, 0.0])
    assert not aligned(tilt, none)  # a resolved 0.02° tilt would bias G
    assert aligned(tilt, rx)  # rx is below the image's resolution: not judged
    assert not aligned(tilt + np.array([2e-6, 0, 0, 0, 0, 0]), rx)
    assert aligned(np.array([0.0, 0.0, 5e-3, 0.0, 0.0, 0.0]), none)  # z is G's, not intensity's
    assert aligned(np.array([0.5e-6, -0.5e-6, 0.0, 0.005 * deg, 0.0, -0.005 * deg]), none)
    assert aligned(tilt, none, tilt_rad=0.028 * deg)  # within a wider tilt tolerance
    assert not aligned(np.array([0, 0, 0, 0, 0, 0.02 * deg]), none, tilt_rad=0.028 * deg)  # rz keeps 0.01°


def test_the_tilt_tolerance_keeps_the_depth_spread_to_a_quarter_of_the_dither(small_runner):
    """theta h = dither / 4 at the tolerance, h the view's larger half extent (0.8 mm at
    320 x 240): 0.057° for the 3.2 µm dither at 40 px/mm and at 10 px/mm (capped at 3.2e-5 of
    the 0.1 m projection distance), three times that at 0.3 m; never below 0.01°."""
    from dataclasses import replace

    o = small_runner.microscope.config.optics
    h = 0.5 * max(o.width_px, o.height_px) * o.pixel_m
    theta = small_runner.loop.drive.tilt_tolerance_rad
    assert theta * h == pytest.approx(0.25 * small_runner.loop.peak.dither_m)
    assert theta == pytest.approx(0.057 * math.pi / 180, rel=0.01)
    small_runner.reset(small_runner.config.updated(defocus_px_per_m=10e3))
    assert small_runner.loop.drive.tilt_tolerance_rad == pytest.approx(theta)
    small_runner.reset(small_runner.config.updated(projection_distance_m=0.3))
    assert small_runner.loop.drive.tilt_tolerance_rad == pytest.approx(3 * theta)
    unrefined = small_runner.config.updated(defocus_px_per_m=40e3, projection_distance_m=0.1,
                        stop=replace(small_runner.config.stop, refine_iterations=0))
    small_runner.reset(unrefined)  # the narrow dither, 0.4 µm, would give 0.0072°: below the floor
    assert small_runner.loop.drive.tilt_tolerance_rad == pytest.approx(0.01 * math.pi / 180)


def _final_tilt_and_z(config) -> tuple[float, float, ServoRunner]:
    """(hypot(rx, ry) in degrees, |z| in µm) of a converged trial's final error."""
    runner = ServoRunner(config)
    list(runner.run())
    assert runner.converged, runner.stop_reason
    err = runner.summary()["final_error"]
    return math.hypot(err["rx_deg"], err["ry_deg"]), abs(err["z_um"]), runner


def test_refinement_phase_lowers_the_gain_and_averages_the_noise():
    """After the stop rule first passes, the runner servos ``refine_iterations`` more at
    ``refine_gain`` x lam; over five noise seeds that leaves a smaller tilt and z error than
    stopping at once (over seeds 0-9: medians 0.0016° / 0.0018° against 0.0056° / 0.0060° in
    rx / ry, 0.0095 µm against 0.081 µm in z; where a single trial stops in the residual
    wobble varies, so three seeds were too few)."""
    from dataclasses import replace

    refined, unrefined = [], []
    for seed in range(5):
        cfg = scenario_config("paper-6dof", seed=seed)
        tilt, z, runner = _final_tilt_and_z(cfg)
        assert runner.refining_since is not None
        assert runner.iteration - runner.refining_since >= cfg.stop.refine_iterations
        assert runner.loop.law.gains.lam == pytest.approx(cfg.gains.lam * cfg.stop.refine_gain)
        refined.append((tilt, z))
        tilt0, z0, runner0 = _final_tilt_and_z(cfg.updated(stop=replace(cfg.stop, refine_iterations=0)))
        assert runner0.refining_since is None and runner0.loop.law.gains.lam == cfg.gains.lam
        assert runner0.iteration < runner.iteration
        unrefined.append((tilt0, z0))
    (tilt, z), (tilt0, z0) = np.mean(refined, axis=0), np.mean(unrefined, axis=0)
    assert tilt < 0.75 * tilt0 and z < 0.5 * z0, (refined, unrefined)


def test_features_on_the_second_core_change_nothing(compare_trial):
    """The focus-peak fit and e_I, L^T e run on a worker thread: the trial must be the same,
    record for record, as with every call made serially."""
    _, threaded = compare_trial
    serial = list(ServoRunner(scenario_config("paper-compare"), one_core=True).run())
    assert len(serial) == len(threaded)
    for a, b in zip(serial, threaded):
        assert (a.v, a.error_um_deg, a.eI_per_pixel, a.G_per_pixel) == (b.v, b.error_um_deg, b.eI_per_pixel, b.G_per_pixel)


def test_the_intensity_error_is_against_the_reference_of_its_own_iteration():
    """e_I is computed speculatively before G's sigma may rebuild the defocus-aware reference;
    after a rebuild it must be recomputed, so every record's e_I is against the reference the
    iteration ended with."""
    runner = ServoRunner(scenario_config("paper-compare", max_iterations=20))
    rebuilds = 0
    while not runner.done:
        version = runner.loop.photometric.reference_version
        rec = runner.step()
        rebuilds += runner.loop.photometric.reference_version != version
        e = runner.loop.photometric.error(runner.last_image)
        assert rec.eI_per_pixel == pytest.approx(float(e @ e) / e.size, rel=1e-6)
    assert rebuilds >= 5  # the approach from 2 mm defocus rebuilds the reference often


def test_noiseless_images_converge_instead_of_tripping_the_divergence_test():
    """With the sensor noise off, e_I^2 falls to the quantisation's ~0.2 grey^2 and the focus
    dither alone triples it; the divergence test's floor (1 grey^2) must not call that diverging,
    and steps below the stage resolution must accumulate so the last µrad of rz is servoed."""
    runner = ServoRunner(TrialConfig.build(start_offset=NEAR, noise=0.0, max_iterations=150))
    list(runner.run())
    assert runner.converged, runner.stop_reason
    floorless = ServoRunner(scenario_config("paper-compare", noise=0.0, max_iterations=80,
                                            stop=replace(StopRule(), divergence_floor_grey2=0.0)))
    list(floorless.run())
    assert floorless.stop_reason.startswith("diverged: the intensity error grew")


def test_sub_resolution_steps_accumulate_in_the_setpoint(small_runner):
    """A rate whose step is below the 1 µrad resolution still moves the stage after a few
    iterations: the next setpoint starts from the unrounded one while the stage sits on it."""
    r = small_runner
    res = np.asarray(r.stage.limits.resolution)
    q0 = r.stage.pose()
    r.loop.setpoint.last = None
    for _ in range(4):
        base = r.loop.setpoint.base(r.stage.pose())
        r.loop.setpoint.last = base + np.array([0, 0, 0, 0, 0, 0.3 * res[5]])
        r.stage.move_to(r.loop.setpoint.last)
    assert r.stage.pose()[5] - q0[5] == pytest.approx(res[5], abs=1e-12)  # 1.2 µrad → one step
    r.stage.move_to(q0 + np.array([5 * res[0], 0, 0, 0, 0, 0]))  # moved by something else
    assert np.array_equal(r.loop.setpoint.base(r.stage.pose()), r.stage.pose())


@pytest.mark.parametrize("compensated", [True, False])
def test_a_biased_fixed_point_is_not_called_converged(compensated):
    """A light step with the raw error of eq. 6 moves the law's fixed point off the target: the
    residual then stays above the sensor noise, and the trial must say so, not converge."""
    runner = ServoRunner(scenario_config("paper-light", light_steps=((8, 0.95),), light_compensation=compensated))
    list(runner.run())
    if compensated:
        assert runner.converged and 0.8 < runner.residual_ratio < 1.1
    else:
        assert not runner.converged and runner.stop_reason.startswith("stalled: the steps settled")
        ratio = runner.loop._residual_ratio(runner.records[-1].eI_per_pixel)
        assert f"{ratio:.1f}x what the sensor noise explains" in runner.stop_reason and ratio > 1.25


# ----------------------------------------------------------------------------------------
# the focus wobble: tilt from the dithered blur
# ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def far_runner():
    """A runner at a 0.6 m perspective centre, where the image scale barely shows a tilt."""
    return ServoRunner(TrialConfig.build(projection_distance_m=0.6, seed=3, focus_wobble=True))


@pytest.mark.parametrize("dz_um, rx_deg", [(3.2, 0.02), (-3.2, 0.02), (3.2, -0.05), (-3.2, -0.05)])
def test_the_focus_wobble_term_reads_a_tilt_the_image_scale_does_not(far_runner, dz_um, rx_deg):
    """The least-squares tilt from frames of a die 3.2 µm off focus and tilted: with the
    wobble term (L = L_I + offset B, e less the offset's own blur) within 20 % of the truth
    and ry within 0.002 deg of 0; from L_I alone far off."""
    r = far_runner
    p = r.loop.photometric
    q = np.asarray(r.desired_pose, float) + np.array([0, 0, dz_um * 1e-6, np.deg2rad(rx_deg), 0, 0])
    image = np.mean(r.microscope.render_frames(q, 4), axis=0).astype(np.float32)
    e = p.error(image)
    LtL, Lte = p.normal_equations(image, e)
    Bte = p.wobble_Lte(e)
    assert Bte is not None
    tilt = {}
    for name, (H, g) in {"L_I": (LtL, Lte), "wobble": p.wobble_normal_equations(LtL, Lte, Bte, -dz_um * 1e-6)}.items():
        tilt[name] = np.rad2deg(np.linalg.solve(H, -g)[3:5])
    assert tilt["wobble"][0] == pytest.approx(rx_deg, rel=0.2) and abs(tilt["wobble"][1]) < 0.002, tilt
    assert abs(tilt["L_I"][0] - rx_deg) > 0.5 * abs(rx_deg) or abs(tilt["L_I"][1]) > 0.01, tilt


@pytest.mark.parametrize("m_px_per_m", [40e3, 10e3])
def test_paper_6dof_resolves_the_tilt_at_a_far_perspective_centre(m_px_per_m):
    """At 0.6 m the image scale alone leaves rx at the start's 0.1 deg (the law holds it; the
    test above); with the focus wobble the trial converges within a fifth of the paper's tilt
    bounds."""
    runner = ServoRunner(scenario_config("paper-6dof", projection_distance_m=0.6, defocus_px_per_m=m_px_per_m,
                                         focus_wobble=True))
    list(runner.run())
    assert runner.converged, runner.stop_reason
    err = runner.summary()["final_error"]
    assert abs(err["rx_deg"]) < 0.0054 and abs(err["ry_deg"]) < 0.0072 and abs(err["z_um"]) < 0.2, err


def test_the_residual_ratio_shown_is_the_one_the_stop_rule_judges():
    """With StopRule.measured_noise the residual test judges e_I less what a pose change explains;
    the loop's residual_ratio (the status line's, the unconverged message's) reports that one."""
    runs = {}
    for on in (False, True):
        r = ServoRunner(TrialConfig.build(start_offset=NEAR, max_iterations=30, measured_noise=on, **SMALL))
        for _ in range(30):
            r.step()
        loop = r.loop
        full = loop._residual_ratio(loop.records[-1].eI_per_pixel)
        runs[on] = (loop.residual_ratio, full)
    shown_off, full_off = runs[False]
    shown_on, full_on = runs[True]
    assert shown_off == full_off  # off: as before
    assert shown_on is not None and shown_on < full_on  # on: the part no pose change explains
