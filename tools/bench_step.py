"""Benchmark: controller step time (p50/p99) of each controller, and what the eq. 26 step spends it on.

Not a test: prints figures measured in this one run, with ratios (step / control period, each block's share)
that stay meaningful on a shared, noisy machine. Usage: ``python tools/bench_step.py [--steps N]``.
"""

from __future__ import annotations

import argparse
import gc
import time
from pathlib import Path

import numpy as np

from firmware_py import kernels
from firmware_py.config import load_config
from firmware_py.controllers import CONTROLLERS, make_controller
from hil.sim import simulate

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law


def _make(name: str, cfg, compiled: bool):
    """Controller ``name``, with the compiled kernels (where built) or on the pure-Python blocks."""
    if compiled:
        return make_controller(name, cfg)
    saved, kernels.c = kernels.c, None
    try:
        return make_controller(name, cfg)
    finally:
        kernels.c = saved


def time_steps(name: str, cfg, t: np.ndarray, X1: np.ndarray, X2: np.ndarray, compiled: bool = True) -> np.ndarray:
    """Per-step wall times [µs] of controller ``name`` replaying a recorded trajectory."""
    c = _make(name, cfg, compiled)
    x1, x2 = np.empty(3), np.empty(3)
    n = len(t)
    dt = np.empty(n)
    clock = time.perf_counter
    step = c.step
    gc.disable()
    try:
        for k in range(n):
            x1[:] = X1[k]
            x2[:] = X2[k]
            t0 = clock()
            step(t[k], x1, x2)
            dt[k] = clock() - t0
    finally:
        gc.enable()
    return dt * 1e6


def time_blocks(cfg, X2: np.ndarray, reps: int) -> dict[str, float]:
    """Median µs of the eq. 26 blocks in isolation (the pure-Python blocks)."""
    c = _make("blf-dsc", cfg, False)
    out: dict[str, float] = {}
    clock = time.perf_counter
    x2 = X2[len(X2) // 2].copy()
    s = np.array([0.1, -0.2, 0.05])

    def med(fn) -> float:
        ts = []
        for _ in range(reps):
            t0 = clock()
            fn()
            ts.append(clock() - t0)
        return float(np.median(ts) * 1e6)

    k = [0]
    alphas = ([0.17, 0.105, 0.09], [0.1702, 0.1049, 0.0901])  # a moving α: the sign branches alternate

    def diff_step() -> None:
        k[0] ^= 1
        c.diff.update(alphas[k[0]], cfg.sim.Ts)

    out["differentiator (10 sub-steps × 3)"] = med(diff_step)
    out["RBF basis S(x2)"] = med(lambda: c.net.basis(x2))
    out["RBF output Ŵᵀ S"] = med(c.net.output)
    out["adaptive law eq. 29"] = med(lambda: c.net.adapt(s, 1.0, 0.2, 1e-3))
    out["G⁻¹(θ) u"] = med(lambda: c.model.g_inv_apply(0.3, 0.1, 0.2, 0.3))
    out["auxiliary system eq. 23"] = med(lambda: c.aux.update(0.3, 0.1, 0.0, -0.1, 1e-3))
    out["reference x1d(t)"] = med(lambda: c.ref.evaluate(1.234))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=20000)
    a = ap.parse_args()
    cfg = load_config(PAPER_YAML)
    r = simulate(cfg, "blf-dsc", duration=a.steps * cfg.sim.Ts)
    t, X1, X2 = r.t.copy(), r.x1.copy(), r.x2.copy()
    period_us = cfg.sim.Ts * 1e6
    print(f"controller step time over {len(t)} steps of the paper scenario (replayed states), "
          f"control period {period_us:.0f} µs")
    print(f"compiled kernels: {'built' if kernels.c is not None else 'not built (or OMR_PURE_PYTHON set)'}")
    print(f"{'controller':<15}{'arithmetic':<12}{'p50 µs':>9}{'p99 µs':>9}{'max µs':>9}{'p50/period':>12}")
    res = {}
    for name in CONTROLLERS:
        has_kernel = kernels.c is not None and hasattr(CONTROLLERS[name], "_core_params")  # (PD has none)
        for compiled in ((True, False) if has_kernel else (False,)):
            time_steps(name, cfg, t[:2000], X1[:2000], X2[:2000], compiled)  # warm-up
            dt = time_steps(name, cfg, t, X1, X2, compiled)
            res[name, compiled] = dt
            p50, p99 = np.percentile(dt, [50, 99])
            label = "C" if compiled else "Python"
            print(f"{name:<15}{label:<12}{p50:>9.1f}{p99:>9.1f}{dt.max():>9.1f}{p50 / period_us:>11.1%}")
    if kernels.c is not None:
        r = np.median(res["blf-dsc", False]) / np.median(res["blf-dsc", True])
        print(f"blf-dsc step, Python / C (p50): {r:.1f}×")
    blocks = time_blocks(cfg, X2, 5000)
    p50 = float(np.median(res["blf-dsc", False]))
    print(f"\neq. 26 step on the pure-Python blocks, breakdown (block medians in isolation; share of the "
          f"{p50:.1f} µs step median):")
    for k, v in blocks.items():
        print(f"  {k:<36}{v:>7.2f} µs  {v / p50:>6.1%}")
    print(f"  {'rest (errors, law, saturation, logging)':<36}{p50 - sum(blocks.values()):>7.2f} µs  "
          f"{1 - sum(blocks.values()) / p50:>6.1%}")
    print(f"\nratio blf-dsc / pd step, both in Python (p50): "
          f"{np.median(res['blf-dsc', False]) / np.median(res['pd', False]):.2f}×")


if __name__ == "__main__":
    main()
