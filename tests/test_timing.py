"""Tests of firmware_py.timing: deadlines on simulated time (exact), on the real clock (loose bounds only),
loop statistics, and the real-time set-up report."""

from __future__ import annotations

import errno
import gc
import os
import re
import time

import pytest

from firmware_py import timing
from firmware_py.timing import DeadlineClock, LoopStats, realtime_setup, realtime_teardown


class FakeTime:
    """Simulated time: each clock read advances it by ``tick`` (so spinning ends), sleep/work advance it."""

    def __init__(self, t0: float = 12345.678, tick: float = 1e-6) -> None:
        self.t = t0
        self.tick = tick

    def clock(self) -> float:
        self.t += self.tick
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0.0
        self.t += s

    def work(self, s: float) -> None:
        self.t += s


# --------------------------------------------------------------------------------------------------
# DeadlineClock on simulated time: exact statements
# --------------------------------------------------------------------------------------------------


def test_deadlines_are_start_plus_k_ts_exactly() -> None:
    ft = FakeTime(tick=5e-6)
    Ts = 0.005  # not a binary fraction: accumulating it would drift by rounding
    clk = DeadlineClock(Ts, ft.clock, sleep=ft.sleep, spin_s=200e-6)
    start = clk.start()
    n = 10_000
    acc = start
    for k in range(1, n + 1):
        ft.work(1e-3)
        lateness = clk.wait()
        acc += Ts
        assert clk.k == k
        assert clk.wake_time - lateness == start + k * Ts  # woke for exactly D_k
        assert 0.0 <= lateness <= 2 * ft.tick + 1e-9
    assert clk.next_deadline == start + (n + 1) * Ts
    assert clk.deadline(n) == start + n * Ts
    assert acc != start + n * Ts  # an accumulating clock would have been caught above
    assert clk.misses == 0 and clk.skipped == 0


def test_coarse_sleep_then_spin() -> None:
    ft = FakeTime(tick=1e-6)
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        ft.sleep(s)

    clk = DeadlineClock(0.01, ft.clock, sleep=sleep, spin_s=300e-6)
    start = clk.start()
    ft.work(2e-3)
    clk.wait()
    # slept until 300 µs before the deadline (± the clock ticks), then spun the rest
    assert len(slept) == 1
    assert slept[0] == pytest.approx(0.01 - 2e-3 - 300e-6, abs=5e-6)
    assert clk.wake_time >= start + 0.01


def test_overrun_counts_a_miss_and_skips_to_the_next_grid_point() -> None:
    ft = FakeTime(tick=1e-6)
    stats = LoopStats(100)
    Ts = 0.01
    clk = DeadlineClock(Ts, ft.clock, sleep=ft.sleep, stats=stats)
    start = clk.start()
    for _ in range(5):
        ft.work(2e-3)
        clk.wait()
    assert clk.k == 5 and clk.misses == 0
    # cycle 5 works 25 ms: ends at ≈ D_5 + 25 ms > D_6 → miss; D_6 and D_7 have passed → skipped; resume at D_8
    ft.work(25e-3)
    clk.wait()
    assert clk.misses == 1 and clk.skipped == 2
    assert clk.k == 8
    assert clk.wake_time - clk.lateness == start + 8 * Ts
    for _ in range(3):
        ft.work(2e-3)
        clk.wait()
    assert clk.k == 11 and clk.misses == 1 and clk.skipped == 2
    assert stats.deadline_misses == 1 and stats.cycles == 9
    assert stats.step_s[5] == pytest.approx(25e-3, abs=1e-5)


def test_work_ending_exactly_one_period_late_skips_one() -> None:
    ft = FakeTime(tick=1e-6)
    clk = DeadlineClock(0.01, ft.clock, sleep=ft.sleep)
    start = clk.start()
    ft.work(0.015)  # ends between D_1 and D_2
    clk.wait()
    assert (clk.misses, clk.skipped, clk.k) == (1, 1, 2)
    assert clk.wake_time >= start + 0.02


def test_wait_without_start_starts_the_grid() -> None:
    ft = FakeTime(tick=1e-6)
    clk = DeadlineClock(0.01, ft.clock, sleep=ft.sleep)
    t_call = ft.t
    clk.wait()
    assert t_call < clk.start_time < t_call + 1e-5
    assert clk.k == 1 and clk.wake_time - clk.lateness == clk.start_time + 0.01


@pytest.mark.parametrize("period", [0.0, -1.0])
def test_bad_period_rejected(period: float) -> None:
    with pytest.raises(ValueError):
        DeadlineClock(period)


# --------------------------------------------------------------------------------------------------
# DeadlineClock on the real clock: loose bounds (a loaded 2-core machine must not make them flake)
# --------------------------------------------------------------------------------------------------


def test_real_200_hz_for_half_a_second() -> None:
    Ts = 1.0 / 200.0
    stats = LoopStats(1000)
    clk = DeadlineClock(Ts, stats=stats)
    start = clk.start()
    n = 0
    while time.perf_counter() - start < 0.5:
        clk.wait()
        n += 1
        assert clk.lateness >= 0.0  # spinning never wakes early
    elapsed = clk.wake_time - start
    # absolute deadlines: never more cycles than grid points (a free-running loop would do thousands)
    assert n <= elapsed / Ts + 1e-6
    # sleep(Ts) per cycle would drift below the grid; misses skip periods: ≥ half the nominal count is safe
    assert n >= 50
    assert clk.k == n + clk.skipped  # every grid point either ran or was skipped
    summary = stats.summary()
    assert 100.0 <= summary["rate_hz"] <= 200.0 * 1.01


def test_real_overruns_are_counted() -> None:
    Ts = 1.0 / 200.0
    clk = DeadlineClock(Ts, stats=LoopStats(100))
    clk.start()
    overruns = 0
    for k in range(20):
        if k % 4 == 0:
            time.sleep(1.5 * Ts)  # sleep never returns early: this cycle ends after its deadline
            overruns += 1
        clk.wait()
    assert overruns == 5
    assert 5 <= clk.misses <= 20
    assert clk.skipped >= 5  # each overrun passes at least one grid point
    assert clk.stats is not None and clk.stats.deadline_misses == clk.misses


# --------------------------------------------------------------------------------------------------
# LoopStats
# --------------------------------------------------------------------------------------------------


def test_summary_keys_are_the_metrics_contract() -> None:
    s = LoopStats(10).summary()
    assert set(s) == {"rate_hz", "deadline_misses", "jitter_us", "step_us"}
    assert set(s["jitter_us"]) == {"p50", "p99", "max"}  # type: ignore[arg-type]
    assert set(s["step_us"]) == {"p50", "p99"}  # type: ignore[arg-type]
    assert s["rate_hz"] == 0.0 and s["deadline_misses"] == 0


def test_summary_numbers_and_wrap_around() -> None:
    stats = LoopStats(4)
    for k in range(10):  # 100 Hz; lateness k µs, step 100 + k µs; cycles 3 and 7 missed
        stats.record((100 + k) * 1e-6, k * 1e-6, k in (3, 7), 0.01 * k)
    s = stats.summary()
    assert s["rate_hz"] == pytest.approx(100.0)  # 9 intervals over 0.09 s: over the whole run
    assert s["deadline_misses"] == 2  # also counts the cycles no longer retained
    jit, step = s["jitter_us"], s["step_us"]
    assert isinstance(jit, dict) and isinstance(step, dict)
    # retained: cycles 6..9 → lateness 6, 7, 8, 9 µs
    assert jit["max"] == pytest.approx(9.0)
    assert jit["p50"] == pytest.approx(7.5)
    assert step["p50"] == pytest.approx(107.5)
    assert stats.cycles == 10


def test_record_without_wake_time_uses_the_clock() -> None:
    ft = FakeTime(t0=0.0, tick=0.0)
    stats = LoopStats(8, clock=ft.clock)
    for _ in range(5):
        stats.record(1e-4, 2e-6)
        ft.work(0.004)  # 250 Hz
    assert stats.summary()["rate_hz"] == pytest.approx(250.0)


def test_summary_with_period_counts_unflagged_overruns() -> None:
    stats = LoopStats(8)
    for k, step in enumerate([0.5e-3, 1.2e-3, 0.9e-3, 2.0e-3]):
        stats.record(step, 0.0, missed=(k == 3), t_wake=k * 1e-3)
    assert stats.summary()["deadline_misses"] == 1  # flagged only
    assert stats.summary(1e-3)["deadline_misses"] == 2  # + the 1.2 ms step; the flagged one counted once


# --------------------------------------------------------------------------------------------------
# realtime_setup / realtime_teardown
# --------------------------------------------------------------------------------------------------

LINE = re.compile(r"^(SCHED_FIFO priority \d+|mlockall\(MCL_CURRENT\|MCL_FUTURE\)|CPU affinity \[.*\]|gc\.freeze)")


def test_nothing_requested_nothing_reported() -> None:
    assert realtime_setup() == []


def test_each_requested_measure_reported_and_undone() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    policy = os.sched_getscheduler(0)
    try:
        report = realtime_setup(sched_fifo=True, priority=10, mlockall=True, cpus=cpus[:1], gc_freeze=True)
        gc_disabled = not gc.isenabled()
    finally:
        undo = realtime_teardown()
    assert len(report) == 4, report
    for line in report:
        assert LINE.match(line), line
        assert line.endswith(": ok") or "continuing without it" in line or ": ok (" in line, line
    assert report[0].startswith("SCHED_FIFO priority 10:")
    assert report[3].startswith("gc.freeze + gc.disable: ok")
    assert gc_disabled
    assert gc.isenabled()
    assert os.sched_getscheduler(0) == policy
    assert sorted(os.sched_getaffinity(0)) == cpus
    assert any(u.startswith("gc:") for u in undo)


def test_not_permitted_is_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    def eperm(*_args: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    class NoLock:
        def mlockall(self, _flags: int) -> int:
            return -1

    monkeypatch.setattr(os, "sched_setscheduler", eperm)
    monkeypatch.setattr(timing, "_libc", NoLock)
    monkeypatch.setattr(timing.ctypes, "get_errno", lambda: errno.ENOMEM)
    report = realtime_setup(sched_fifo=True, priority=50, mlockall=True)
    assert report[0] == (
        "SCHED_FIFO priority 50: not permitted (EPERM) — run as root or grant CAP_SYS_NICE "
        "(in a container, also an RT runtime budget); continuing without it"
    )
    assert report[1].startswith("mlockall(MCL_CURRENT|MCL_FUTURE): not permitted (ENOMEM)")
    assert "CAP_IPC_LOCK" in report[1] and report[1].endswith("continuing without it")
    assert realtime_teardown() == []  # nothing was applied, nothing to undo


def test_invalid_requests_are_reported_not_raised() -> None:
    try:
        report = realtime_setup(sched_fifo=True, priority=1000, cpus=[100_000])
    finally:
        realtime_teardown()
    assert len(report) == 2
    assert report[0].startswith("SCHED_FIFO priority 1000: invalid priority")
    assert report[1].startswith("CPU affinity [100000]: invalid")
    assert all(line.endswith("continuing without it") for line in report)


def test_unexpected_errors_are_reported_not_raised(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*_args: object) -> None:
        raise RuntimeError("boom")

    monkeypatch.setattr(timing, "_setup_affinity", boom)
    report = realtime_setup(cpus=[0])
    assert report == ["CPU affinity [0]: failed (RuntimeError: boom); continuing without it"]
