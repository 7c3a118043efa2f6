"""Tests of firmware_py.telemetry.TelemetryRing."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from firmware_py import telemetry as telemetry_module
from firmware_py.telemetry import TelemetryRing

COLS = ("t", "x", "y")


def test_columns_and_preallocation() -> None:
    ring = TelemetryRing(COLS, 8)
    assert ring.columns == COLS
    assert ring.data.shape == (8, 3) and ring.data.dtype == np.float64
    assert ring.index("y") == 2
    with pytest.raises(KeyError):
        ring.index("z")
    assert len(ring) == 0 and ring.count == 0 and ring.snapshot().shape == (0, 3)


@pytest.mark.parametrize("bad", [(), ("t", "t"), ("t", "")])
def test_bad_columns_rejected(bad: tuple[str, ...]) -> None:
    with pytest.raises(ValueError):
        TelemetryRing(bad, 4)


def test_rows_must_be_positive() -> None:
    with pytest.raises(ValueError):
        TelemetryRing(COLS, 0)


def test_partial_fill_in_order() -> None:
    ring = TelemetryRing(COLS, 5)
    for k in range(3):
        ring.push(k, 10 * k, 100 * k)
    np.testing.assert_array_equal(ring.snapshot(), [[0, 0, 0], [1, 10, 100], [2, 20, 200]])
    assert ring.overwritten == 0


def test_wrap_around_keeps_newest_in_time_order() -> None:
    ring = TelemetryRing(COLS, 4)
    for k in range(11):  # 11 rows into 4: rows 7, 8, 9, 10 remain, storage order 8, 9, 10, 7
        ring.push(k, -k, 2 * k)
    assert ring.count == 11 and len(ring) == 4 and ring.overwritten == 7
    np.testing.assert_array_equal(ring.data[:, 0], [8, 9, 10, 7])
    np.testing.assert_array_equal(ring.snapshot()[:, 0], [7, 8, 9, 10])
    np.testing.assert_array_equal(ring.snapshot(["y", "t"]), [[14, 7], [16, 8], [18, 9], [20, 10]])
    np.testing.assert_array_equal(ring.as_dict()["x"], [-7, -8, -9, -10])


def test_wrap_exactly_at_capacity() -> None:
    ring = TelemetryRing(COLS, 3)
    for k in range(3):
        ring.push(k, 0, 0)
    np.testing.assert_array_equal(ring.snapshot()[:, 0], [0, 1, 2])
    ring.push(3, 0, 0)
    np.testing.assert_array_equal(ring.snapshot()[:, 0], [1, 2, 3])


def test_row_view_and_push_row() -> None:
    ring = TelemetryRing(COLS, 3)
    r = ring.row()
    r[0], r[1], r[2] = 1.0, 2.0, 3.0
    staged = np.array([4.0, 5.0, 6.0])
    ring.push_row(staged)
    staged[0] = 99.0  # copied, not referenced
    np.testing.assert_array_equal(ring.snapshot(), [[1, 2, 3], [4, 5, 6]])


def test_push_accepts_one_row_array() -> None:
    ring = TelemetryRing(COLS, 3)
    ring.push(np.array([7.0, 8.0, 9.0]))
    ring.push(1.0, 2.0, 3.0)
    np.testing.assert_array_equal(ring.snapshot(), [[7, 8, 9], [1, 2, 3]])
    with pytest.raises(ValueError):
        ring.push(np.array([1.0]))  # would silently fill the row with 1.0
    with pytest.raises(ValueError):
        ring.push_row(np.array([1.0, 2.0]))
    assert ring.count == 2


def test_snapshot_is_a_copy() -> None:
    ring = TelemetryRing(COLS, 3)
    ring.push(1, 2, 3)
    snap = ring.snapshot()
    snap[0, 0] = 42.0
    assert ring.data[0, 0] == 1.0


def test_push_checks_the_number_of_values() -> None:
    ring = TelemetryRing(COLS, 3)
    with pytest.raises(ValueError, match="3 values"):
        ring.push(1.0)  # numpy alone would broadcast 1.0 over the row
    assert ring.count == 0


def test_clear() -> None:
    ring = TelemetryRing(COLS, 2)
    ring.push(1, 2, 3)
    ring.clear()
    assert len(ring) == 0 and ring.snapshot().shape == (0, 3)


def test_write_csv(tmp_path: Path) -> None:
    ring = TelemetryRing(COLS, 2)
    for k in range(3):
        ring.push(k, 0.5 * k, -k)
    path = tmp_path / "trace.csv"
    ring.write_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == "t,x,y"
    assert lines[1:] == ["1,0.5,-1", "2,1,-2"]


def test_no_memory_growth_over_many_pushes() -> None:
    ring = TelemetryRing(("t", "a", "b", "c"), 1000)
    staged = np.zeros(4)

    def burst(n: int) -> None:
        for k in range(n):
            ring.push(k * 1e-3, 1.5, 2.5, float(k))
            staged[0] = k
            ring.push_row(staged)
            ring.push(staged)
            r = ring.row()
            r[0] = k

    burst(2000)  # warm-up, and already wrapped
    gc.collect()
    tracemalloc.start()
    try:
        burst(100)
        before = tracemalloc.take_snapshot()
        burst(20_000)  # 80 000 rows through a 1000-row ring
        gc.collect()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    assert ring.count == 4 * 22_100
    only = [tracemalloc.Filter(True, telemetry_module.__file__)]
    growth = sum(d.size_diff for d in after.filter_traces(only).compare_to(before.filter_traces(only), "filename"))
    assert growth < 256, growth  # one leaked float per push would be ~1.4 MB
