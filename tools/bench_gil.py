"""The GIL in a realtime in-process HIL: the plant thread's share, the switch interval, the plant in a process.

Runs ``omr hil`` realtime (paper.yaml at 1 kHz, 20 ms feedback timeout) in this process, one configuration
after the other, and prints per run: deadline misses, step p50/p99, the collect and control phases, and the
CPU time of the loop's thread and of the plant's thread as a share of the wall time (``time.thread_time``).

* ``hil.switch_interval_s`` 5 ms (Python's default), 0.5 ms (this project's default), 0.1 ms: how long a thread
  that wants the GIL waits for the other before it is handed over;
* the plant run inline after each send, without a thread (no GIL contention at all: the reference);
* the plant in its own process on the socketcand hub (no GIL shared, a hub and TCP in between).

Usage: ``python tools/bench_gil.py [--duration 10] [--protocol odrive|dji]``. Figures drift with the machine's
load; compare the rows of one run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hil.plant_sim as plant_sim
from firmware_py.config import load_config
from hil.runner import HILOptions, run_hil

ROOT = Path(__file__).resolve().parents[1]


def _measure_plant_thread() -> dict[str, float]:
    """Wrap PlantSimulator.run_realtime to record the plant thread's CPU time."""
    box: dict[str, float] = {}
    orig = plant_sim.PlantSimulator.run_realtime

    def run_realtime(self, *a, **k):  # type: ignore[no-untyped-def]
        c0, w0 = time.thread_time(), time.perf_counter()
        try:
            return orig(self, *a, **k)
        finally:
            box["plant_cpu_s"] = time.thread_time() - c0
            box["plant_wall_s"] = time.perf_counter() - w0

    plant_sim.PlantSimulator.run_realtime = run_realtime  # type: ignore[method-assign]
    box["_orig"] = orig  # type: ignore[assignment]
    return box


def one(label: str, cfg, bus: str, duration: float, out: Path) -> str:
    box = _measure_plant_thread()
    c0 = time.thread_time()
    try:
        m, _ = run_hil(cfg, HILOptions(bus=bus, clock="realtime", duration=duration, out=out, figures=False))
    finally:
        plant_sim.PlantSimulator.run_realtime = box.pop("_orig")  # type: ignore[method-assign,assignment]
    loop_cpu = time.thread_time() - c0
    lp, s = m["loop"], m["safety"]
    wall = lp["wall_s"]
    ph = lp["phase_us"]
    plant = f"{100 * box['plant_cpu_s'] / box['plant_wall_s']:.1f} %" if "plant_cpu_s" in box else "(process)"
    return (f"| {label} | {lp['deadline_misses']} ({100 * lp['deadline_misses'] / max(m['steps'], 1):.2f} %) | "
            f"{lp['step_us']['p50']:.0f} / {lp['step_us']['p99']:.0f} | {ph['collect']['p50']:.0f} / "
            f"{ph['control']['p50']:.0f} | {100 * loop_cpu / wall:.0f} % | {plant} | {s['stop_reason']} |")


def inline(cfg, duration: float) -> str:
    """The plant inline after each send (no thread): the loop and plant of tests/test_alloc.py, realtime."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_alloc import build_loop  # the runner's objects, the plant interleaved

    loop, probe, closers = build_loop(cfg.motors.protocol, "blf-dsc", with_log=False)
    loop.clock_mode = "realtime"
    loop.after_send = probe.plant_cycle
    c0, w0 = time.thread_time(), time.perf_counter()
    try:
        res = loop.run(duration)
    finally:
        for c in closers:
            if c is not None:
                c.shutdown()
    share = (time.thread_time() - c0) / (time.perf_counter() - w0)
    tel, cols = res.telemetry, list(res.columns)
    import numpy as np

    col = np.percentile(tel[:, cols.index("us_collect")], 50)
    ctl = np.percentile(tel[:, cols.index("us_control")], 50)
    t = res.timing
    return (f"| plant inline after each send, no thread (step includes the plant) | {t['deadline_misses']} "
            f"({100 * t['deadline_misses'] / max(res.cycles, 1):.2f} %) | {t['step_us']['p50']:.0f} / "
            f"{t['step_us']['p99']:.0f} | {col:.0f} / {ctl:.0f} | {100 * share:.0f} % (with the plant) | — | "
            f"{loop.safety.stop_reason} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--protocol", choices=("odrive", "dji"), default="odrive")
    a = ap.parse_args(argv)
    base = load_config(ROOT / "config" / "paper.yaml")
    base = replace(base, motors=replace(base.motors, protocol=a.protocol), loop=replace(base.loop, clock="realtime"))
    tmp = Path(tempfile.mkdtemp(prefix="omr-bench-gil-"))
    rows = ["| run | misses | step p50 / p99 µs | collect / control p50 µs | loop thread CPU | plant thread CPU "
            "| end |", "|---|---|---|---|---|---|---|"]
    for label, si in (("plant thread, switch interval 5 ms (Python's default)", 0.005),
                      ("plant thread, switch interval 0.5 ms (default here)", 0.0005),
                      ("plant thread, switch interval 0.1 ms", 0.0001)):
        cfg = replace(base, hil=replace(base.hil, switch_interval_s=si))
        rows.append(one(label, cfg, "virtual", a.duration, tmp / f"si{si}"))
        print(rows[-1], file=sys.stderr, flush=True)
    rows.append(inline(base, a.duration))
    rows.append(one("plant in its own process (socketcand hub)", base, "socketcand", a.duration, tmp / "scd"))
    print(f"# tools/bench_gil.py — {a.protocol}, 1 kHz, {a.duration:g} s per run, {time.strftime('%Y-%m-%d %H:%M')}")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
