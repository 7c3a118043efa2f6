"""``omr tune``: gain tuning on measured signals with Optuna (an extra: ``pip install '.[tune]'``).

Every trial is a config (the base config with the trial's values of the search space, ``tools/tune_space.py``)
run in the batched lockstep loop (``tools/batch``): the true plant, the drives' quantisation as the emulated
drivers report it, the estimator and the controller, in the order of ``omr hil`` — no CAN.

Objectives (multi-objective; Optuna keeps the Pareto front):

1. ``tracking_error`` [mm/mrad] — rms over the three axes of ``final_rms_error`` (minimise);
2. ``tv_rate`` [N·m/s] — Σ|Δτ| per second after ``metrics.transient_s``, worst wheel (minimise);
3. ``margin`` — 1 − the largest |state|/bound of the run (maximise).

A trial is infeasible (Optuna's constraints, ``Trial.set_constraint``: feasible when every value ≤ 0) when the run
ended in a safety stop (``stop``: barrier reached, state about to cross its bound, non-finite value), a state
reached its bound (``bound``) or the torque sat at a limit for more than the space's ``saturation_fraction`` after
the transient (``saturation``). A trial whose config fails the feasibility checks of CONTROL.md §3 is never run:
it is pruned, with the reason in its ``infeasible`` attribute.

With several protocols (``--protocol odrive,dji``) or ``--robust K`` (K sampled plants of ``omr robust``, the same
K for every trial) a trial runs every variant; its objectives are the ``--quantile`` of the variants' values (the
lower quantile for the margin; quantile 1 = the worst variant), and the share of stopped variants may not exceed
1 − quantile.

Storage is Optuna's: an SQLite file ``DIR/study.db`` by default (resumable: run the command again), or any Optuna
RDB URL (``--storage postgresql://…``) that workers on several machines share, each running ``omr tune`` with the
same ``--storage`` and ``--study``. ``--trials N`` is the study's total: every worker adds trials until the
study has N finished ones.

Output: ``DIR/best.yaml`` (complete config, the Pareto trial chosen below), ``DIR/pareto/trial_<n>.yaml`` (every
feasible Pareto trial), ``DIR/report.md`` + ``report.json`` (best vs baseline, evaluations per minute) and the
figures ``history.png``, ``pareto.png``, ``importances.png``. The chosen trial is the Pareto trial that minimises
max(error/error₀, tv_rate/tv_rate₀, max_state_ratio/max_state_ratio₀), ₀ being the baseline (the base config's own
values, always trial 0 of a new study): the one whose least improvement over the baseline is largest.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import yaml

from firmware_py.config import Config, load_config, to_dict
from firmware_py.schema import ConfigError
from tools.batch.evaluate import evaluate_many, make_pool
from tools.robust import dump_json, figures_of, sample_configs
from tools.tune_space import load_space

OBJECTIVES = ("tracking_error", "tv_rate", "margin")
DIRECTIONS = ("minimize", "minimize", "maximize")
METRIC_NAMES = ("tracking_error_mm", "tv_rate_Nm_per_s", "margin")


class TuneError(Exception):
    """A usage problem of ``omr tune`` (exit 2)."""


@dataclass
class TuneOptions:
    config: Path | None
    space: Path
    trials: int
    out: Path = Path("out/tune")
    jobs: int = 1
    storage: str | None = None
    study: str = "omr-tune"
    robust: int = 0
    quantile: float | None = None
    protocols: tuple[str, ...] = ()
    duration: float | None = None
    batch: int | None = None
    sampler: str = "tpe"
    seed: int = 0
    controller: str = "blf-dsc"
    progress: bool | None = None
    command: str = ""


def _optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise TuneError("omr tune needs Optuna: pip install '.[tune]' (optuna and the PostgreSQL driver; "
                        "never needed on the robot)") from None
    return optuna


def _storage(optuna: Any, url: str, attempts: int = 6) -> Any:
    """Optuna's RDB storage for ``url`` (clear errors for a bad URL or a missing driver).

    Workers started together on an empty database race to create Optuna's tables: the loser gets the
    database's "already exists" / unique-violation error from ``CREATE TABLE``/``CREATE TYPE``. That is retried
    (the tables are there by then); any other failure is reported at once.
    """
    import random
    import time

    for attempt in range(attempts):
        try:
            return optuna.storages.RDBStorage(url, engine_kwargs={"pool_pre_ping": True})
        except ModuleNotFoundError as e:
            raise TuneError(f"--storage {url}: the database driver is not installed ({e.name}); "
                            "pip install '.[tune]' brings psycopg2 for PostgreSQL") from None
        except Exception as e:  # sqlalchemy's ArgumentError/OperationalError: a URL or a server that does not work
            text = str(e)
            racing = type(e).__name__ in ("IntegrityError", "ProgrammingError") and (
                "already exists" in text or "duplicate key" in text)
            if racing and attempt + 1 < attempts:
                time.sleep(0.2 + 0.3 * random.random())
                continue
            raise TuneError(f"--storage {url}: cannot open the study storage: {type(e).__name__}: "
                            f"{text.splitlines()[0][:300]}") from None
    raise AssertionError("unreachable")


def _sampler(optuna: Any, name: str, seed: int) -> Any:
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, multivariate=True, constant_liar=True)
    if name == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise TuneError(f"--sampler: one of tpe, nsga2, random; got {name!r}")


def _variants(base: Config, o: TuneOptions) -> list[Config]:
    """The runs of one trial before its values are applied: protocols × robust samples."""
    protocols = o.protocols or (base.motors.protocol,)
    plants = sample_configs(base, o.robust, o.seed)[0] if o.robust else [base]
    return [replace(p, motors=replace(p.motors, protocol=pr)) for pr in protocols for p in plants]


def _apply_variant(trial_cfg: Config, variant: Config) -> Config:
    """The trial's controller/estimator settings on a variant's plant, drives and start."""
    return replace(trial_cfg, plant=variant.plant, hil=variant.hil, initial=variant.initial, motors=variant.motors)


def _quantile(vals: list[float], q: float) -> float:
    v = sorted(vals)
    if not v:
        return math.nan
    pos = q * (len(v) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def aggregate(figs: list[dict[str, Any]], q: float, sat_limit: float) -> tuple[list[float], dict[str, float]]:
    """Objective values and constraint values (≤ 0 feasible) of one trial over its variants."""
    err = _quantile([f["tracking_error"] for f in figs], q)
    tv = _quantile([f["tv_rate"] for f in figs], q)
    margin = _quantile([f["margin"] for f in figs], 1.0 - q)
    stopped = sum(f["stopped"] for f in figs) / len(figs)
    cons = {
        "stop": stopped - (1.0 - q) if stopped > 0 else 0.0,
        "bound": _quantile([f["max_state_ratio"] for f in figs], q) - 1.0,
        "saturation": _quantile([f["saturation"] for f in figs], q) - sat_limit,
    }
    if not all(math.isfinite(x) for x in (err, tv, margin)):
        err, tv, margin = (1e9 if not math.isfinite(err) else err), (1e9 if not math.isfinite(tv) else tv), \
            (-1e9 if not math.isfinite(margin) else margin)
    return [err, tv, margin], cons


def _check_study(study: Any, meta: dict[str, Any]) -> None:
    """A resumed or shared study must be the same problem (base config, space, scenario)."""
    have = study.user_attrs.get("problem")
    if have is None:
        study.set_user_attr("problem", meta)
        return
    for k in ("base_config", "space", "duration_s", "protocols", "robust", "quantile", "controller"):
        if have.get(k) != meta.get(k):
            raise TuneError(f"study {study.study_name!r} in this storage was created for another problem "
                            f"({k} differs); use another --study or --out")


def _fail_dead_trials(study: Any, optuna: Any) -> int:
    """Trials left RUNNING by a process of this host that is gone (an interrupted run) are marked FAIL."""
    host = socket.gethostname()
    n = 0
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        w = t.user_attrs.get("worker", "")
        h, _, pid = w.rpartition(":")
        if h == host and pid.isdigit() and not _alive(int(pid)):
            study.tell(t.number, state=optuna.trial.TrialState.FAIL, skip_if_finished=True)
            n += 1
    return n


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_tune(o: TuneOptions) -> dict[str, Any]:
    """Run (or resume, or join) a study; write the outputs; return the report dict."""
    optuna = _optuna()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    base = load_config(o.config)
    space = load_space(o.space)
    if o.trials < 1:
        raise TuneError(f"--trials: must be ≥ 1, got {o.trials}")
    if o.jobs < 1:
        raise TuneError(f"--jobs: must be ≥ 1, got {o.jobs}")
    if o.robust < 0:
        raise TuneError(f"--robust: must be ≥ 0, got {o.robust}")
    q = o.quantile if o.quantile is not None else (0.9 if o.robust else 1.0)
    if not 0.0 < q <= 1.0:
        raise TuneError(f"--quantile: must be in (0, 1], got {q}")
    for p in o.protocols:
        if p not in ("odrive", "dji"):
            raise TuneError(f"--protocol: odrive, dji or both (odrive,dji); got {p!r}")
    o.out.mkdir(parents=True, exist_ok=True)
    url = o.storage or f"sqlite:///{(o.out / 'study.db').resolve()}"
    storage = _storage(optuna, url)
    study = optuna.create_study(storage=storage, study_name=o.study, directions=list(DIRECTIONS),
                                # workers sharing a study draw different random numbers; a local study is reproducible
                                sampler=_sampler(optuna, o.sampler, o.seed if o.storage is None
                                                 else o.seed + os.getpid() % 100_000),
                                load_if_exists=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names(list(METRIC_NAMES))
    meta = {"base_config": yaml.safe_dump(to_dict(base), sort_keys=True),
            "base_source": base.source,
            "space": Path(o.space).read_text(encoding="utf-8"),
            "duration_s": o.duration if o.duration is not None else base.sim.horizon,
            "protocols": list(o.protocols or (base.motors.protocol,)),
            "robust": o.robust, "quantile": q, "controller": o.controller, "seed": o.seed}
    _check_study(study, meta)
    _fail_dead_trials(study, optuna)
    variants = _variants(base, o)
    finished = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED, optuna.trial.TrialState.FAIL)

    def n_done() -> int:
        return len(study.get_trials(deepcopy=False, states=finished))

    if not study.get_trials(deepcopy=False):
        study.enqueue_trial(space.values_of(base), user_attrs={"baseline": True})
    # rounds: about two (the first one random for TPE, the second guided); larger batches use the evaluator better
    per_worker = o.batch or max(8, min(128, math.ceil(o.trials / (2 * o.jobs))))
    round_size = per_worker * o.jobs
    worker = f"{socket.gethostname()}:{os.getpid()}"
    progress = _progress(o, n_done())
    evals, eval_wall = 0, 0.0
    pool = make_pool(o.jobs) if o.jobs > 1 else None
    try:
        while True:
            left = o.trials - n_done() - len(study.get_trials(deepcopy=False,
                                                               states=(optuna.trial.TrialState.RUNNING,)))
            if left <= 0:
                break
            trials = [study.ask() for _ in range(min(round_size, left))]
            runs: list[tuple[int, Config]] = []
            for j, tr in enumerate(trials):
                tr.set_user_attr("worker", worker)
                values = space.suggest(tr)
                try:
                    cfg = space.apply(base, values)
                except ConfigError as e:
                    tr.set_user_attr("infeasible", "; ".join(e.problems)[:2000])
                    study.tell(tr, state=optuna.trial.TrialState.PRUNED)
                    continue
                runs += [(j, _apply_variant(cfg, v)) for v in variants]
            w0 = time.perf_counter()
            results = _evaluate(runs, o, pool)
            eval_wall += time.perf_counter() - w0
            evals += len(runs)
            by_trial: dict[int, list[tuple[Config, Any]]] = {}
            for (j, cfg), r in zip(runs, results):
                by_trial.setdefault(j, []).append((cfg, r))
            for j, items in by_trial.items():
                tr = trials[j]
                figs = [figures_of(r.metrics, c) for c, r in items]
                values, cons = aggregate(figs, q, space.constraints["saturation_fraction"])
                for k, v in cons.items():
                    tr.set_constraint(k, v)
                tr.set_user_attr("figures", figs if len(figs) <= 4 else _summarise(figs))
                if len(items) == 1:
                    tr.set_user_attr("metrics", items[0][1].metrics)
                study.tell(tr, values)
            if progress is not None:
                progress.update(len(trials))
                progress.set_postfix_str(f"{60.0 * evals / max(eval_wall, 1e-9):.0f} evaluations/min")
    finally:
        if progress is not None:
            progress.close()
        if pool is not None:
            pool.shutdown()
    from tools.tune_report import write_outputs

    rate = 60.0 * evals / eval_wall if eval_wall > 0 else None
    return write_outputs(study, base, space, o, rate, evals, eval_wall)


def _summarise(figs: list[dict[str, Any]]) -> dict[str, Any]:
    keys = ("tracking_error", "tv_rate", "margin", "max_state_ratio", "saturation")
    return {"variants": len(figs), "stopped": sum(f["stopped"] for f in figs),
            **{k: {"min": min(f[k] for f in figs), "median": _quantile([f[k] for f in figs], 0.5),
                   "max": max(f[k] for f in figs)} for k in keys}}


def _evaluate(runs: list[tuple[int, Config]], o: TuneOptions, pool: Any) -> list[Any]:
    """Evaluate every run, grouped by protocol (a batch has one), results in the runs' order."""
    out: list[Any] = [None] * len(runs)
    groups: dict[str, list[int]] = {}
    for i, (_j, c) in enumerate(runs):
        groups.setdefault(c.motors.protocol, []).append(i)
    for idx in groups.values():
        res = evaluate_many([runs[i][1] for i in idx], o.controller, o.duration, jobs=o.jobs,
                            batch=math.ceil(len(idx) / o.jobs), pool=pool)
        for i, r in zip(idx, res):
            out[i] = r
    return out


def _progress(o: TuneOptions, done: int) -> Any:
    tty = sys.stderr.isatty() if o.progress is None else o.progress
    if not tty:
        return None
    from tqdm import tqdm  # an Optuna dependency

    return tqdm(total=o.trials, initial=min(done, o.trials), desc="omr tune", unit="trial", file=sys.stderr)


def best_yaml_text(cfg: Config, base: Config, header: list[str]) -> str:
    """A complete config as YAML; keys whose value differs from the base config carry ``# [tuned]``."""
    d, b = to_dict(cfg), to_dict(base)
    lines = [f"# {h}" for h in header]
    lines += _yaml_lines(d, b, 0)
    return "\n".join(lines) + "\n"


def _yaml_lines(d: dict[str, Any], b: dict[str, Any] | None, indent: int) -> list[str]:
    out = []
    pad = "  " * indent
    for k, v in d.items():
        bv = b.get(k) if isinstance(b, dict) else None
        if isinstance(v, dict):
            out.append(f"{pad}{k}:")
            out += _yaml_lines(v, bv if isinstance(bv, dict) else None, indent + 1)
        else:
            text = yaml.safe_dump(v, default_flow_style=True, width=1000).strip()
            if text.endswith("\n..."):
                text = text[:-4].strip()
            text = text.removesuffix("...").strip()
            tag = "  # [tuned]" if b is not None and bv != v else ""
            out.append(f"{pad}{k}: {text}{tag}")
    return out


__all__ = ["TuneError", "TuneOptions", "aggregate", "best_yaml_text", "dump_json", "run_tune"]
