"""Issue 18 item 1: every output is checked by writing there before any work, refused with one
line and exit 2; missing folders are made (one rule for every command)."""

from __future__ import annotations

import pytest

from core.servo.record import IterationRecord
from hvslab.arguments import UsageError
from hvslab.outputs import check_file, check_folder
from tests.hvslab.test_cli import _assert_usage_error, _run


@pytest.fixture()
def no_work(monkeypatch):
    """Any trial, reproduction or sweep plan started is a failure: the refusal must come first."""
    import hvslab.studies as studies
    from core.trial import ServoRunner

    def started(*args, **kwargs):
        raise AssertionError("work started before the output was checked")

    monkeypatch.setattr(ServoRunner, "__init__", started)
    monkeypatch.setattr(studies, "reproduce", started)
    monkeypatch.setattr(studies, "make_specs", started)
    monkeypatch.setattr(studies, "study_specs", started)


def _unwritable(tmp_path):
    (tmp_path / "a-file").write_text("x")
    return {"proc": "/proc/hvslab-nope", "file": str(tmp_path / "a-file")}


@pytest.mark.parametrize("argv", [
    ["trial", "--out={proc}/run.csv"],
    ["trial", "--out={file}/run.csv"],
    ["trial", "--plot={proc}/run.png"],
    ["trial", "--plot={file}/deeper/run.png"],
    ["plot", "{records}", "--out={proc}/fig.png"],
    ["sweep", "--out={proc}/s.parquet", "--workers=0", "--n=1"],
    ["sweep", "--out={file}/s.parquet", "--workers=0", "--n=1"],
    ["dof-study", "--out={proc}/d.parquet", "--workers=0"],
    ["reproduce", "--out={file}/x"],
    ["reproduce", "--out={proc}/nope"],
    ["reproduce", "--out={file}"],
    ["serve", "--records={proc}/r"],
], ids=lambda a: " ".join(a))
def test_an_unwritable_output_is_refused_before_any_work(argv, tmp_path, no_work):
    where = _unwritable(tmp_path)
    records = tmp_path / "good.csv"
    records.write_text(",".join(IterationRecord.FIELDS) + "\n" + ",".join(["0"] * 28) + "\n")
    line, _ = _assert_usage_error([a.format(records=records, **where) for a in argv])
    assert "--out" in line or "--plot" in line or "--records" in line, line


def test_an_existing_folder_as_out_is_refused(tmp_path, no_work):
    (tmp_path / "run.csv").mkdir()
    line, _ = _assert_usage_error(["trial", f"--out={tmp_path / 'run.csv'}"])
    assert "is a folder" in line


def test_missing_folders_are_made_and_a_refused_trial_leaves_none(tmp_path):
    out = tmp_path / "a" / "b" / "run.csv"
    rc, _, err = _run(["trial", "--json", "--max-iter=1", f"--out={out}"])
    assert rc == 0, err
    assert out.read_text().startswith("iteration,")
    # refused after the check (the start is outside the travel): the probe's folders are gone
    _assert_usage_error(["trial", "--start=0,0,5000,0,0,0", f"--out={tmp_path / 'c' / 'd' / 'run.csv'}"])
    assert not (tmp_path / "c").exists()


def test_check_file_leaves_an_existing_file_untouched(tmp_path):
    path = tmp_path / "keep.csv"
    path.write_text("old contents")
    assert check_file(path, "--out") == path and path.read_text() == "old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.csv"]  # the probe file is gone
    check_folder(tmp_path / "new" / "deeper", "--out")
    assert not (tmp_path / "new").exists()
    with pytest.raises(UsageError, match="cannot write there"):
        check_file(tmp_path / ("x" * 300 + ".csv"), "--out")  # a name too long
