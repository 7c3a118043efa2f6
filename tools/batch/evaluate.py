"""Lockstep closed loop of K candidates on measured signals, in the order of ``omr hil`` (``firmware_py/loop.py``).

One cycle k (t = k·Ts), for every candidate at once:

1. the drives' feedback of the plant at t (quantised as the emulated drivers report it, ``plant.BatchDrives``);
2. the estimator: first reading at k = 0, then predict with the torques sent at k − 1 and correct;
3. the controller step on the estimates → τ; the safety supervisor's checks (controller breach, non-finite state,
   |x| or |x + ẋ·lookahead| ≥ margin · kc on the estimates, as :meth:`firmware_py.safety.SafetySupervisor.check`)
   and its clamp; a stopped candidate sends zero torque from then on;
4. the metrics of the row (true state at t, as ``omr hil``'s metrics.json);
5. the plant integrates one period with the applied (quantised) torques.

The metrics are accumulated on the fly over every cycle (no per-cycle log is kept), with the definitions of
:func:`firmware_py.metrics.run_metrics` and :func:`firmware_py.metrics.effort_metrics`.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from firmware_py.config import Config
from tools.batch.controller import BatchDSC, shared
from tools.batch.estimator import BatchEstimator
from tools.batch.plant import _CA, _SA, BatchDrives, BatchPlant

#: controllers the batched path implements (PD has no adaptation to tune)
BATCH_CONTROLLERS = {"blf-dsc": True, "quadratic-dsc": False}


@dataclass
class EvalResult:
    """One candidate's run: the metrics of ``omr hil``'s metrics.json that the batched loop computes."""

    metrics: dict[str, Any]
    stopped: bool
    stop_reason: str
    stop_time_s: float
    extra: dict[str, Any] = field(default_factory=dict)


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _l(a: np.ndarray) -> list[float | None]:
    return [_f(v) for v in np.asarray(a, float).tolist()]


def _wheel_speeds(plant: BatchPlant) -> np.ndarray:
    """ω_w = (1/r) P(θ) q̇ of the true state (eq. 2), (K, 3), as RigidBodyPlant.wheel_speeds."""
    s = plant.s
    th, vx, vy, w = s[2], s[3], s[4], s[5]
    st, ct = np.sin(th), np.cos(th)
    sw = st[None, :] * _CA[:, None] + ct[None, :] * _SA[:, None]
    cw = ct[None, :] * _CA[:, None] - st[None, :] * _SA[:, None]
    sw[0], cw[0] = st, ct
    return (plant.ir * ((-sw * vx + cw * vy) + plant.L * w)).T


def evaluate(cfgs: Sequence[Config], controller: str = "blf-dsc", duration: float | None = None,
             seeds: Sequence[int] | None = None) -> list[EvalResult]:
    """Run K candidate configs in lockstep on measured signals; one :class:`EvalResult` per config.

    Parameters
    ----------
    cfgs : sequence of Config
        Candidates; they share the scenario's structure (reference, Ts, horizon, protocol, RBF size, sub-steps).
    controller : str
        ``blf-dsc`` (eq. 26) or ``quadratic-dsc`` (eq. 47).
    duration : float, optional
        Run length [s]; default ``sim.horizon``.
    seeds : sequence of int, optional
        Per-candidate seeds of the drives' noise (default ``hil.seed``).
    """
    if controller not in BATCH_CONTROLLERS:
        raise ValueError(f"the batched evaluator runs {', '.join(BATCH_CONTROLLERS)}, not {controller!r}")
    K = len(cfgs)
    Ts = float(shared(cfgs, "sim.Ts", lambda c: c.sim.Ts))  # type: ignore[arg-type]
    horizon = duration if duration is not None else float(shared(cfgs, "sim.horizon",  # type: ignore[arg-type]
                                                                 lambda c: c.sim.horizon))
    n = round(horizon / Ts)
    transient = float(shared(cfgs, "metrics.transient_s", lambda c: c.metrics.transient_s))  # type: ignore[arg-type]
    k_tr = min(n, math.ceil(transient / Ts - 1e-9))
    # the scalar filter builds F, B, Q for 1 ms and rebuilds them when the period moves by > 2 %
    dt_model = 1e-3 if abs(Ts - 1e-3) <= 0.02 * 1e-3 else Ts
    plant = BatchPlant(cfgs)
    drives = BatchDrives(cfgs, seeds, Ts)
    est = BatchEstimator(cfgs, dt_model)
    ctrl = BatchDSC(cfgs, barrier=BATCH_CONTROLLERS[controller])
    a = np.asarray
    x1_0 = a([c.initial.x1 for c in cfgs], float)
    x2_0 = a([c.initial.x2 for c in cfgs], float)
    kc1 = a([c.constraints.kc1 for c in cfgs], float)
    kc2 = a([c.constraints.kc2 for c in cfgs], float)
    lo = -a([c.constraints.tau_min for c in cfgs], float)
    hi = a([c.constraints.tau_max for c in cfgs], float)
    tol = 1e-9 * np.maximum(hi, -lo)
    sc = [c.safety for c in cfgs]
    lim1 = a([s.x1_margin for s in sc])[:, None] * kc1
    lim2 = a([s.x2_margin for s in sc])[:, None] * kc2
    LA = a([s.lookahead_s for s in sc], float)[:, None]
    plant.reset(x1_0, x2_0)
    ctrl.reset()

    # accumulators, one row per candidate, updated for all candidates every cycle; a candidate that stops has its
    # rows copied into ``frozen`` at its stop row (the loop records no row after it)
    running = np.ones(K, bool)
    stop_k = np.full(K, -1)
    reason = np.array(["completed"] * K, dtype=object)
    acc_names = ("r1max", "r2max", "v1ax", "v2ax", "v1any", "v2any", "taumax", "vmax", "e2", "e2_tail", "sat",
                 "ew_tau2", "ew_tv", "ew_lim", "ew_rows", "ev2", "evmax", "ep2", "rho_final", "rows")
    A: dict[str, np.ndarray] = {nm: np.zeros(K if nm in ("v1any", "v2any", "ew_rows", "rho_final", "rows")
                                             else (K, 3)) for nm in acc_names}
    frozen = {nm: np.zeros_like(v) for nm, v in A.items()}
    k_tail = int(0.8 * n) if n >= 5 else 0
    # checkpoints of Σe² for the final window of runs that stop early
    ck_every = 100
    ck = np.zeros((n // ck_every + 2, K, 3))
    # safety supervisor's prediction filter (per candidate)
    acc = np.zeros((K, 3))
    x2_prev = np.zeros((K, 3))
    t_prev = math.nan
    bad_tau = np.zeros(K, bool)
    tau_prev = np.zeros((K, 3))
    inv_kc1, inv_kc2 = 1.0 / kc1, 1.0 / kc2

    angle, speed = drives.feedback(plant.s[6:9].T, _wheel_speeds(plant))
    with np.errstate(all="ignore"):
        for k in range(n):
            t = k * Ts
            if k == 0:
                est.start(x1_0, x2_0, angle, speed)
            else:
                est.update(angle, speed, tau_prev)
            ex1, ex2 = est.x1, est.x2
            tau = ctrl.step(t, ex1, ex2)
            # safety supervisor (firmware_py/safety.py: check, then clamp) for the candidates still running; the
            # first check that fires names the stop
            dt = t - t_prev
            if dt > 0.0:
                inv_dt = 1.0 / dt
                beta = dt / (dt + LA)
            else:
                inv_dt = 0.0
                beta = 0.0 * LA
            a1_ = np.maximum(np.abs(ex1), np.abs(ex1 + ex2 * LA))  # |x1| now or predicted (ẋ1 = x2)
            acc += beta * ((ex2 - x2_prev) * inv_dt - acc)  # ẋ2 low-passed with time constant lookahead
            b_ = np.maximum(np.abs(ex2), np.abs(ex2 + acc * LA))
            x2_prev = ex2.copy()
            t_prev = t
            trip_limit = ((a1_ >= lim1) | (b_ >= lim2)).any(axis=1)
            trip_nonfin = ~(np.isfinite(ex1).all(axis=1) & np.isfinite(ex2).all(axis=1)) | bad_tau
            trip = (ctrl.breach | trip_nonfin | trip_limit) & running
            if trip.any():
                idx = np.flatnonzero(trip)
                for j in idx:
                    reason[j] = ("barrier" if ctrl.breach[j] else "non_finite" if trip_nonfin[j] else "state_limit")
                stop_k[idx] = k
                running = running & ~trip
            # clamp: NaN → 0, ±Inf → the limit (and a stop on the next cycle); zero outside running
            tc = np.minimum(np.maximum(tau, lo), hi)
            nan = np.isnan(tau)
            bad_tau = (nan | np.isinf(tau)).any(axis=1)
            tc[nan] = 0.0
            if not running.all():
                tc[~running] = 0.0
            # metrics of this row (true state at t, as omr hil's metrics.json)
            x1t, x2t = plant.s[0:3].T, plant.s[3:6].T
            A["rows"] += 1.0
            r1 = np.abs(x1t) * inv_kc1
            r2 = np.abs(x2t) * inv_kc2
            np.maximum(A["r1max"], r1, out=A["r1max"])
            np.maximum(A["r2max"], r2, out=A["r2max"])
            b1_, b2_ = r1 >= 1.0, r2 >= 1.0
            A["v1ax"] += b1_
            A["v2ax"] += b2_
            A["v1any"] += b1_.any(axis=1)
            A["v2any"] += b2_.any(axis=1)
            v = ctrl.v
            np.maximum(A["taumax"], np.abs(tc), out=A["taumax"])
            np.maximum(A["vmax"], np.abs(v), out=A["vmax"])
            err = x1t - ctrl.x1d
            ee = err * err
            A["e2"] += ee
            if k >= k_tail:
                A["e2_tail"] += ee
            A["sat"] += (v < lo - 1e-12) | (v > hi + 1e-12)
            dv = ex2 - x2t
            A["ev2"] += dv * dv
            np.maximum(A["evmax"], np.abs(dv), out=A["evmax"])
            dp = ex1 - x1t
            A["ep2"] += dp * dp
            if k >= k_tr:
                A["ew_tau2"] += tc * tc
                A["ew_tv"] += np.abs(tc - tau_prev) if k > 0 else 0.0
                A["ew_lim"] += (tc >= hi - tol) | (tc <= lo + tol) | (v > hi + 1e-12) | (v < lo - 1e-12)
                A["ew_rows"] += 1.0
            A["rho_final"][:] = ctrl.rho
            if k % ck_every == 0:
                ck[k // ck_every] = A["e2"]
            if trip.any():  # the stop row is the last row of these candidates
                for nm, arr in A.items():
                    frozen[nm][idx] = arr[idx]
            tau_prev = tc
            if not running.any():
                break
            # the plant: one period with the drives' torques
            plant.step(drives.applied(tc), Ts)
            angle, speed = drives.feedback(plant.s[6:9].T, _wheel_speeds(plant))
    # candidates stopped before the end (or stopped by no check but cut off here) read their frozen rows
    stopped_mask = stop_k >= 0
    for nm, arr in A.items():
        arr[stopped_mask] = frozen[nm][stopped_mask]
    rows, r1max, r2max, v1ax, v2ax = A["rows"], A["r1max"], A["r2max"], A["v1ax"], A["v2ax"]
    v1any, v2any, taumax, vmax, e2, e2_tail = A["v1any"], A["v2any"], A["taumax"], A["vmax"], A["e2"], A["e2_tail"]
    sat, ew_tau2, ew_tv, ew_lim, ew_rows = A["sat"], A["ew_tau2"], A["ew_tv"], A["ew_lim"], A["ew_rows"]
    ev2, evmax, ep2, rho_final = A["ev2"], A["evmax"], A["ep2"], A["rho_final"]

    out = []
    for j in range(K):
        nj = int(rows[j])
        if stop_k[j] < 0:
            tail = e2_tail[j] / max(n - k_tail, 1)
        else:  # an early stop: the last ~20 % of its rows, from the checkpoints (±ck_every cycles)
            k0 = int(0.8 * nj) // ck_every
            tail = (e2[j] - ck[k0, j]) / max(nj - k0 * ck_every, 1)
        wr = ew_rows[j]
        effort: dict[str, Any] = {"transient_s": transient, "window_s": float(wr * Ts)}
        if wr > 0:
            effort.update(tau_rms=_l(np.sqrt(ew_tau2[j] / wr)), tv_rate=_l(ew_tv[j] / (wr * Ts)),
                          saturation_fraction=_l(ew_lim[j] / wr), rho_hat_final=_f(rho_final[j]))
        else:
            effort.update(tau_rms=[None] * 3, tv_rate=[None] * 3, saturation_fraction=[None] * 3,
                          rho_hat_final=None)
        m = {
            "controller": controller,
            "duration_s": float(nj * Ts),
            "steps": nj,
            "max_state_ratio": {"x1": _l(r1max[j]), "x2": _l(r2max[j])},
            "violation_time_s": {"x1": float(v1any[j] * Ts), "x2": float(v2any[j] * Ts)},
            "violation_time_s_axis": {"x1": _l(v1ax[j] * Ts), "x2": _l(v2ax[j] * Ts)},
            "max_abs_torque": _l(taumax[j]),
            "max_abs_demand": _l(vmax[j]),
            "rms_error": _l(np.sqrt(e2[j] / max(nj, 1))),
            "final_rms_error": _l(np.sqrt(tail)),
            "saturation_fraction": _l(sat[j] / max(nj, 1)),
            "effort": effort,
            "estimator": {"velocity_rms_error": _l(np.sqrt(ev2[j] / max(nj, 1))),
                          "velocity_max_error": _l(evmax[j]),
                          "pose_rms_error": _l(np.sqrt(ep2[j] / max(nj, 1)))},
            "stopped": bool(stop_k[j] >= 0),
            "stop_reason": str(reason[j]),
        }
        st_t = float(stop_k[j] * Ts) if stop_k[j] >= 0 else math.nan
        out.append(EvalResult(m, bool(stop_k[j] >= 0), str(reason[j]), st_t))
    return out


def _eval_chunk(args: tuple[list[Config], str, float | None, list[int] | None]) -> list[EvalResult]:
    cfgs, controller, duration, seeds = args
    return evaluate(cfgs, controller, duration, seeds)


def default_batch_size(n: int, jobs: int) -> int:
    """Candidates per batch: all of them split evenly over the jobs, at most 128 per batch."""
    per = math.ceil(n / max(jobs, 1))
    return max(1, min(128, per))


def evaluate_many(cfgs: Sequence[Config], controller: str = "blf-dsc", duration: float | None = None,
                  seeds: Sequence[int] | None = None, jobs: int = 1, batch: int | None = None,
                  pool: Any = None) -> list[EvalResult]:
    """:func:`evaluate` over many configs in batches of ``batch``, on ``jobs`` processes (or a given pool)."""
    cfgs = list(cfgs)
    if not cfgs:
        return []
    b = batch or default_batch_size(len(cfgs), jobs)
    chunks = [(cfgs[i : i + b], controller, duration, None if seeds is None else list(seeds[i : i + b]))
              for i in range(0, len(cfgs), b)]
    if pool is None and (jobs <= 1 or len(chunks) == 1):
        parts = [_eval_chunk(c) for c in chunks]
    elif pool is not None:
        parts = list(pool.map(_eval_chunk, chunks))
    else:
        with make_pool(jobs) as p:
            parts = list(p.map(_eval_chunk, chunks))
    return [r for part in parts for r in part]


def make_pool(jobs: int) -> Any:
    """A process pool for batched evaluation: spawned workers (nothing inherited from the parent's threads); a worker
    that dies (killed, out of memory) raises BrokenProcessPool instead of hanging the map."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one BLAS thread per worker: the workers are the parallelism
    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))
