"""The real-time budget, before and after, with this machine's floor measured in the same run (issue 9).

One command prints the whole table (≈ 6 min; nothing else should run on the machine meanwhile)::

    .venv/bin/python tools/bench_loop.py                 # before = e53f85d (a throwaway git worktree)
    .venv/bin/python tools/bench_loop.py --outcomes      # + the realtime outcomes (≈ 10 min more)

Each row is an ``omr hil`` command run from the *before* tree and from this tree, back to back (the before
tree is ``git worktree add --detach /tmp/omr-bench-base-<sha> <sha>``, run with PYTHONPATH pointing there):

* in-process DJI 1 kHz (``config/hil-dji-1khz.yaml``) and ODrive 1 kHz (``config/paper.yaml --protocol odrive
  --clock realtime``), 20 s: deadline misses, step p50/p99, phases p50 (collect / estimate / control / send);
* ``config/paper.yaml --protocol dji --clock realtime`` and ``… odrive … --faults malformed-frames``: the same
  and how the run ended;
* the plant in its own process through the socketcand hub (``--bus socketcand``), DJI 1 kHz.

The work floor: the estimator's update and the controller's step alone in a process, timed back to back,
then once per period of a bare 1 kHz SCHED_FIFO loop (and of one that spins through the whole period). Their
ratio, periodic ÷ back to back (the "cold-cycle factor", 1.7–3.2 on this VM), is what a cycle that follows a
sleep costs here whatever the code does: caches, TLB and a vCPU the hypervisor may have lent out are cold after
0.8 ms idle. Measured at the start and at the end of the run.

The floor: a bare 1 kHz loop on the same deadline clock with no work at all, SCHED_FIFO (and SCHED_OTHER, what
an ``omr hil`` loop runs under unless ``loop.sched_fifo`` is set), measured at the start and at the end of the
run; every miss % is also given as a ratio to the FIFO floor's. A deadline miss is a cycle whose work ended
after the next deadline (``DeadlineClock``): a stall of 50 ms is one miss and 49 skipped periods.

``--outcomes`` (this tree only unless ``--outcomes-before``): ``omr hil --config config/paper.yaml --protocol P
--clock realtime --duration 10`` five times per protocol, and every ``config/faults/*.yaml`` five times on the
realtime virtual bus with paper.yaml, each judged against the scenario's ``expected:`` block.

Not a test: figures drift with the machine's load; the ratios measured in one run hold better.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BASE_SHA = "e53f85d"

#: (key, label, omr hil arguments); every run adds --duration, --no-figures and --out
ROWS: list[tuple[str, str, list[str]]] = [
    ("dji-inproc", "in-process DJI 1 kHz (hil-dji-1khz.yaml)", ["--config", "config/hil-dji-1khz.yaml"]),
    ("odrive-inproc", "in-process ODrive 1 kHz (paper.yaml, 20 ms timeout)",
     ["--config", "config/paper.yaml", "--protocol", "odrive", "--clock", "realtime"]),
    ("dji-paper", "paper.yaml --protocol dji --clock realtime",
     ["--config", "config/paper.yaml", "--protocol", "dji", "--clock", "realtime"]),
    ("odrive-malformed", "paper.yaml odrive realtime + malformed-frames",
     ["--config", "config/paper.yaml", "--protocol", "odrive", "--clock", "realtime",
      "--faults", "config/faults/malformed-frames.yaml"]),
    ("dji-socketcand", "plant in its own process, socketcand hub, DJI 1 kHz",
     ["--config", "config/hil-dji-1khz.yaml", "--bus", "socketcand"]),
]


# --------------------------------------------------------------------------------------------------
# The floor: a bare 1 kHz loop (run in a child process: python tools/bench_loop.py --floor fifo|other)
# --------------------------------------------------------------------------------------------------


def _quiet_process(fifo: bool) -> str:
    """SCHED_FIFO 50 if ``fifo`` (the loop's default priority), the garbage collector frozen and off, as in the
    loop; returns whether FIFO was granted ("yes", "no", "refused (…)")."""
    import gc

    got = "no"
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            got = "yes"
        except (PermissionError, OSError) as e:
            got = f"refused ({e})"
    gc.collect()
    gc.freeze()
    gc.disable()
    return got


def floor(policy: str, duration: float) -> dict[str, Any]:
    """A 1 kHz loop doing nothing on the loop's own DeadlineClock; SCHED_FIFO 50 if ``policy == 'fifo'``."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from firmware_py.timing import DeadlineClock, LoopStats

    fifo = _quiet_process(policy == "fifo")
    n = round(duration * 1000)
    stats = LoopStats(n + 10)
    clock = DeadlineClock(1e-3, spin_s=2e-4, stats=stats)
    clock.start()
    while clock.kf < n:
        clock.wait()
    cycles = stats.cycles
    gaps = np.diff(stats.t_wake[: min(cycles, len(stats.t_wake))])
    return {
        "policy": policy, "sched_fifo": fifo, "cycles": cycles, "misses": clock.misses, "skipped": clock.skipped,
        "miss_pct": 100.0 * clock.misses / max(cycles, 1),
        "lateness_p99_us": float(np.percentile(stats.lateness_s[:cycles], 99) * 1e6),
        "max_gap_ms": float((gaps.max() - 1e-3) * 1e3) if len(gaps) else 0.0,
        "gaps_over_ms": {str(t): int((gaps - 1e-3 > t * 1e-3).sum()) for t in (1, 5, 20, 50)},
    }


def work_floor(duration: float) -> dict[str, Any]:
    """The same work — the controller's step (blf-dsc) and the estimator's update, on hil-dji-1khz.yaml — timed
    back to back and once per period of a bare 1 kHz SCHED_FIFO loop (the loop's DeadlineClock, its spin), with
    no plant, no bus and nothing else in the process. On this VM a cycle that follows a sleep runs on cold caches
    (and a vCPU the hypervisor may have given away): the ratio periodic ÷ back-to-back is that cost, the floor
    of any in-loop phase figure."""
    import numpy as np

    sys.path.insert(0, str(ROOT))
    from firmware_py.config import load_config
    from firmware_py.controllers import CONTROLLERS
    from firmware_py.runtime import make_estimator
    from firmware_py.timing import DeadlineClock

    cfg = load_config(ROOT / "config" / "hil-dji-1khz.yaml")
    ctrl = CONTROLLERS["blf-dsc"](cfg)
    ctrl.reset()
    est = make_estimator(cfg)
    est.reset(cfg.initial.x1, cfg.initial.x2)
    xd, vd = ctrl.ref.evaluate(0.5)
    x1, x2 = [v + 1e-3 for v in xd], list(vd)  # near the reference: a full step, no breach
    angle, speed, tau, fresh = [0.0] * 3, [0.0] * 3, [0.0] * 3, [True] * 3
    fifo = _quiet_process(True)
    perf = time.perf_counter
    n = max(round(duration * 1000 / 2), 100)
    res: dict[str, Any] = {"sched_fifo": fifo, "cycles": n}
    # periodic: the loop's own spin (loop.spin_s) before each deadline; periodic_spin: spinning through the
    # whole period, never sleeping (the vCPU never idles)
    for mode in ("back_to_back", "periodic", "periodic_spin"):
        t_c, t_e = np.empty(n), np.empty(n)
        clock = DeadlineClock(1e-3, spin_s=0.95e-3 if mode == "periodic_spin" else cfg.loop.spin_s)
        clock.start()
        t_est = 0.0
        for k in range(n):
            if mode != "back_to_back":
                clock.wait()
            t_est += 1e-3
            angle[0] = angle[1] = angle[2] = 2.0 * t_est  # the wheels turning at 2 rad/s
            speed[0] = speed[1] = speed[2] = 2.0
            t0 = perf()
            est.update(t_est, angle, speed, tau, fresh)
            t1 = perf()
            ctrl.step(0.5, x1, x2, 1e-3)
            t2 = perf()
            t_e[k], t_c[k] = t1 - t0, t2 - t1
        assert not ctrl.breach
        res[mode] = {"estimate_p50": float(np.percentile(t_e, 50) * 1e6),
                     "control_p50": float(np.percentile(t_c, 50) * 1e6),
                     "control_p99": float(np.percentile(t_c, 99) * 1e6)}
    b, q = res["back_to_back"], res["periodic"]
    res["ratio_p50"] = (q["estimate_p50"] + q["control_p50"]) / (b["estimate_p50"] + b["control_p50"])
    return res


def run_floor(policy: str, duration: float) -> dict[str, Any]:
    p = subprocess.run([sys.executable, __file__, "--floor", policy, "--duration", f"{duration:g}"],
                       capture_output=True, text=True, timeout=duration + 60)
    if p.returncode != 0:
        return {"policy": policy, "error": p.stderr[-500:]}
    return json.loads(p.stdout)


# --------------------------------------------------------------------------------------------------
# omr hil runs
# --------------------------------------------------------------------------------------------------


def base_tree(sha: str) -> Path:
    """A detached worktree of ``sha`` under /tmp (made once, reused), its C extensions built in place."""
    path = Path(tempfile.gettempdir()) / f"omr-bench-base-{sha}"
    if not (path / "firmware_py").is_dir():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--force", str(path), sha],
                       check=True, capture_output=True)
    build_extensions_in_place(path)
    return path


def build_extensions_in_place(tree: Path) -> None:
    """Compile the tree's optional C extensions (pyproject.toml ``ext-modules``) next to their sources, as
    ``pip install -e`` would, so that a run with PYTHONPATH=tree uses them; a failed build leaves that tree on
    its pure-Python fallback (its runs say so: metrics.json ``loop.kernels``)."""
    import sysconfig

    try:
        import tomllib
    except ImportError:  # Python 3.10
        print(f"# {tree}: its C extensions are not built (reading pyproject.toml needs Python 3.11)")
        return
    exts = tomllib.loads((tree / "pyproject.toml").read_text())["tool"]["setuptools"].get("ext-modules", [])
    cc = (sysconfig.get_config_var("CC") or "cc").split()
    for e in exts:
        out = tree / (e["name"].replace(".", "/") + sysconfig.get_config_var("EXT_SUFFIX"))
        if out.exists():
            continue
        cmd = [*cc, "-shared", "-fPIC", *e.get("extra-compile-args", []), f"-I{sysconfig.get_paths()['include']}",
               *(str(tree / s) for s in e["sources"]), "-o", str(out), "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            print(f"# {tree}: {e['name']} not built ({r.stderr.strip()[:200]}): its pure-Python path runs")


def omr_hil(tree: Path, args: list[str], duration: float, out: Path) -> dict[str, Any]:
    """Run ``python -m firmware_py hil ARGS`` from ``tree`` (PYTHONPATH=tree); its metrics, or the error."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-m", "firmware_py", "hil", *args, "--duration", f"{duration:g}", "--no-figures",
           "--out", str(out)]
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=duration + 180)
    except subprocess.TimeoutExpired:
        return {"error": "timed out"}
    wall = time.monotonic() - t0
    mpath = out / "blf-dsc" / "metrics.json"
    if not mpath.is_file():
        return {"error": (p.stderr or p.stdout)[-400:].strip(), "rc": p.returncode}
    m = json.loads(mpath.read_text())
    loop = m.get("loop", {})
    steps = m.get("steps", 0)
    ph = loop.get("phase_us", {})
    s = m.get("safety", {})
    return {
        "rc": p.returncode, "wall_s": wall, "steps": steps, "expected_steps": round(duration * 1000),
        "misses": loop.get("deadline_misses"), "miss_pct": 100.0 * loop.get("deadline_misses", 0) / max(steps, 1),
        "skipped": loop.get("skipped_periods"), "rate_hz": loop.get("rate_hz"),
        "step_p50": loop.get("step_us", {}).get("p50"), "step_p99": loop.get("step_us", {}).get("p99"),
        "phases_p50": [ph.get(k, {}).get("p50") for k in ("collect", "estimate", "control", "send")],
        "phases_p99": [ph.get(k, {}).get("p99") for k in ("collect", "estimate", "control", "send")],
        "stop_reason": s.get("stop_reason"), "stop_time_s": s.get("stop_time_s"), "stop_detail": s.get("stop_detail"),
        "max_loop_gap_ms": s.get("max_loop_gap_ms"), "startup_ms": loop.get("startup_ms"),
        "max_state_ratio": m.get("max_state_ratio"), "violation_time_s": m.get("violation_time_s"),
        "gaps_over_ms": loop.get("gaps_over_ms"), "first_100_step_us": loop.get("first_100_step_us"),
    }


def _f(v: Any, fmt: str = "{:.0f}") -> str:
    return "—" if v is None else fmt.format(v)


def cell(r: dict[str, Any]) -> tuple[str, str, str, str]:
    """(misses, step p50/p99, phases p50, outcome) of one run, for the table."""
    if "error" in r:
        return ("error", "", "", r["error"].replace("\n", " ")[:60])
    ph = "/".join(_f(v) for v in r["phases_p50"])
    end = r["stop_reason"] or "?"
    if end != "completed":
        end += f" at {_f(r['stop_time_s'], '{:.2f}')} s"
    return (f"{r['misses']} ({r['miss_pct']:.2f} %)", f"{_f(r['step_p50'])} / {_f(r['step_p99'])}", ph, end)


# --------------------------------------------------------------------------------------------------
# Outcomes: paper.yaml realtime 5×, fault scenarios 5×
# --------------------------------------------------------------------------------------------------


def judge_fault(r: dict[str, Any], expected: dict[str, Any], wheel: int | None = None,
                not_before: float | None = None) -> tuple[bool, str]:
    """As the scenario's ``expected:`` says (a safe stop also naming ``wheel``, and not before ``not_before`` s of
    loop time: a stop before the fault starts is not the fault's), every bound held."""
    if "error" in r:
        return False, "error: " + r["error"][:80]
    reason = r["stop_reason"]
    held = (r.get("violation_time_s") or {}) == {"x1": 0.0, "x2": 0.0}
    if expected.get("outcome", "completes") == "completes":
        ok = reason == "completed" and r["rc"] == 0 and held
    else:
        ok = reason == expected.get("stop_reason") and r["rc"] == 1 and held
        if wheel is not None and f"wheel {wheel} " not in (r.get("stop_detail") or ""):
            ok = False
    early = (not_before is not None and reason != "completed" and r.get("stop_time_s") is not None
             and r["stop_time_s"] < not_before)
    ok = ok and not early
    what = reason if reason == "completed" else f"{reason} at {_f(r['stop_time_s'], '{:.3f}')} s"
    return ok, what + ("" if held else " (a bound was crossed)") + (" (before the fault)" if early else "")


def outcomes(tree: Path, tmp: Path, runs: int, duration: float, label: str) -> list[str]:
    import yaml

    lines = [f"### Realtime outcomes ({label}: {tree})", "",
             "| command | expected | outcomes | as expected |", "|---|---|---|---|"]
    for proto in ("odrive", "dji"):
        res = []
        for k in range(runs):
            r = omr_hil(tree, ["--config", "config/paper.yaml", "--protocol", proto, "--clock", "realtime"],
                        duration, tmp / f"{label}-paper-{proto}-{k}")
            ok, what = judge_fault(r, {"outcome": "completes"})
            res.append((ok, what + ("" if "error" in r else f", {r['miss_pct']:.1f} % misses")))
        lines.append(f"| paper.yaml --protocol {proto} --clock realtime --duration {duration:g} | completes | "
                     + "; ".join(w for _, w in res) + f" | {sum(ok for ok, _ in res)}/{runs} |")
    for f in sorted((tree / "config" / "faults").glob("*.yaml")):
        data = yaml.safe_load(f.read_text()) or {}
        exp = data.get("expected", {})
        wheel = None  # the wheel a safe stop must name (bus-silence: the first in order)
        not_before = None  # a safe stop comes after the fault starts (the loop's clock runs ≈ 0.3 s behind the
        # plant's, which starts at the first torque: 0.5 s of slack)
        if exp.get("outcome") == "safe_stop":
            wheel = next((data[k]["wheel"] for k in ("wheel_dropout", "driver_error") if k in data), 0)
            starts = [v.get(k) for v in data.values() if isinstance(v, dict) for k in ("start_s", "at_s")]
            starts = [float(x) for x in starts if isinstance(x, (int, float))]
            not_before = min(starts) - 0.5 if starts else None
        res = []
        for k in range(runs):
            r = omr_hil(tree, ["--config", "config/paper.yaml", "--clock", "realtime", "--faults",
                               f"config/faults/{f.name}"], duration, tmp / f"{label}-{f.stem}-{k}")
            ok, what = judge_fault(r, exp, wheel, not_before)
            res.append((ok, what + ("" if "error" in r else f", {r['miss_pct']:.1f} % misses")))
        want = exp.get("outcome", "completes") + (f" ({exp['stop_reason']})" if exp.get("stop_reason") else "")
        lines.append(f"| faults/{f.name} (odrive, realtime, {duration:g} s) | {want} | "
                     + "; ".join(w for _, w in res) + f" | {sum(ok for ok, _ in res)}/{runs} |")
    return lines


# --------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per timed run (default 20)")
    ap.add_argument("--base", default=BASE_SHA, help=f"the 'before' commit (default {BASE_SHA})")
    ap.add_argument("--base-tree", type=Path, default=None, help="use this checkout as 'before' instead")
    ap.add_argument("--rows", default=",".join(k for k, _, _ in ROWS),
                    help="comma-separated subset of: " + ", ".join(k for k, _, _ in ROWS))
    ap.add_argument("--no-before", action="store_true", help="only this tree")
    ap.add_argument("--outcomes", action="store_true", help="also the realtime outcomes (5 runs each)")
    ap.add_argument("--outcomes-before", action="store_true", help="the outcomes of the before tree as well")
    ap.add_argument("--runs", type=int, default=5, help="runs per outcome (default 5)")
    ap.add_argument("--json", type=Path, default=None, help="also write every figure here")
    ap.add_argument("--floor", choices=("fifo", "other", "work"),
                    help="measure one floor alone and print its JSON (with --duration)")
    a = ap.parse_args(argv)
    if a.floor:
        print(json.dumps(work_floor(a.duration) if a.floor == "work" else floor(a.floor, a.duration)))
        return 0
    keys = [k for k in a.rows.split(",") if k]
    unknown = set(keys) - {k for k, _, _ in ROWS}
    if unknown:
        ap.error(f"--rows: unknown {', '.join(sorted(unknown))}")
    after = ROOT
    before = None if a.no_before else (a.base_tree or base_tree(a.base))
    tmp = Path(tempfile.mkdtemp(prefix="omr-bench-loop-"))
    load = os.getloadavg()
    print(f"# tools/bench_loop.py — {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPUs, load average "
          f"{load[0]:.2f} at the start; before = {before or '—'}, after = {after}; {a.duration:g} s per run",
          flush=True)
    report: dict[str, Any] = {"load_start": load, "duration_s": a.duration, "before": str(before), "rows": {}}
    floors = [run_floor("fifo", a.duration), run_floor("other", a.duration)]
    works = [run_floor("work", a.duration)]
    for key, label, args in ROWS:
        if key not in keys:
            continue
        row: dict[str, Any] = {"label": label, "args": args}
        for name, tree in (("before", before), ("after", after)):
            if tree is not None:
                row[name] = omr_hil(tree, args, a.duration, tmp / f"{name}-{key}")
                print(f"  {key} {name}: {cell(row[name])}", file=sys.stderr, flush=True)
        report["rows"][key] = row
    floors += [run_floor("fifo", a.duration), run_floor("other", a.duration)]
    works.append(run_floor("work", a.duration))
    report["floors"] = floors
    report["work_floors"] = works
    report["load_end"] = os.getloadavg()

    fifo = [f for f in floors if f.get("policy") == "fifo" and "miss_pct" in f]
    floor_pct = sum(f["miss_pct"] for f in fifo) / len(fifo) if fifo else None
    out = ["", "| run | before: misses | step p50/p99 µs | phases p50 µs (c/e/c/s) | end "
           "| after: misses | step p50/p99 µs | phases p50 µs (c/e/c/s) | end | after / floor |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for row in report["rows"].values():
        b = cell(row["before"]) if "before" in row else ("—",) * 4
        c = cell(row["after"])
        r = row["after"]
        ratio = (f"{r['miss_pct'] / floor_pct:.1f}×" if floor_pct and "miss_pct" in r and floor_pct > 0
                 else "—")
        out.append(f"| {row['label']} | " + " | ".join(b) + " | " + " | ".join(c) + f" | {ratio} |")
    for f in floors:
        if "error" in f:
            out.append(f"| floor {f['policy']}: error {f['error'][:60]} |")
            continue
        out.append(f"| floor: bare 1 kHz loop, SCHED_{f['policy'].upper()} (fifo: {f['sched_fifo']}) | "
                   f"{f['misses']} ({f['miss_pct']:.2f} %) | lateness p99 {f['lateness_p99_us']:.0f} µs | "
                   f"max gap {f['max_gap_ms']:.1f} ms | gaps > 1/5/20/50 ms: "
                   + "/".join(str(v) for v in f["gaps_over_ms"].values()) + " | | | | | |")
    for w in works:
        if "error" in w:
            out.append(f"| work floor: error {w['error'][:60]} |")
            continue
        b, q, sp = w["back_to_back"], w["periodic"], w["periodic_spin"]
        out.append(f"| floor: estimator + controller step alone, back to back → once per 1 kHz period "
                   f"(→ spinning the whole period) (fifo: {w['sched_fifo']}) | estimate p50 {b['estimate_p50']:.0f} → "
                   f"{q['estimate_p50']:.0f} ({sp['estimate_p50']:.0f}) µs | control p50 {b['control_p50']:.0f} → "
                   f"{q['control_p50']:.0f} ({sp['control_p50']:.0f}) µs | control p99 {b['control_p99']:.0f} → "
                   f"{q['control_p99']:.0f} ({sp['control_p99']:.0f}) µs | cold-cycle factor {w['ratio_p50']:.2f}× "
                   "| | | | | |")
    est = [report["rows"][k]["after"]["phases_p50"][1] for k in report["rows"]
           if "phases_p50" in report["rows"][k].get("after", {})]
    for key, row in report["rows"].items():
        r = row.get("after", {})
        su, f100 = r.get("startup_ms"), r.get("first_100_step_us")
        if su and f100:
            out.append(f"start-up, after, {key}: gc.collect + freeze {su['gc']:.0f} ms, first cycle "
                       f"{su['total']:.0f} ms after run(); first 100 cycles' step p50 {f100['p50']:.0f} µs, "
                       f"max {f100['max']:.0f} µs")
    out += ["", f"load average at the end {report['load_end'][0]:.2f}; estimator (3 wheels) p50 in the loop, after: "
            + ", ".join(_f(v) for v in est) + " µs (target ≤ 25)",
            "targets: in-process 1 kHz step p50 ≤ 100 µs, p99 ≤ 300 µs; misses < 0.5 % in process, < 1 % with the "
            "plant in its own process (20 s runs, quiet machine)"]
    if a.outcomes:
        trees = [("after", after)] + ([("before", before)] if a.outcomes_before and before else [])
        for label, tree in trees:
            out += ["", *outcomes(tree, tmp, a.runs, 10.0, label)]
    print("\n".join(out))
    if a.json:
        a.json.write_text(json.dumps(report, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
