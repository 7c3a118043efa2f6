"""Benchmark: ``omr sim`` speed, whole process, against real time; and the time the figures add.

Runs the real console entry point in fresh processes (imports included), in one session so the ratios are
comparable. Usage: ``python tools/bench_sim.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(args: list[str]) -> float:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "firmware_py", *args, "--out", d], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    horizon = 50.0
    print(f"omr sim of the {horizon:g} s paper scenario, whole process, best / median of {a.repeat}:")
    rows = {}
    for label, args in (
        ("blf-dsc --no-figures", ["sim", "--controller", "blf-dsc", "--no-figures"]),
        ("quadratic-dsc --no-figures", ["sim", "--controller", "quadratic-dsc", "--no-figures"]),
        ("pd --no-figures", ["sim", "--controller", "pd", "--no-figures"]),
        ("blf-dsc with figures", ["sim", "--controller", "blf-dsc"]),
        ("all --no-figures", ["sim", "--controller", "all", "--no-figures"]),
        ("all with figures", ["sim", "--controller", "all"]),
    ):
        ts = [run(args) for _ in range(a.repeat)]
        rows[label] = ts
        n = 3 if label.startswith("all") else 1
        print(f"  {label:<28} best {min(ts):6.2f} s  median {statistics.median(ts):6.2f} s  "
              f"→ {n * horizon / min(ts):6.1f}× real time")
    t_fig = min(rows["blf-dsc with figures"]) - min(rows["blf-dsc --no-figures"])
    t_fig_all = min(rows["all with figures"]) - min(rows["all --no-figures"])
    print(f"figures add {t_fig:.2f} s for one controller ({t_fig / min(rows['blf-dsc --no-figures']):.1f}× the "
          f"run), {t_fig_all:.2f} s for all three incl. comparison figures")


if __name__ == "__main__":
    main()
