"""Tests for core.studies.bench's CPU-steal reading (the timing itself is a benchmark, not a test)."""

from __future__ import annotations

import pytest

from core.studies.bench import cpu_times, steal_percent


def _stat(tmp_path, line: str):
    path = tmp_path / "stat"
    path.write_text(line + "\ncpu0 1 2 3 4 5 6 7 8 9 10\n")
    return str(path)


def test_cpu_times_reads_steal_and_the_total_of_the_first_eight_columns(tmp_path):
    # user nice system idle iowait irq softirq steal guest guest_nice
    assert cpu_times(_stat(tmp_path, "cpu  100 5 20 800 10 0 5 60 30 0")) == (60, 1000)


@pytest.mark.parametrize("line", ["", "cpu 1 2 3", "intr 1 2 3 4 5 6 7 8 9"])
def test_cpu_times_is_none_for_an_unknown_format(tmp_path, line):
    assert cpu_times(_stat(tmp_path, line)) is None


def test_cpu_times_is_none_without_the_file(tmp_path):
    assert cpu_times(str(tmp_path / "missing")) is None


def test_steal_percent():
    assert steal_percent((10, 1000), (40, 1200)) == pytest.approx(15.0)
    assert steal_percent(None, (40, 1200)) is None
    assert steal_percent((10, 1000), None) is None
    assert steal_percent((10, 1000), (10, 1000)) is None  # no time passed


def test_busy_times_and_others_percent(tmp_path):
    """Issue 18 item 9: what other processes used of the machine while the benchmark ran."""
    import os

    from core.studies.bench import busy_times, others_percent

    hz = os.sysconf("SC_CLK_TCK")
    before = busy_times(_stat(tmp_path, "cpu  100 0 100 700 100 0 0 0 0 0"))
    assert before == pytest.approx((200 / hz, 1000 / hz))  # busy: all but idle (700) and iowait (100)
    after = (before[0] + 1.5, before[1] + 4.0)  # 1.5 s busy of 4 s of CPU capacity
    assert others_percent(before, after, own_cpu_s=0.5) == pytest.approx(25.0)
    assert others_percent(before, after, own_cpu_s=3.0) == 0.0  # never negative
    assert others_percent(None, after, 0.0) is None
    assert busy_times(str(tmp_path / "missing")) is None
