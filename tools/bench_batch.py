"""Benchmark: evaluations per minute of the batched lockstep evaluator (``omr tune`` / ``omr robust``).

Runs the scenario of a config (default: the embedded default, 50 s on measured signals) for K candidates per batch
on J worker processes and prints evaluations per minute (wall clock) and per CPU-minute, next to one scalar
``omr hil``-equivalent evaluation for the ratio. The machine is shared and noisy: compare the ratios of one run.

    python tools/bench_batch.py [--config F] [--batch K] [--jobs J] [--duration S] [--batches B] [--no-scalar]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.config import load_config
from tools.batch.evaluate import evaluate, evaluate_many, make_pool


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--batch", type=int, default=128, help="candidates per batch (default 128)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    ap.add_argument("--duration", type=float, default=None, help="scenario length [s] (default sim.horizon)")
    ap.add_argument("--batches", type=int, default=0, help="batches in all (default: one per job)")
    ap.add_argument("--no-scalar", action="store_true", help="skip the single-candidate reference run")
    a = ap.parse_args()
    cfg = load_config(a.config)
    dur = a.duration if a.duration is not None else cfg.sim.horizon
    nb = a.batches or a.jobs
    n = nb * a.batch
    print(f"scenario {cfg.source}: {dur:g} s at Ts = {cfg.sim.Ts * 1e3:g} ms, {n} candidates, batches of "
          f"{a.batch} on {a.jobs} process(es); machine load {os.getloadavg()[0]:.2f}")
    if not a.no_scalar:
        c0, w0 = time.process_time(), time.perf_counter()
        evaluate([cfg], duration=dur)
        w1, c1 = time.perf_counter() - w0, time.process_time() - c0
        print(f"one candidate (K = 1): {w1:.2f} s wall, {c1:.2f} s CPU → {60.0 / w1:.0f} evaluations/min")
    with make_pool(a.jobs) as pool:
        list(pool.map(int, range(a.jobs)))  # start the workers before the clock
        w0 = time.perf_counter()
        evaluate_many([cfg] * n, duration=dur, batch=a.batch, pool=pool)
        wall = time.perf_counter() - w0
    print(f"batched: {n} evaluations in {wall:.1f} s wall → {60.0 * n / wall:.0f} evaluations/min "
          f"({60.0 * n / wall / a.jobs:.0f} per process)")


if __name__ == "__main__":
    main()
