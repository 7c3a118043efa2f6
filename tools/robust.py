"""``omr robust``: Monte Carlo over the plant's uncertainty, on measured signals (the batched lockstep loop).

Each sample is the config with its ``plant`` (the true robot the controller does not know), the drives' noise and
the initial state drawn at random; the controller's nominal model and gains stay as configured. Ranges (uniform;
× = relative to the config's value):

| quantity | range |
|---|---|
| ``plant.c`` (viscous friction) | × [0.5, 2] |
| ``plant.m``, ``plant.Iv``, ``plant.Iw`` | × [0.9, 1.1], × [0.85, 1.15], × [0.85, 1.15] |
| ``plant.r`` (wheel radius) | × [0.98, 1.02] |
| ``plant.disturbance.amplitude`` / ``.frequency`` | × [0.5, 1.5] each, per wheel; phase in [0, 2π) |
| ``hil.pos_noise_counts``, ``hil.vel_noise`` (ODrive and DJI) | [0, 1] counts, [0, 0.01] rev/s |
| ``initial.x1``, ``initial.x2`` | ± [0.05 m, 0.05 m, 0.05 rad], ± [0.02 m/s, 0.02 m/s, 0.02 rad/s]; redrawn until the
  start is feasible (|z1(0)| < kb1, |z2(0)| < kb2, inside kc: CONTROL.md §3) |

``DIR/robust.json`` holds every sample's draw and figures, ``share_within_constraints`` (no safety stop, no state
beyond its bound, no torque beyond its limit) and percentiles of the tracking error and the effort;
``DIR/robust.png`` draws them.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.config import Config, feasibility_problems
from tools.batch.evaluate import evaluate_many

#: relative ranges of the plant's parameters (low, high factor)
RANGES: dict[str, tuple[float, float]] = {
    "plant.c": (0.5, 2.0),
    "plant.m": (0.9, 1.1),
    "plant.Iv": (0.85, 1.15),
    "plant.Iw": (0.85, 1.15),
    "plant.r": (0.98, 1.02),
    "plant.disturbance.amplitude": (0.5, 1.5),
    "plant.disturbance.frequency": (0.5, 1.5),
}
#: absolute ranges
NOISE_POS_COUNTS = (0.0, 1.0)
NOISE_VEL_REV_S = (0.0, 0.01)
INITIAL_X1 = (0.05, 0.05, 0.05)
INITIAL_X2 = (0.02, 0.02, 0.02)
PERCENTILES = (5, 50, 95, 100)


def sample_configs(base: Config, n: int, seed: int) -> tuple[list[Config], list[dict[str, Any]]]:
    """``n`` sampled plants of ``base`` (see the module doc) and what was drawn for each."""
    rng = np.random.default_rng(seed)
    cfgs, draws = [], []
    p = base.plant
    for j in range(n):
        f = {k: float(rng.uniform(*v)) for k, v in RANGES.items() if "disturbance" not in k}
        amp = np.asarray(p.disturbance.amplitude) * rng.uniform(*RANGES["plant.disturbance.amplitude"], 3)
        frq = np.asarray(p.disturbance.frequency) * rng.uniform(*RANGES["plant.disturbance.frequency"], 3)
        ph = rng.uniform(0.0, 2.0 * math.pi, 3)
        plant = replace(p, c=p.c * f["plant.c"], m=p.m * f["plant.m"], Iv=p.Iv * f["plant.Iv"],
                        Iw=p.Iw * f["plant.Iw"], r=p.r * f["plant.r"],
                        disturbance=replace(p.disturbance, amplitude=tuple(amp.tolist()),
                                            frequency=tuple(frq.tolist()), phase=tuple(ph.tolist())))
        hil = replace(base.hil, pos_noise_counts=float(rng.uniform(*NOISE_POS_COUNTS)),
                      vel_noise=float(rng.uniform(*NOISE_VEL_REV_S)), seed=int(seed * 100003 + j))
        for _ in range(1000):
            x1 = tuple((np.asarray(base.initial.x1) + rng.uniform(-1, 1, 3) * INITIAL_X1).tolist())
            x2 = tuple((np.asarray(base.initial.x2) + rng.uniform(-1, 1, 3) * INITIAL_X2).tolist())
            cfg = replace(base, plant=plant, hil=hil, initial=replace(base.initial, x1=x1, x2=x2))
            if not feasibility_problems(cfg):
                break
        else:  # the box has no feasible start: keep the configured one
            cfg = replace(base, plant=plant, hil=hil)
        cfgs.append(cfg)
        draws.append({
            "plant": {"c": plant.c, "m": plant.m, "Iv": plant.Iv, "Iw": plant.Iw, "r": plant.r,
                      "disturbance": {"amplitude": list(plant.disturbance.amplitude),
                                      "frequency": list(plant.disturbance.frequency),
                                      "phase": list(plant.disturbance.phase)}},
            "hil": {"pos_noise_counts": hil.pos_noise_counts, "vel_noise": hil.vel_noise, "seed": hil.seed},
            "initial": {"x1": list(cfg.initial.x1), "x2": list(cfg.initial.x2)},
        })
    return cfgs, draws


def figures_of(m: dict[str, Any], cfg: Config) -> dict[str, Any]:
    """The figures of one run that tuning and Monte Carlo compare (from a metrics dict)."""
    fe = [x if x is not None else math.inf for x in m["final_rms_error"]]
    eff = m["effort"]
    tv = [x if x is not None else math.inf for x in eff["tv_rate"]]
    sat = [x if x is not None else 0.0 for x in eff["saturation_fraction"]]
    ratio = max(max(m["max_state_ratio"]["x1"]), max(m["max_state_ratio"]["x2"]))
    c = cfg.constraints
    torque_ok = all(t <= hi + 1e-9 for t, hi in zip(m["max_abs_torque"], c.tau_max))
    within = (not m["stopped"]) and ratio < 1.0 and torque_ok and m["violation_time_s"]["x1"] == 0.0 \
        and m["violation_time_s"]["x2"] == 0.0
    return {
        "tracking_error": 1000.0 * math.sqrt(sum(x * x for x in fe) / 3.0),  # mm/mrad, rms over the axes
        "final_rms_error_mm": [1000.0 * x for x in fe],
        "tv_rate": max(tv),
        "tv_rate_wheels": tv,
        "tau_rms": eff["tau_rms"],
        "saturation": max(sat),
        "max_state_ratio": ratio,
        "margin": 1.0 - ratio,
        "stopped": bool(m["stopped"]),
        "stop_reason": m["stop_reason"],
        "within_constraints": bool(within),
        "rho_hat_final": eff["rho_hat_final"],
    }


def percentiles(values: list[float | None]) -> dict[str, float | int | None]:
    """5/50/95/100th percentiles over the samples that have the figure (``n``: how many; a run that stopped before
    metrics.transient_s has no effort figures)."""
    a = np.asarray([np.nan if v is None else v for v in values], float)
    a = a[np.isfinite(a)]
    out: dict[str, float | int | None] = {f"p{q}": (float(np.percentile(a, q)) if len(a) else None)
                                          for q in PERCENTILES}
    out["n"] = len(a)
    return out


def run_robust(cfg: Config, samples: int, seed: int, out: Path, jobs: int | None = None,
               protocol: str | None = None, duration: float | None = None, figures: bool = True,
               controller: str = "blf-dsc") -> dict[str, Any]:
    """Monte Carlo of ``samples`` plants; writes ``out/robust.json`` (and ``robust.png``); returns the summary."""
    if protocol:
        cfg = replace(cfg, motors=replace(cfg.motors, protocol=protocol))
    jobs = jobs or os.cpu_count() or 1
    cfgs, draws = sample_configs(cfg, samples, seed)
    w0 = time.perf_counter()
    res = evaluate_many(cfgs, controller, duration, jobs=jobs)
    wall = time.perf_counter() - w0
    figs = [figures_of(r.metrics, c) for r, c in zip(res, cfgs)]
    share = sum(f["within_constraints"] for f in figs) / len(figs)
    summary: dict[str, Any] = {
        "config": cfg.source,
        "controller": controller,
        "protocol": cfg.motors.protocol,
        "duration_s": duration if duration is not None else cfg.sim.horizon,
        "samples": samples,
        "seed": seed,
        "ranges": {"relative": {k: list(v) for k, v in RANGES.items()},
                   "hil.pos_noise_counts": list(NOISE_POS_COUNTS), "hil.vel_noise": list(NOISE_VEL_REV_S),
                   "initial.x1 ±": list(INITIAL_X1), "initial.x2 ±": list(INITIAL_X2)},
        "share_within_constraints": share,
        "stops": {r: sum(1 for f in figs if f["stop_reason"] == r) for r in sorted({f["stop_reason"] for f in figs})},
        "percentiles": {
            "tracking_error_mm": percentiles([f["tracking_error"] for f in figs]),
            "final_rms_error_mm": {ax: percentiles([f["final_rms_error_mm"][i] for f in figs])
                                   for i, ax in enumerate(("x", "y", "theta"))},
            "tv_rate": percentiles([f["tv_rate"] for f in figs]),
            "tau_rms": percentiles([max(x or 0.0 for x in f["tau_rms"]) for f in figs]),
            "saturation_fraction": percentiles([f["saturation"] for f in figs]),
            "max_state_ratio": percentiles([f["max_state_ratio"] for f in figs]),
        },
        "wall_s": wall,
        "evaluations_per_minute": 60.0 * samples / wall if wall > 0 else None,
        "per_sample": [{"draw": d, "figures": f} for d, f in zip(draws, figs)],
    }
    out.mkdir(parents=True, exist_ok=True)
    dump_json(out / "robust.json", summary)
    if figures:
        _figure(summary, out / "robust.png")
    return summary


def dump_json(path: Path, data: Any) -> None:
    """JSON without NaN/Inf (null instead: a run that stopped before the transient has no effort figures)."""
    path.write_text(json.dumps(_finite(data), indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _figure(s: dict[str, Any], path: Path) -> None:
    from tools.figures import MatplotlibMissingError, _figure_class, _save

    try:
        Figure = _figure_class()  # the Figure API on the Agg canvas, as tools/figures.py: no pyplot state
    except MatplotlibMissingError:  # figures are an extra
        return
    f = [p["figures"] for p in s["per_sample"]]
    ok = np.array([x["within_constraints"] for x in f])
    err = np.array([x["tracking_error"] for x in f])
    tv = np.array([x["tv_rate"] for x in f])
    ratio = np.array([x["max_state_ratio"] for x in f])
    fig = Figure(figsize=(15, 4.5), dpi=100, layout="constrained")
    ax = fig.subplots(1, 3)
    ax[0].scatter(err[ok], tv[ok], s=12, label="within all constraints")
    ax[0].scatter(err[~ok], tv[~ok], s=18, marker="x", color="C3", label="stop or breach")
    ax[0].set_xlabel("tracking error, rms of final errors [mm/mrad]")
    ax[0].set_ylabel("Σ|Δτ| per second, worst wheel [N·m/s]")
    ax[0].set_yscale("log")
    ax[0].legend()
    for a, v, lab in ((ax[1], err, "tracking error [mm/mrad]"), (ax[2], ratio, "max |state| / bound")):
        vs = np.sort(v)
        a.step(vs, np.arange(1, len(vs) + 1) / len(vs), where="post")
        a.set_xlabel(lab)
        a.set_ylabel("share of samples ≤")
        a.grid(alpha=0.3)
    ax[2].axvline(1.0, color="C3", lw=1)
    fig.suptitle(f"omr robust: {s['samples']} samples of {Path(s['config']).name} ({s['protocol']}), "
                 f"{100 * s['share_within_constraints']:.1f} % within all constraints")
    _save(fig, path)
