"""Tests for core.studies.calibrate: m of eq. 15 and the focus recovered from simulated z-stacks
written to disk (320x240 frames, 61 a stack, data-sheet sensor noise, and one at the default
659x494), the CSV and video paths, and the refusals of bad stacks.

Tolerances: m within 5 % of the simulator's ``Optics.defocus_px_per_m``, focus within one z
step of the simulator's z = 0 (measured: m 0.7-1.6 % high at 320x240, within 0.4 % at
659x494; focus within 0.5 µm).
"""

from __future__ import annotations

import csv
import math
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.studies import calibrate as C

M_TOLERANCE = 0.05
SETTINGS = settings(derandomize=True, deadline=None, max_examples=60)

# (m in px/mm, z step in µm, half range in mm, grid offset in µm so no frame sits at focus, seed,
# sensor noise scale): 0.4 px of blur a step, out to 12 px. At 3x the data sheet's noise the
# noise floor leaves ~18 frames to the fit (measured: m 1.6 % high).
STACKS = {"m40": (40.0, 10.0, 0.3, 3.0, 0, 1.0), "m20": (20.0, 20.0, 0.6, -7.0, 1, 1.0),
          "m40-noisy": (40.0, 10.0, 0.3, -4.0, 2, 3.0)}


def write_stack(folder: Path, m_px_per_mm: float, step_um: float, half_mm: float, offset_um: float, seed: int,
                noise: float) -> list[Path]:
    offset = offset_um * 1e-6
    return C.write_simulated_zstack(folder, -half_mm * 1e-3 + offset, half_mm * 1e-3 + offset, step_um * 1e-6,
                                    m_px_per_mm * 1e3, noise=noise, seed=seed)


@pytest.fixture(scope="module")
def stacks(tmp_path_factory) -> dict[str, Path]:
    out = {}
    for name, spec in STACKS.items():
        folder = tmp_path_factory.mktemp(name)
        write_stack(folder, *spec)
        out[name] = folder
    return out


@pytest.fixture(scope="module")
def results(stacks) -> dict[str, C.Calibration]:
    return {name: C.calibrate_path(folder) for name, folder in stacks.items()}


def m_matches(result: C.Calibration, m_px_per_mm: float) -> bool:
    return abs(result.m_px_per_mm / m_px_per_mm - 1.0) <= M_TOLERANCE


def refusal(call) -> str:
    """The message of the ValueError ``call`` raises, checked to be one line."""
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert message and "\n" not in message, message
    return message


@pytest.mark.parametrize("name", list(STACKS))
def test_the_simulators_m_and_focus_are_recovered(results, name):
    m, step_um, *_ = STACKS[name]
    r = results[name]
    assert m_matches(r, m), r.m_px_per_mm
    assert abs(r.focus_z_m) <= step_um * 1e-6, r.focus_z_m
    assert abs(r.peak_z_m) <= step_um * 1e-6, r.peak_z_m
    assert r.residual_px < 0.1
    # Frames on both sides of the peak, none at it, and their sigma is eq. 15's.
    top = r.reference_index
    assert r.used[:top].sum() >= 5 and r.used[top + 1 :].sum() >= 5 and not r.used[top]
    expected = m * 1e3 * np.abs(r.z_m[r.used])
    assert np.allclose(r.sigma_px[r.used], expected, rtol=0.05, atol=0.3)
    assert np.isfinite(r.model_m_px_per_m) and np.all(np.isfinite(r.model_sigma_px[r.used]))


def test_the_default_view_is_calibrated(tmp_path):
    """659x494, the paper's 40 µm grid (focus half-way between two frames) over +-1.2 mm: 1.6 px
    of blur a step, 24 frames fitted. Measured: m 0.2 % high, focus 0.05 µm (the controller's
    DefocusModel reads m 8.6 % low there: its mirror extension misses the strong features by
    the view's edge)."""
    C.write_simulated_zstack(tmp_path, -1.22e-3, 1.18e-3, 40e-6, 40e3, noise=1.0, seed=0, width_px=659, height_px=494)
    r = C.calibrate_path(tmp_path)
    assert m_matches(r, 40.0), r.m_px_per_mm
    assert abs(r.focus_z_m) <= 40e-6, r.focus_z_m


def test_a_wrong_m_is_told_apart(results):
    """The tolerance can fail: each stack's m is far outside the other's."""
    assert not m_matches(results["m40"], STACKS["m20"][0])
    assert not m_matches(results["m40"], 0.94 * STACKS["m40"][0]) and not m_matches(results["m40"], 1.06 * STACKS["m40"][0])
    assert not m_matches(results["m20"], STACKS["m40"][0])
    ratio = results["m40"].m_px_per_m / results["m20"].m_px_per_m
    assert abs(ratio - 2.0) < 2.0 * 0.02, ratio


def test_the_curve_follows_the_measured_G(results):
    r = results["m40"]
    model_at_frames = np.interp(r.z_m[r.used], r.curve_z_m, r.curve_G)
    assert np.allclose(model_at_frames, r.G_per_pixel[r.used], rtol=0.05)
    assert r.noise_floor > 0 and np.all(r.G_per_pixel > r.noise_floor)


def test_a_fig3_plot_is_written(results, tmp_path):
    out = C.plot_calibration(results["m20"], tmp_path / "fig3.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(out))
    assert image.shape[0] > 300 and image.shape[1] > 500


def test_the_csv_names_colour_tiffs(stacks, results, tmp_path):
    """zstack.csv gives each file's z, and colour frames are read as their grey."""
    rows = []
    for k, path in enumerate(sorted(stacks["m40"].glob("*.png"))):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        name = f"frame_{k:03d}.tif"
        cv2.imwrite(str(tmp_path / name), cv2.merge([grey, grey, grey]))
        rows.append((name, C.z_from_name(path.name) * 1e6))
    with open(tmp_path / C.ZSTACK_CSV, "w", newline="") as f:
        csv.writer(f).writerows([("file", "z_um"), *rows])
    r = C.calibrate_path(tmp_path)
    assert r.m_px_per_m == pytest.approx(results["m40"].m_px_per_m, rel=1e-9)
    assert r.focus_z_m == pytest.approx(results["m40"].focus_z_m, abs=1e-12)


def _write_video(stack_folder: Path, video: Path, order) -> list[float]:
    paths = sorted(stack_folder.glob("*.png"))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10, (320, 240), isColor=False)
    assert writer.isOpened()
    zs = []
    for i in order:
        writer.write(cv2.imread(str(paths[i]), cv2.IMREAD_GRAYSCALE))
        zs.append(C.z_from_name(paths[i].name))
    writer.release()
    return zs


def _write_frame_table(path: Path, rows) -> None:
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows([("frame", "z_um"), *rows])


def test_a_lossless_video_with_its_csv(stacks, results, tmp_path):
    """Frames in any z order (here descending), z from NAME.csv: the folder's result exactly."""
    video = tmp_path / "sweep.avi"
    n = len(list(stacks["m20"].glob("*.png")))
    zs = _write_video(stacks["m20"], video, range(n - 1, -1, -1))
    _write_frame_table(tmp_path / "sweep.csv", [(k, z * 1e6) for k, z in enumerate(zs)])
    r = C.calibrate_path(video)
    assert r.m_px_per_m == pytest.approx(results["m20"].m_px_per_m, rel=1e-9)
    assert m_matches(r, STACKS["m20"][0])


def test_video_refusals(stacks, tmp_path):
    video = tmp_path / "sweep.avi"
    zs = _write_video(stacks["m20"], video, range(10))
    assert "sweep.csv" in refusal(lambda: C.read_zstack(video))
    _write_frame_table(tmp_path / "sweep.csv", [(k, z * 1e6) for k, z in enumerate(zs[:-1])])
    assert "no z for frame 9" in refusal(lambda: C.read_zstack(video))
    _write_frame_table(tmp_path / "sweep.csv", [(k, z * 1e6) for k, z in enumerate(zs + [1.0])])
    assert "frame 10 is not in" in refusal(lambda: C.read_zstack(video))
    _write_frame_table(tmp_path / "sweep.csv", [("first", 0.0)])
    assert "whole numbers" in refusal(lambda: C.read_zstack(video))
    garbage = tmp_path / "garbage.avi"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _write_frame_table(tmp_path / "garbage.csv", [(0, 0.0)])
    assert "not a readable video" in refusal(lambda: C.read_zstack(garbage))


def _copy(stack_folder: Path, target: Path, every: int = 1) -> list[Path]:
    paths = sorted(stack_folder.glob("*.png"))[::every]
    for p in paths:
        shutil.copy(p, target / p.name)
    return [target / p.name for p in paths]


def test_folder_refusals(stacks, tmp_path):
    assert "no such folder" in refusal(lambda: C.read_zstack(tmp_path / "absent"))
    (tmp_path / "notes.txt").write_text("not an image")
    assert "no images" in refusal(lambda: C.read_zstack(tmp_path))
    assert "neither an image folder nor a video" in refusal(lambda: C.read_zstack(tmp_path / "notes.txt"))
    few = tmp_path / "few"
    few.mkdir()
    _copy(stacks["m40"], few, every=12)
    assert "at least 7" in refusal(lambda: C.read_zstack(few))


def _first(folder: Path) -> Path:
    return min(folder.glob("z_*.png"))


def _same_z_in_mm(folder: Path) -> None:
    first = _first(folder)
    shutil.copy(first, folder / f"z_{C.z_from_name(first.name) * 1e3:+.6f}mm.png")


@pytest.mark.parametrize("spoil, message", [
    (lambda folder: (folder / "z_+1000um.png").write_bytes(b"\x89PNG not really"), "not a readable image"),
    (lambda folder: cv2.imwrite(str(folder / "z_+1mm.png"), np.zeros((200, 300), np.uint8)), "one size"),
    (_same_z_in_mm, "same z"),
    (lambda folder: shutil.copy(_first(folder), folder / "sharpest.png"), "no z in the file name"),
    (lambda folder: shutil.copy(_first(folder), folder / "z1um_z2um.png"), "2 z values"),
])
def test_a_spoilt_folder_is_refused(stacks, tmp_path, spoil, message):
    _copy(stacks["m40"], tmp_path, every=4)
    C.read_zstack(tmp_path)  # sound before it is spoilt
    spoil(tmp_path)
    assert message in refusal(lambda: C.read_zstack(tmp_path))


def test_csv_refusals(stacks, tmp_path):
    paths = _copy(stacks["m40"], tmp_path, every=4)
    table = tmp_path / C.ZSTACK_CSV
    rows = [(p.name, C.z_from_name(p.name) * 1e6) for p in paths]

    def write(body):
        with open(table, "w", newline="") as f:
            csv.writer(f).writerows(body)
        return refusal(lambda: C.read_zstack(tmp_path))

    assert "no z for it" in write([("file", "z_um"), *rows[1:]])
    assert "not an image" in write([("file", "z_um"), *rows, ("absent.png", 5.0)])
    assert "listed twice" in write([("file", "z_um"), *rows, rows[0]])
    assert "same z" in write([("file", "z_um"), (rows[0][0], rows[1][1]), *rows[1:]])
    assert "needs the columns file,z_um" in write([("name", "z"), *rows])
    with open(table, "w", newline="") as f:
        csv.writer(f).writerows([("file", "z_um"), *rows])
    assert len(C.read_zstack(tmp_path).z_m) == len(paths)


def test_a_stack_without_one_peak_is_refused(stacks):
    stack = C.read_zstack(stacks["m40"])
    beyond = stack.z_m > 50e-6  # all on one side of focus
    one_side = C.ZStack(stack.z_m[beyond], stack.frames[beyond], tuple(np.array(stack.names)[beyond]), stack.source)
    assert "up to an end" in refusal(lambda: C.calibrate(one_side))
    twice = C.ZStack(np.concatenate([stack.z_m, stack.z_m + 1e-3]), np.concatenate([stack.frames, stack.frames]),
                     stack.names * 2, stack.source)
    assert "more than one z range" in refusal(lambda: C.calibrate(twice))
    flat = C.ZStack(stack.z_m[:9], np.repeat(stack.frames[:1], 9, axis=0), stack.names[:9], stack.source)
    assert "no single peak" in refusal(lambda: C.calibrate(flat))
    uniform = C.ZStack(stack.z_m[:9], np.full_like(stack.frames[:9], 100), stack.names[:9], stack.source)
    assert "above the sensor noise" in refusal(lambda: C.calibrate(uniform))


def test_a_stack_too_close_to_focus_reads_no_blur(tmp_path):
    """Steps of 0.04 px of blur: G never falls under half its peak, so no frame reads m."""
    write_stack(tmp_path, 40.0, 1.0, 0.005, 0.0, 0, 1.0)
    assert "no single peak" in refusal(lambda: C.calibrate_path(tmp_path))


UNITS = {"nm": 1e-9, "um": 1e-6, "µm": 1e-6, "mm": 1e-3, "m": 1.0}


@SETTINGS
@given(st.decimals(min_value=-5000, max_value=5000, places=3, allow_nan=False),
       st.sampled_from(sorted(UNITS)), st.sampled_from(["", "=", "_", ":"]),
       st.sampled_from(["", "frame_0012_", "stack-7 ", "0012"]), st.sampled_from([".png", ".tif", ".jpeg"]),
       st.booleans())
def test_z_from_a_file_name(value, unit, separator, prefix, suffix, plus):
    text = f"{value:+f}" if plus else f"{value:f}"
    name = f"{prefix}z{separator}{text}{unit}{suffix}"
    assert C.z_from_name(name) == pytest.approx(float(value) * UNITS[unit], rel=1e-12, abs=1e-18)


@SETTINGS
@given(st.text(max_size=40))
def test_any_file_name_gives_a_finite_z_or_one_clear_refusal(name):
    try:
        z = C.z_from_name(name + ".png")
    except ValueError as exc:
        assert "\n" not in str(exc)
    else:
        assert math.isfinite(z)


@SETTINGS
@given(st.text(alphabet=st.characters(blacklist_characters="zZ"), max_size=30))
def test_a_name_without_z_is_refused(name):
    refusal(lambda: C.z_from_name(name + ".png"))


@SETTINGS
@given(st.sampled_from(["z_12", "z_12 mm", "z_mm", "z_12mmx", "az_12mm", "z__12mm", "z_1.2.3mm", "z_12um_z_3mm"]))
def test_malformed_z_tokens_are_refused(stem):
    refusal(lambda: C.z_from_name(stem + ".png"))


@SETTINGS
@given(st.one_of(st.text(alphabet=st.characters(blacklist_characters="\x00"), max_size=12).filter(lambda t: _not_a_number(t)), st.sampled_from(["nan", "inf", "-inf", "1e400"])))
def test_a_bad_z_in_the_csv_is_refused(text):
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d)
        cv2.imwrite(str(folder / "a.png"), np.zeros((64, 64), np.uint8))
        with open(folder / C.ZSTACK_CSV, "w", newline="", encoding="utf-8") as f:
            csv.writer(f).writerows([("file", "z_um"), ("a.png", text)])
        assert "z_um" in refusal(lambda: C.read_zstack(folder))


def _not_a_number(text: str) -> bool:
    try:
        return not math.isfinite(float(text.strip()))
    except ValueError:
        return True
