"""The outputs of ``omr tune``: best.yaml, the Pareto configs, report.md/json and the figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from firmware_py.config import Config
from tools.tune import DIRECTIONS, OBJECTIVES, TuneOptions, best_yaml_text, dump_json
from tools.tune_space import Space

_LABEL = {"tracking_error": "tracking error [mm/mrad]", "tv_rate": "Σ|Δτ|/s, worst wheel [N·m/s]",
          "margin": "margin 1 − max|state|/bound"}
#: the same for Markdown tables (| escaped)
_MD = {k: v.replace("|", "\\|") for k, v in _LABEL.items()}


def _feasible(t: Any) -> bool:
    cons = [v for k, v in t.system_attrs.items() if k.startswith("constraints")]
    return all(c <= 0.0 for c in cons)


def select_best(front: list[Any], baseline: Any | None) -> Any | None:
    """The Pareto trial minimising max(err/err₀, tv/tv₀, ratio/ratio₀) (module doc of tools/tune.py)."""
    if not front:
        return None
    if baseline is not None and baseline.values is not None:
        ref = [max(baseline.values[0], 1e-12), max(baseline.values[1], 1e-12), max(1.0 - baseline.values[2], 1e-12)]
    else:  # no feasible baseline: normalise by the front's medians
        med = [sorted(t.values[i] for t in front)[len(front) // 2] for i in range(3)]
        ref = [max(med[0], 1e-12), max(med[1], 1e-12), max(1.0 - med[2], 1e-12)]

    def score(t: Any) -> float:
        v = t.values
        return max(v[0] / ref[0], v[1] / ref[1], (1.0 - v[2]) / ref[2])

    return min(front, key=lambda t: (score(t), t.number))


def write_outputs(study: Any, base: Config, space: Space, o: TuneOptions, rate: float | None, evals: int,
                  wall: float) -> dict[str, Any]:
    import optuna

    out = o.out
    trials = study.get_trials(deepcopy=False)
    done = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
    pruned = [t for t in trials if t.state == optuna.trial.TrialState.PRUNED]
    feasible = [t for t in done if _feasible(t)]
    front = [t for t in study.best_trials if _feasible(t)]
    baseline = next((t for t in done if t.user_attrs.get("baseline")), None)
    best = select_best(front, baseline)
    (out / "pareto").mkdir(exist_ok=True)
    for f in (out / "pareto").glob("trial_*.yaml"):
        f.unlink()
    cmd = o.command or f"omr tune --config {base.source} --space {o.space} --trials {o.trials}"
    for t in front:
        cfg = space.apply(base, t.params)
        head = [f"omr tune: Pareto trial {t.number} of study {study.study_name!r} (values tagged [tuned] differ",
                f"from {base.source}); found by: {cmd}",
                "objectives: " + ", ".join(f"{n} = {v:.6g}" for n, v in zip(OBJECTIVES, t.values))]
        (out / "pareto" / f"trial_{t.number}.yaml").write_text(best_yaml_text(cfg, base, head), encoding="utf-8")
    report: dict[str, Any] = {
        "study": study.study_name,
        "base_config": base.source,
        "space": str(o.space),
        "trials": {"total": len(trials), "complete": len(done), "feasible": len(feasible),
                   "infeasible": len(done) - len(feasible), "pruned_infeasible_config": len(pruned),
                   "failed": sum(t.state == optuna.trial.TrialState.FAIL for t in trials)},
        "objectives": dict(zip(OBJECTIVES, DIRECTIONS)),
        "this_process": {"evaluations": evals, "evaluation_wall_s": wall, "evaluations_per_minute": rate},
        "pareto_front": [{"trial": t.number, "values": dict(zip(OBJECTIVES, t.values)), "params": t.params}
                         for t in sorted(front, key=lambda t: t.values[0])],
        "baseline": _trial_summary(baseline),
        "best": _trial_summary(best),
    }
    if best is not None:
        cfg = space.apply(base, best.params)
        head = [f"omr tune: best trial {best.number} of study {study.study_name!r} (chosen on the Pareto front by",
                "the least improvement over the baseline); values tagged [tuned] differ from " + base.source,
                f"found by: {cmd}",
                "objectives: " + ", ".join(f"{n} = {v:.6g}" for n, v in zip(OBJECTIVES, best.values))]
        (out / "best.yaml").write_text(best_yaml_text(cfg, base, head), encoding="utf-8")
        report["best_yaml"] = str(out / "best.yaml")
    dump_json(out / "report.json", report)
    (out / "report.md").write_text(_markdown(report, baseline, best), encoding="utf-8")
    _figures(out, done, pruned, front, baseline, best, study)
    return report


def _trial_summary(t: Any) -> dict[str, Any] | None:
    if t is None:
        return None
    return {"trial": t.number, "values": dict(zip(OBJECTIVES, t.values)) if t.values else None,
            "params": t.params, "feasible": _feasible(t), "figures": t.user_attrs.get("figures"),
            "metrics": t.user_attrs.get("metrics")}


def _markdown(r: dict[str, Any], baseline: Any, best: Any) -> str:
    lines = [f"# omr tune: study `{r['study']}`", "",
             f"Base config `{r['base_config']}`, space `{r['space']}`.", "",
             "| trials | complete | feasible | infeasible (stop, bound, saturation) | infeasible config (pruned) |",
             "|---|---|---|---|---|",
             f"| {r['trials']['total']} | {r['trials']['complete']} | {r['trials']['feasible']} | "
             f"{r['trials']['infeasible']} | {r['trials']['pruned_infeasible_config']} |", ""]
    tp = r["this_process"]
    if tp["evaluations_per_minute"]:
        lines += [f"This process: {tp['evaluations']} evaluations in {tp['evaluation_wall_s']:.1f} s, "
                  f"**{tp['evaluations_per_minute']:.0f} evaluations per minute**.", ""]
    if best is not None:
        lines += ["## Best (chosen Pareto trial) vs baseline", "",
                  f"| | baseline (trial {baseline.number if baseline else '—'}) | best (trial {best.number}) |",
                  "|---|---|---|"]
        for i, n in enumerate(OBJECTIVES):
            b = f"{baseline.values[i]:.4g}" if baseline is not None and baseline.values else "—"
            lines.append(f"| {_MD[n]} | {b} | {best.values[i]:.4g} |")
        bm, km = (baseline.user_attrs.get("metrics") if baseline else None), best.user_attrs.get("metrics")
        if km:
            def fmt(m: dict[str, Any] | None, f: Any) -> str:
                return "—" if m is None else f(m)

            def n3(xs: list[float | None], f: str, k: float = 1.0) -> str:
                return ", ".join("—" if x is None else format(k * x, f) for x in xs)

            rows = [
                ("final rms error x, y, θ [mm, mm, mrad]", lambda m: n3(m["final_rms_error"], ".2f", 1000.0)),
                ("τ rms per wheel [N·m]", lambda m: n3(m["effort"]["tau_rms"], ".3f")),
                ("Σ\\|Δτ\\| per second per wheel [N·m/s]", lambda m: n3(m["effort"]["tv_rate"], ".1f")),
                ("time at ±τ_max per wheel [%]", lambda m: n3(m["effort"]["saturation_fraction"], ".2f", 100.0)),
                ("ρ̂ at the end", lambda m: n3([m["effort"]["rho_hat_final"]], ".4g")),
                ("max \\|x2\\|/kc2", lambda m: n3(m["max_state_ratio"]["x2"], ".2f")),
                ("stop", lambda m: m["stop_reason"]),
            ]
            for lab, f in rows:
                lines.append(f"| {lab} | {fmt(bm, f)} | {fmt(km, f)} |")
        lines += ["", "Parameters of the best trial:", ""]
        lines += [f"- `{k}`: {v}" for k, v in best.params.items()]
    else:
        lines += ["No feasible trial on the Pareto front yet: no best.yaml."]
    lines += ["", f"Pareto front ({len(r['pareto_front'])} feasible trials, configs in `pareto/`):", "",
              "| trial | " + " | ".join(_MD[n] for n in OBJECTIVES) + " |", "|---|---|---|---|"]
    for p in r["pareto_front"]:
        lines.append(f"| {p['trial']} | " + " | ".join(f"{p['values'][n]:.4g}" for n in OBJECTIVES) + " |")
    lines += ["", "Figures: `history.png` (optimisation history), `pareto.png` (Pareto front), "
              "`importances.png` (parameter importances, fANOVA)."]
    return "\n".join(lines) + "\n"


def _figures(out: Path, done: list[Any], pruned: list[Any], front: list[Any], baseline: Any, best: Any,
             study: Any) -> None:
    from tools.figures import MatplotlibMissingError, _figure_class, _save

    try:
        Figure = _figure_class()  # the Figure API on the Agg canvas, as tools/figures.py: no pyplot state
    except MatplotlibMissingError:
        return
    import optuna

    def subplots(n: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
        fig = Figure(figsize=size, dpi=100, layout="constrained")
        return fig, list(fig.subplots(1, n, squeeze=False)[0])

    feas = [t for t in done if _feasible(t)]
    infeas = [t for t in done if not _feasible(t)]
    # optimisation history: each objective against the trial number, with the running best of the feasible
    fig, ax = subplots(3, (15, 4))
    for i, n in enumerate(OBJECTIVES):
        a = ax[i]
        a.scatter([t.number for t in feas], [t.values[i] for t in feas], s=10, label="feasible")
        a.scatter([t.number for t in infeas], [t.values[i] for t in infeas], s=14, marker="x", color="C3",
                  label="infeasible")
        pts = sorted(feas, key=lambda t: t.number)
        run, xs, ys = None, [], []
        for t in pts:
            v = t.values[i]
            run = v if run is None else (min(run, v) if DIRECTIONS[i] == "minimize" else max(run, v))
            xs.append(t.number)
            ys.append(run)
        a.step(xs, ys, where="post", color="k", lw=1, label="running best")
        if i == 1:
            a.set_yscale("log")
        a.set_xlabel("trial")
        a.set_ylabel(_LABEL[n])
        a.grid(alpha=0.3)
    ax[0].legend()
    fig.suptitle(f"omr tune: optimisation history ({len(done)} complete, {len(pruned)} infeasible configs)")
    _save(fig, out / "history.png")
    # Pareto front: tracking error vs tv_rate, colour = margin
    fig, (a,) = subplots(1, (7, 5))
    if feas:
        sc = a.scatter([t.values[0] for t in feas], [t.values[1] for t in feas], c=[t.values[2] for t in feas],
                       s=14, cmap="viridis", label="feasible")
        fig.colorbar(sc, ax=a, label=_LABEL["margin"])
    if infeas:
        a.scatter([t.values[0] for t in infeas], [t.values[1] for t in infeas], s=14, marker="x", color="C3",
                  label="infeasible")
    fr = sorted(front, key=lambda t: t.values[0])
    if fr:
        a.scatter([t.values[0] for t in fr], [t.values[1] for t in fr], s=60, facecolors="none",
                  edgecolors="k", label="Pareto front")
    for t, lab, mk in ((baseline, "baseline", "s"), (best, "best.yaml", "*")):
        if t is not None and t.values:
            a.scatter([t.values[0]], [t.values[1]], s=140, marker=mk, color="C1", edgecolors="k", label=lab)
    a.set_xlabel(_LABEL["tracking_error"])
    a.set_ylabel(_LABEL["tv_rate"])
    a.set_yscale("log")
    a.grid(alpha=0.3)
    a.legend(fontsize=8)
    _save(fig, out / "pareto.png")
    # parameter importances (fANOVA) per objective, over the feasible trials
    imps: list[dict[str, float]] = []
    only = optuna.create_study(directions=list(DIRECTIONS))  # in memory: the feasible trials alone
    only.add_trials(feas)
    for i in range(3):
        try:
            imps.append(optuna.importance.get_param_importances(
                only, evaluator=optuna.importance.FanovaImportanceEvaluator(seed=0), target=lambda t, i=i: t.values[i]))
        except Exception:  # too few trials, or parameters that never varied
            imps.append({})
    fig, ax = subplots(3, (15, 4.5))
    for i, n in enumerate(OBJECTIVES):
        d = imps[i]
        names = sorted(d, key=d.get)
        ax[i].barh(names, [d[k] for k in names])
        ax[i].set_title(_LABEL[n], fontsize=9)
        ax[i].set_xlabel("importance (fANOVA)")
        if not d:
            ax[i].text(0.5, 0.5, "too few trials", ha="center", transform=ax[i].transAxes)
    _save(fig, out / "importances.png")
