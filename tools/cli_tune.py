"""``omr tune`` and ``omr robust``: gain tuning (Optuna) and Monte Carlo on the batched lockstep loop."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path
from typing import Any


def _default_space() -> Path:
    from firmware_py.config import shipped_config

    return shipped_config("tuning.yaml")


def add_parsers(sub: Any) -> None:
    """Register ``tune`` and ``robust`` on the ``omr`` parser."""
    t = sub.add_parser("tune", help="tune gains on measured signals (Optuna; pip install '.[tune]')",
                       description="Multi-objective gain tuning (tracking error, Σ|Δτ| per second, constraint "
                                   "margin) on the batched lockstep loop: plant, drives' quantisation, estimator, "
                                   "controller. Writes DIR/best.yaml, DIR/report.md and figures.")
    t.add_argument("--config", type=Path, default=None, help="base config (default: the embedded default)")
    t.add_argument("--space", type=Path, default=None, help="search space YAML (default: config/tuning.yaml)")
    t.add_argument("--trials", type=int, required=True, help="trials in the study (its total, over all workers)")
    t.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="evaluation processes (default: cores)")
    t.add_argument("--storage", default=None,
                   help="Optuna RDB URL shared by workers (e.g. postgresql://user@host/db); "
                        "default sqlite DIR/study.db")
    t.add_argument("--study", default="omr-tune", help="study name (default omr-tune)")
    t.add_argument("--out", type=Path, default=Path("out/tune"), help="output folder (default out/tune)")
    t.add_argument("--robust", type=int, default=0, metavar="K",
                   help="evaluate each trial on K sampled plants (omr robust) and optimise a quantile")
    t.add_argument("--quantile", type=float, default=None,
                   help="quantile of the variants' objectives (default 0.9 with --robust, else 1 = worst)")
    t.add_argument("--protocol", default=None, help="odrive, dji or odrive,dji (default: config motors.protocol)")
    t.add_argument("--duration", type=float, default=None, help="scenario length [s] (default sim.horizon)")
    t.add_argument("--batch", type=int, default=None, help="trials per evaluation process and round")
    t.add_argument("--sampler", choices=("tpe", "nsga2", "random"), default="tpe")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--no-progress", action="store_true", help="no progress bar (default: on a terminal)")

    r = sub.add_parser("robust", help="Monte Carlo over plant uncertainty on measured signals",
                       description="Samples friction, mass, inertia, wheel radius, disturbance, encoder noise "
                                   "and the initial state; writes DIR/robust.json and DIR/robust.png.")
    r.add_argument("--config", type=Path, default=None, help="config (default: the embedded default)")
    r.add_argument("--samples", type=int, default=200)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--out", type=Path, default=Path("out/robust"))
    r.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    r.add_argument("--protocol", choices=("odrive", "dji"), default=None)
    r.add_argument("--duration", type=float, default=None, help="scenario length [s] (default sim.horizon)")
    r.add_argument("--no-figures", action="store_true")


def _command_line(a: argparse.Namespace, space: Path) -> str:
    """The ``omr tune`` command these options amount to (for the headers of best.yaml and report.md)."""
    parts = ["omr", "tune"]
    if a.config is not None:
        parts += ["--config", str(a.config)]
    parts += ["--space", str(space), "--trials", str(a.trials)]
    for opt, val, default in (("--protocol", a.protocol, None), ("--robust", a.robust, 0),
                              ("--quantile", a.quantile, None), ("--duration", a.duration, None),
                              ("--sampler", a.sampler, "tpe"), ("--seed", a.seed, 0), ("--study", a.study, "omr-tune"),
                              ("--storage", a.storage, None), ("--out", a.out, Path("out/tune"))):
        if val != default:
            parts += [opt, str(val)]
    return " ".join(shlex.quote(x) for x in parts)


def cmd_tune(a: argparse.Namespace) -> int:
    from tools.cli import UsageError
    from tools.tune import TuneError, TuneOptions, run_tune

    if a.duration is not None and not a.duration > 0:
        raise UsageError(f"--duration: must be > 0 s, got {a.duration:g}")
    space = a.space or _default_space()
    if not space.is_file():
        raise UsageError(f"--space {space}: no such file")
    protocols = tuple(p.strip() for p in a.protocol.split(",") if p.strip()) if a.protocol else ()
    o = TuneOptions(config=a.config, space=space, trials=a.trials, out=a.out, jobs=a.jobs, storage=a.storage,
                    study=a.study, robust=a.robust, quantile=a.quantile, protocols=protocols,
                    duration=a.duration, batch=a.batch, sampler=a.sampler, seed=a.seed,
                    progress=False if a.no_progress else None,
                    command=_command_line(a, space))
    try:
        r = run_tune(o)
    except TuneError as e:
        raise UsageError(str(e)) from None
    t = r["trials"]
    print(f"study {r['study']}: {t['total']} trials, {t['feasible']} feasible, {t['infeasible']} infeasible runs, "
          f"{t['pruned_infeasible_config']} infeasible configs; Pareto front of {len(r['pareto_front'])}")
    rate = r["this_process"]["evaluations_per_minute"]
    if rate:
        print(f"this process: {r['this_process']['evaluations']} evaluations, {rate:.0f} evaluations/min")
    for lab in ("baseline", "best"):
        s = r[lab]
        if s and s["values"]:
            v = s["values"]
            print(f"{lab:8} trial {s['trial']:>4}: tracking error {v['tracking_error']:.3f} mm/mrad, "
                  f"tv_rate {v['tv_rate']:.1f} N·m/s, margin {v['margin']:.3f}")
    if r.get("best_yaml"):
        print(f"best: {r['best_yaml']}; report: {a.out}/report.md, history.png, pareto.png, importances.png")
        return 0
    print("no feasible trial yet: no best.yaml", file=sys.stderr)
    return 1


def cmd_robust(a: argparse.Namespace) -> int:
    from firmware_py.config import load_config
    from tools.cli import UsageError
    from tools.robust import run_robust

    if a.samples < 1:
        raise UsageError(f"--samples: must be ≥ 1, got {a.samples}")
    if a.jobs < 1:
        raise UsageError(f"--jobs: must be ≥ 1, got {a.jobs}")
    if a.duration is not None and not a.duration > 0:
        raise UsageError(f"--duration: must be > 0 s, got {a.duration:g}")
    cfg = load_config(a.config)
    s = run_robust(cfg, a.samples, a.seed, a.out, jobs=a.jobs, protocol=a.protocol, duration=a.duration,
                   figures=not a.no_figures)
    p = s["percentiles"]
    print(f"omr robust: {s['samples']} samples of {s['config']} ({s['protocol']}, {s['duration_s']:g} s) in "
          f"{s['wall_s']:.1f} s: {100 * s['share_within_constraints']:.1f} % within all constraints; stops "
          + (", ".join(f"{k} {v}" for k, v in s["stops"].items())))
    for key, lab in (("tracking_error_mm", "tracking error [mm/mrad]"), ("tv_rate", "Σ|Δτ|/s worst wheel [N·m/s]"),
                     ("tau_rms", "τ rms worst wheel [N·m]"), ("saturation_fraction", "time at ±τ_max"),
                     ("max_state_ratio", "max |state|/bound")):
        q = p[key]
        if q["n"] == 0:
            print(f"  {lab:28} —")
            continue
        n = "" if q["n"] == s["samples"] else f"  ({q['n']} samples that have it)"
        print(f"  {lab:28} p5 {q['p5']:.4g}  p50 {q['p50']:.4g}  p95 {q['p95']:.4g}  max {q['p100']:.4g}{n}")
    print(f"results: {a.out}/robust.json" + ("" if a.no_figures else ", robust.png"))
    return 0


HANDLERS: dict[str, Any] = {"tune": cmd_tune, "robust": cmd_robust}
