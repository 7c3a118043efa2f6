"""Cost of one estimator update: the in-place filter of the loop against filterpy's, and what allocates.

Each iteration times, back to back and with the same inputs:

* ``total``    — :meth:`StateEstimator.update` (3 wheel filters in place, odometry), what the loop runs;
* ``filterpy`` — the same update on :class:`FilterpyWheelEstimator` (filterpy's KalmanFilter, the reference);
* ``odometry`` — :meth:`OmniOdometry.update` alone, on a shadow odometry.

Interleaving them in one run makes the ratios robust to the machine's load even when the absolute numbers
are not. A second, short pass under tracemalloc reports the transient memory one update allocates (peak
minus steady state): 0 for the in-place filter, filterpy's arrays for the reference.

Usage: ``python tools/bench_estimator.py [--updates N] [--gc] [--angle-only]``
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.estimator import FilterpyWheelEstimator, OmniOdometry, StateEstimator
from firmware_py.model import RobotParams

PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.1, r=0.1, L=0.5, c=0.01, k=1.0)  # CONTROL.md §5


def synthetic_inputs(n: int, dt: float = 1e-3, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Smooth wheel motion sampled at dt: quantised angles (8192 cpr), noisy speeds, smooth torques."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    phase = np.array([0.0, 1.0, 2.0])
    omega = 3.0 * np.sin(0.5 * t[:, None] + phase)
    phi = np.cumsum(omega, axis=0) * dt
    res = 2.0 * math.pi / 8192
    angles = np.floor(phi / res) * res
    speeds = omega + rng.normal(0.0, 0.05, omega.shape)
    tau = 0.3 * np.cos(0.5 * t[:, None] + phase)
    return t, angles, speeds, tau


def percentiles_us(samples_ns: np.ndarray) -> tuple[float, float]:
    p50, p99 = np.percentile(samples_ns, [50.0, 99.0])
    return float(p50) / 1e3, float(p99) / 1e3


def _transient_bytes(est: StateEstimator, t0: float, a: list, s: list | None, tau: list, m: int) -> float:
    tracemalloc.start()
    peaks = np.zeros(m)
    for k in range(m):
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        est.update(t0 + (k + 1) * 1e-3, a, s, tau)
        peaks[k] = tracemalloc.get_traced_memory()[1] - before
    tracemalloc.stop()
    return float(np.median(peaks))


def run(n: int, angle_only: bool, keep_gc: bool) -> dict[str, float]:
    """Time ``n`` updates; return p50/p99 [µs] of each part and the ratios."""
    t, angles, speeds, tau = synthetic_inputs(n + 1)
    # the loop hands the estimator Python lists (reading a numpy array's elements would allocate)
    A, S, U = angles.tolist(), speeds.tolist(), tau.tolist()
    est = StateEstimator(PAPER)
    ref = StateEstimator(PAPER, FilterpyWheelEstimator(PAPER))
    for e in (est, ref):
        e.reset([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
        e.update(float(t[0]), A[0], None if angle_only else S[0], U[0])
    odo = OmniOdometry(PAPER)
    odo.reset([0.0, 0.0, 0.0], A[0])

    total = np.zeros(n, dtype=np.int64)
    kf_ns = np.zeros(n, dtype=np.int64)
    odo_ns = np.zeros(n, dtype=np.int64)
    clock = time.perf_counter_ns
    if not keep_gc:
        gc.collect()
        gc.disable()
    try:
        for k in range(n):
            a, s, tq = A[k + 1], S[k + 1], U[k]
            tk = float(t[k + 1])
            spd = None if angle_only else s
            t0 = clock()
            est.update(tk, a, spd, tq)
            t1 = clock()
            ref.update(tk, a, spd, tq)
            t2 = clock()
            odo.update(a, est.wheels.omega_l)
            t3 = clock()
            total[k] = t1 - t0
            kf_ns[k] = t2 - t1
            odo_ns[k] = t3 - t2
    finally:
        if not keep_gc:
            gc.enable()

    res: dict[str, float] = {}
    for name, arr in (("total", total), ("filterpy", kf_ns), ("odometry", odo_ns)):
        res[f"{name}_p50_us"], res[f"{name}_p99_us"] = percentiles_us(arr)
    res["speedup_p50"] = res["filterpy_p50_us"] / res["total_p50_us"]
    res["odometry_share_p50"] = res["odometry_p50_us"] / res["total_p50_us"]
    m = min(n, 500)
    spd = None if angle_only else S[-1]
    res["transient_bytes_per_update"] = _transient_bytes(est, float(t[-1]), A[-1], spd, U[-1], m)
    res["transient_bytes_filterpy"] = _transient_bytes(ref, float(t[-1]), A[-1], spd, U[-1], m)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=20_000, help="number of timed updates (default 20000)")
    ap.add_argument("--gc", action="store_true", help="leave the garbage collector enabled while timing")
    ap.add_argument("--angle-only", action="store_true", help="angle-only measurement (DJI without rpm)")
    args = ap.parse_args(argv)
    if args.updates < 100:
        ap.error("--updates must be ≥ 100")
    r = run(args.updates, args.angle_only, args.gc)
    mode = "angle only" if args.angle_only else "angle + speed"
    print(f"estimator update, {mode}, {args.updates} updates, gc {'on' if args.gc else 'off'} while timing")
    print(f"  in place  p50 {r['total_p50_us']:7.1f} µs   p99 {r['total_p99_us']:7.1f} µs   (3 filters + odometry)")
    print(f"  filterpy  p50 {r['filterpy_p50_us']:7.1f} µs   p99 {r['filterpy_p99_us']:7.1f} µs   (same, filterpy)")
    print(f"  odometry  p50 {r['odometry_p50_us']:7.1f} µs   p99 {r['odometry_p99_us']:7.1f} µs")
    print(f"  filterpy / in place: {r['speedup_p50']:.1f}× (p50); odometry's share of the update "
          f"{r['odometry_share_p50']:.2f}")
    print(f"  transient allocation per update: {r['transient_bytes_per_update']:.0f} B in place, "
          f"{r['transient_bytes_filterpy']:.0f} B with filterpy (its per-call arrays)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
