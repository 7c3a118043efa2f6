"""Clock pieces of the fixed-rate loop (SYSTEM.md, real-time rules): absolute deadlines, loop statistics,
and the optional real-time measures of ``omr run``.

* :class:`DeadlineClock` — deadlines on a fixed grid D_k = start + k·Ts (never ``sleep(Ts)``, so no drift);
  :meth:`DeadlineClock.wait` sleeps coarsely, then spins the last ``spin_s``; counts deadline misses and skips
  the periods they cover.
* :class:`LoopStats` — preallocated per-cycle step time and wake lateness; :meth:`LoopStats.summary` gives the
  ``loop`` object of metrics.json: ``rate_hz``, ``deadline_misses``, ``jitter_us`` {p50, p99, max},
  ``step_us`` {p50, p99}.
* :func:`realtime_setup` / :func:`realtime_teardown` — SCHED_FIFO, mlockall, CPU affinity, gc freeze; each
  optional, each reported in one line, never raising.

A loop built on them::

    clock = DeadlineClock(1e-3, stats=LoopStats(60_000))
    clock.start()
    while running:
        step()          # read, estimate, control, send
        clock.wait()    # records the step time and the next wake's lateness
    metrics["loop"] = clock.stats.summary()
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: how the fixed-rate loop is clocked (the registry the config's ``loop.clock`` and the CLI's ``--clock`` read):
#: ``lockstep`` waits for the plant each cycle (simulated time), ``realtime`` runs on absolute wall-clock deadlines
CLOCKS: tuple[str, ...] = ("lockstep", "realtime")

# --------------------------------------------------------------------------------------------------
# Loop statistics
# --------------------------------------------------------------------------------------------------


class LoopStats:
    """Per-cycle timing of a fixed-rate loop, in preallocated arrays (a ring: the newest ``capacity`` cycles).

    Parameters
    ----------
    capacity : int
        Cycles retained for the percentiles (e.g. duration [s] × rate [Hz]). The counts (cycles, flagged
        misses) and the rate cover the whole run even after wrap-around.
    clock : callable
        Time source [s] for the wake time when :meth:`record` is not given one; default
        :func:`time.perf_counter`.

    Attributes
    ----------
    step_s, lateness_s, t_wake : ndarray, shape (capacity,)
        Work time [s], wake lateness after the deadline [s], wake time [s, the clock's time base]; ring order.
    missed : ndarray of bool, shape (capacity,)
        Whether the cycle was flagged as a deadline miss.
    cycles : int
        Cycles recorded.
    deadline_misses : int
        Cycles flagged as missed (work ended after the deadline), over the whole run.

    :meth:`record` allocates nothing: the ring is indexed by (block, cycle within the block), block numbers from
    a table made once and the cycle within a block one of CPython's cached small ints, and the counters are
    floats (an int above 256 is a new object each time it changes).
    """

    def __init__(self, capacity: int, clock: Callable[[], float] = time.perf_counter) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        n = int(capacity)
        # stored in blocks of 256 cycles (row, column): record() indexes with a block number from a table
        # made once and a column that is a cached small int, so no int object is made per cycle
        nb = -(-n // 256)
        self._step = np.zeros((nb, 256))
        self._late = np.zeros((nb, 256))
        self._wake = np.zeros((nb, 256))
        self._missed = np.zeros((nb, 256), dtype=bool)
        self.step_s = self._step.reshape(-1)[:n]
        self.lateness_s = self._late.reshape(-1)[:n]
        self.t_wake = self._wake.reshape(-1)[:n]
        self.missed = self._missed.reshape(-1)[:n]
        self._block_len = [min(256, n - b * 256) for b in range(nb)]
        self._block_next = [*range(1, nb), 0]
        self.clock = clock
        self._cycles = 0.0
        self._misses = 0.0
        self._first_wake = 0.0
        self._last_wake = 0.0
        self._b = 0
        self._j = 0

    @property
    def cycles(self) -> int:
        return int(self._cycles)

    @property
    def deadline_misses(self) -> int:
        return int(self._misses)

    def reset(self) -> None:
        """Forget every recorded cycle (the arrays are kept)."""
        self._cycles = 0.0
        self._misses = 0.0
        self._first_wake = 0.0
        self._last_wake = 0.0
        self._b = 0
        self._j = 0

    def record(self, step_s: float, lateness_s: float, missed: bool = False, t_wake: float | None = None) -> None:
        """Record one cycle.

        Parameters
        ----------
        step_s : float
            Work time of the cycle [s] (wake to end of work).
        lateness_s : float
            How late the cycle woke after its deadline [s] (the value :meth:`DeadlineClock.wait` returned).
        missed : bool
            The work ended after the cycle's deadline (:class:`DeadlineClock` passes it when it records).
        t_wake : float, optional
            Wake time [s]; default: the clock, now. Only differences are used (for ``rate_hz``).
        """
        if t_wake is None:
            t_wake = self.clock()
        b, j = self._b, self._j
        self._step[b, j] = step_s
        self._late[b, j] = lateness_s
        self._wake[b, j] = t_wake
        self._missed[b, j] = missed
        if self._cycles == 0.0:
            self._first_wake = t_wake
        self._last_wake = t_wake
        self._cycles += 1.0
        if missed:
            self._misses += 1.0
        j += 1
        if j == self._block_len[b]:
            j = 0
            self._b = self._block_next[b]
        self._j = j

    def summary(self, period_s: float | None = None) -> dict[str, float | int | dict[str, float]]:
        """The ``loop`` object of metrics.json (SYSTEM.md); allocates, call it out of the loop.

        Parameters
        ----------
        period_s : float, optional
            Nominal period Ts [s]. When given, a retained cycle that was not flagged but whose work took longer
            than Ts also counts as a deadline miss: the definition that works without a :class:`DeadlineClock`
            (e.g. a lockstep loop on simulated time).

        Returns
        -------
        dict
            ``rate_hz`` = (cycles − 1) / (last wake − first wake); ``deadline_misses``; ``jitter_us``
            {p50, p99, max} of the wake lateness and ``step_us`` {p50, p99} of the work time, over the retained
            cycles, in µs. Zeros before there are cycles.
        """
        n = min(self.cycles, self.step_s.shape[0])
        span = self._last_wake - self._first_wake
        rate = (self.cycles - 1) / span if self.cycles > 1 and span > 0.0 else 0.0
        misses = self.deadline_misses
        if n == 0:
            jit = (0.0, 0.0, 0.0)
            step = (0.0, 0.0)
        else:
            lat_us = self.lateness_s[:n] * 1e6
            step_us = self.step_s[:n] * 1e6
            p50, p99 = np.percentile(lat_us, [50.0, 99.0])
            jit = (float(p50), float(p99), float(lat_us.max()))
            s50, s99 = np.percentile(step_us, [50.0, 99.0])
            step = (float(s50), float(s99))
            if period_s is not None:
                misses += int(np.count_nonzero((self.step_s[:n] > period_s) & ~self.missed[:n]))
        return {
            "rate_hz": float(rate),
            "deadline_misses": int(misses),
            "jitter_us": {"p50": jit[0], "p99": jit[1], "max": jit[2]},
            "step_us": {"p50": step[0], "p99": step[1]},
        }


# --------------------------------------------------------------------------------------------------
# Deadline clock
# --------------------------------------------------------------------------------------------------


class DeadlineClock:
    """Absolute deadlines D_k = start + k·Ts for a fixed-rate loop.

    Cycle k starts (wakes) at D_k and must finish its work by D_{k+1}. :meth:`wait` is called when the work
    is done:

    * work ended at or before D_{k+1}: sleep until D_{k+1} (coarse ``sleep`` until ``spin_s`` before it,
      then spin on the clock), cycle k+1 begins;
    * work ended after D_{k+1} — a **deadline miss** (counted once for the cycle): no catch-up burst; the
      periods whose deadlines have passed are **skipped** (counted in :attr:`skipped`) and the loop resumes at
      the first grid deadline strictly after the moment the work ended, D_j with j = ⌊(now − start)/Ts⌋ + 1.
      The phase of the grid is kept, so a late cycle never shifts the later ones.

    D_k is always computed as ``start + k * period_s`` (never by accumulating Ts), so the k-th deadline is
    exactly that number for every k.

    Parameters
    ----------
    period_s : float
        Ts [s].
    clock : callable
        Monotonic time source [s]; default :func:`time.perf_counter`.
    spin_s : float
        Busy-wait for this long before each deadline [s] (sleep overshoot is typically 50–100 µs on Linux).
        0 disables spinning.
    sleep : callable
        Sleep function [s]; default :func:`time.sleep` (replaceable for simulated time).
    stats : LoopStats, optional
        When given, :meth:`wait` records each finished cycle in it.
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.perf_counter,
        *,
        spin_s: float = 200e-6,
        sleep: Callable[[float], None] = time.sleep,
        stats: LoopStats | None = None,
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if spin_s < 0.0:
            raise ValueError(f"spin_s must be ≥ 0, got {spin_s}")
        self.period_s = float(period_s)
        self.spin_s = float(spin_s)
        self.clock = clock
        self.sleep = sleep
        self.stats = stats
        #: Time of D_0 [s].
        self.start_time = 0.0
        #: Grid index k of the current cycle, as a float (exact to 2⁵³; an int would be a new object per cycle).
        self.kf = 0.0
        self._misses = 0.0
        self._skipped = 0.0
        #: Wake time of the current cycle [s] and its lateness after D_k [s].
        self.wake_time = 0.0
        self.lateness = 0.0
        self._started = False

    def start(self, t0: float | None = None) -> float:
        """Start the grid at ``t0`` (default: now); cycle 0 begins immediately. Returns D_0."""
        now = self.clock()
        self.start_time = now if t0 is None else float(t0)
        self.kf = 0.0
        self._misses = 0.0
        self._skipped = 0.0
        self.wake_time = now
        self.lateness = now - self.start_time
        self._started = True
        return self.start_time

    @property
    def k(self) -> int:
        """Grid index k of the current cycle."""
        return int(self.kf)

    @property
    def misses(self) -> int:
        """Cycles whose work ended after their deadline."""
        return int(self._misses)

    @property
    def skipped(self) -> int:
        """Grid periods skipped after misses (no cycle started in them)."""
        return int(self._skipped)

    def deadline(self, k: int) -> float:
        """D_k = start + k·Ts [s]."""
        return self.start_time + k * self.period_s

    @property
    def next_deadline(self) -> float:
        """D_{k+1}: the deadline of the current cycle, when the next one begins."""
        return self.start_time + (self.kf + 1.0) * self.period_s

    def wait(self) -> float:
        """End the current cycle: count a miss if its work overran, sleep until the next deadline.

        A first call without :meth:`start` starts the grid now, and returns at D_1 = now + Ts.

        Returns
        -------
        float
            Lateness of this wake after the deadline it waited for [s] (≥ 0 with spinning).
        """
        if not self._started:
            self.start()
        clock = self.clock
        now = clock()
        Ts, t0 = self.period_s, self.start_time
        k_next = self.kf + 1.0
        deadline = t0 + k_next * Ts
        missed = now > deadline
        if missed:
            self._misses += 1.0
            x = (now - t0) / Ts
            j = x - x % 1.0 + 1.0  # ⌊x⌋ + 1 on floats
            while t0 + (j - 1.0) * Ts > now:  # guard the floor against rounding, both ways
                j -= 1.0
            while t0 + j * Ts <= now:
                j += 1.0
            self._skipped += j - k_next
            k_next = j
            deadline = t0 + j * Ts
        if self.stats is not None:
            self.stats.record(now - self.wake_time, self.lateness, missed, self.wake_time)
        coarse = deadline - self.spin_s - now
        if coarse > 0.0:
            self.sleep(coarse)
        t = clock()
        while t < deadline:
            t = clock()
        self.kf = k_next
        self.wake_time = t
        self.lateness = t - deadline
        return self.lateness


# --------------------------------------------------------------------------------------------------
# Real-time set-up of the process (omr run)
# --------------------------------------------------------------------------------------------------

MCL_CURRENT = 1  # <sys/mman.h>, Linux
MCL_FUTURE = 2


@dataclass
class _Undo:
    """What realtime_setup changed, for realtime_teardown."""

    sched: tuple[int, int] | None = None  # (policy, priority) before SCHED_FIFO
    affinity: set[int] | None = None
    mlock: bool = False
    gc: bool = False


_undo = _Undo()


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _errname(code: int) -> str:
    return errno.errorcode.get(code, str(code))


def _setup_fifo(priority: int) -> str:
    what = f"SCHED_FIFO priority {priority}"
    if not hasattr(os, "sched_setscheduler"):
        return f"{what}: not available on this platform; continuing without it"
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        return f"{what}: invalid priority (allowed {lo}..{hi}); continuing without it"
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as e:
        return (
            f"{what}: not permitted ({_errname(e.errno or errno.EPERM)}) — run as root or grant CAP_SYS_NICE "
            "(in a container, also an RT runtime budget); continuing without it"
        )
    except OSError as e:
        return f"{what}: failed ({_errname(e.errno or 0)}: {e.strerror}); continuing without it"
    if _undo.sched is None:
        _undo.sched = old
    return f"{what}: ok"


def _setup_mlockall() -> str:
    what = "mlockall(MCL_CURRENT|MCL_FUTURE)"
    try:
        libc = _libc()
        rc = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
    except (OSError, AttributeError) as e:
        return f"{what}: not available on this platform ({e}); continuing without it"
    if rc != 0:
        code = ctypes.get_errno()
        if code in (errno.EPERM, errno.ENOMEM):
            return (
                f"{what}: not permitted ({_errname(code)}) — raise the locked-memory limit (ulimit -l, "
                "RLIMIT_MEMLOCK) or grant CAP_IPC_LOCK; continuing without it"
            )
        return f"{what}: failed ({_errname(code)}); continuing without it"
    _undo.mlock = True
    return f"{what}: ok"


def _setup_affinity(cpus: list[int]) -> str:
    what = f"CPU affinity {sorted(cpus)}"
    if not hasattr(os, "sched_setaffinity"):
        return f"{what}: not available on this platform; continuing without it"
    try:
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
    except PermissionError as e:
        return f"{what}: not permitted ({_errname(e.errno or errno.EPERM)}); continuing without it"
    except (OSError, ValueError, OverflowError) as e:
        avail = sorted(os.sched_getaffinity(0))
        return f"{what}: invalid ({e}) — CPUs available: {avail}; continuing without it"
    if _undo.affinity is None:
        _undo.affinity = old
    return f"{what}: ok"


def _setup_gc() -> str:
    gc.collect()
    gc.freeze()
    gc.disable()
    _undo.gc = True
    return f"gc.freeze + gc.disable: ok ({gc.get_freeze_count()} objects frozen; call realtime_teardown to undo)"


def realtime_setup(
    sched_fifo: bool = False,
    priority: int = 50,
    mlockall: bool = False,
    cpus: list[int] | None = None,
    gc_freeze: bool = False,
) -> list[str]:
    """Apply the requested real-time measures to this process; report each in one line, never raise.

    Parameters
    ----------
    sched_fifo : bool
        Switch to SCHED_FIFO at ``priority`` (needs root or CAP_SYS_NICE).
    priority : int
        SCHED_FIFO priority (1..99 on Linux).
    mlockall : bool
        Lock current and future memory (mlockall(MCL_CURRENT | MCL_FUTURE) via libc; needs CAP_IPC_LOCK or a
        large enough RLIMIT_MEMLOCK).
    cpus : list of int or None
        Pin the process to these CPUs (os.sched_setaffinity).
    gc_freeze : bool
        ``gc.collect(); gc.freeze(); gc.disable()``: no collector pauses while running.

    Returns
    -------
    list of str
        One line per requested measure, in the order above: ``"<measure>: ok"`` or
        ``"<measure>: <why not> — <what to do>; continuing without it"``.
    """
    report: list[str] = []
    measures: list[tuple[bool, Callable[[], str], str]] = [
        (sched_fifo, lambda: _setup_fifo(int(priority)), f"SCHED_FIFO priority {priority}"),
        (mlockall, _setup_mlockall, "mlockall(MCL_CURRENT|MCL_FUTURE)"),
        (cpus is not None, lambda: _setup_affinity(list(cpus or [])), f"CPU affinity {cpus}"),
        (gc_freeze, _setup_gc, "gc.freeze + gc.disable"),
    ]
    for wanted, apply, name in measures:
        if not wanted:
            continue
        try:
            report.append(apply())
        except Exception as e:  # the contract: report, never raise
            report.append(f"{name}: failed ({type(e).__name__}: {e}); continuing without it")
    return report


def realtime_teardown() -> list[str]:
    """Undo :func:`realtime_setup`: re-enable gc (and unfreeze), munlockall, restore scheduler and affinity.

    Always re-enables the garbage collector, even if :func:`realtime_setup` was not called. Never raises.

    Returns
    -------
    list of str
        One line per measure undone.
    """
    report: list[str] = []
    if _undo.gc:
        gc.unfreeze()
        _undo.gc = False
        report.append("gc: unfrozen and re-enabled")
    gc.enable()
    if _undo.mlock:
        _undo.mlock = False
        try:
            _libc().munlockall()
            report.append("munlockall: ok")
        except (OSError, AttributeError) as e:
            report.append(f"munlockall: failed ({e})")
    if _undo.sched is not None:
        policy, prio = _undo.sched
        _undo.sched = None
        try:
            os.sched_setscheduler(0, policy, os.sched_param(prio))
            report.append(f"scheduler restored (policy {policy}, priority {prio})")
        except OSError as e:
            report.append(f"scheduler restore failed ({e})")
    if _undo.affinity is not None:
        cpus, _undo.affinity = _undo.affinity, None
        try:
            os.sched_setaffinity(0, cpus)
            report.append(f"CPU affinity restored to {sorted(cpus)}")
        except OSError as e:
            report.append(f"CPU affinity restore failed ({e})")
    return report
