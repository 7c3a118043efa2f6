"""Closed-loop numerical simulation (``omr sim``): a controller against the true plant, no CAN.

Zero-order hold of τ over each period Ts; the plant integrates with RK4 (CONTROL.md §5). Every step is
logged in memory (metrics use every step); ``trace.csv`` keeps every ``sim.trace_every``-th.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.config import Config
from firmware_py.controllers import SIGNALS, Controller, make_controller
from firmware_py.controllers.base import N_SIGNALS
from firmware_py.metrics import TRACE_COLUMNS, effort_metrics, run_metrics, write_metrics, write_trace
from firmware_py.model import WHEEL_ANGLES
from firmware_py.status import Progress
from hil.plant import RigidBodyPlant

# columns of the in-memory log: t, x1, x2, controller signals
_LOG_T, _LOG_X1, _LOG_X2, _LOG_SIG = 0, 1, 4, 7
LOG_WIDTH = 7 + N_SIGNALS


@dataclass
class SimResult:
    """A finished run: full-rate log, metrics and what stopped it."""

    controller: str
    log: np.ndarray  # (steps, LOG_WIDTH)
    metrics: dict[str, Any]
    stopped: bool
    stop_reason: str
    wall_s: float
    F_true: np.ndarray = field(repr=False)  # true F + d at each step (n, 3)

    def sig(self, name: str) -> np.ndarray:
        o, n = SIGNALS[name]
        return self.log[:, _LOG_SIG + o : _LOG_SIG + o + n]

    @property
    def t(self) -> np.ndarray:
        return self.log[:, _LOG_T]

    @property
    def x1(self) -> np.ndarray:
        return self.log[:, _LOG_X1 : _LOG_X1 + 3]

    @property
    def x2(self) -> np.ndarray:
        return self.log[:, _LOG_X2 : _LOG_X2 + 3]


def true_drift(cfg: Config, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """F(x2) + G(θ) τ_d(t) with the plant's true parameters, vectorised over a log (eq. 5–6)."""
    p = cfg.plant.params()
    d = cfg.plant.disturbance
    td = np.asarray(d.amplitude) * np.sin(np.outer(t, d.frequency) + np.asarray(d.phase))  # (n, 3)
    th, vx, vy, w = x1[:, 2], x2[:, 0], x2[:, 1], x2[:, 2]
    out = np.empty_like(x2)
    out[:, 0] = p.a1 * vx - p.a2 * w * vy
    out[:, 1] = p.a2 * w * vx + p.a1 * vy
    out[:, 2] = p.a3 * w
    for i, a in enumerate(WHEEL_ANGLES):
        out[:, 0] += -p.b1 * np.sin(th + a) * td[:, i]
        out[:, 1] += p.b1 * np.cos(th + a) * td[:, i]
        out[:, 2] += p.b2 * td[:, i]
    return out


def simulate(cfg: Config, controller: str | Controller, duration: float | None = None,
             stop: threading.Event | None = None, progress: Progress | None = None) -> SimResult:
    """Run one controller on the plant for ``duration`` (default: ``sim.horizon``).

    ``stop``: set (by a signal handler) to end the run early; the steps so far are the result, with
    ``stopped`` and ``stop_reason`` ``"signal"``. ``progress``: its ``done`` is set to the step count every
    1024 steps (and ``total`` to the steps to do), for a status line drawn by another thread.
    """
    ctrl = make_controller(controller, cfg) if isinstance(controller, str) else controller
    Ts = cfg.sim.Ts
    n = round((duration if duration is not None else cfg.sim.horizon) / Ts)
    if n < 1:
        raise ValueError(f"a run of {duration} s is shorter than one control period ({Ts} s)")
    plant = RigidBodyPlant(cfg.plant)
    plant.reset(cfg.initial.x1, cfg.initial.x2)
    log = np.zeros((n, LOG_WIDTH))
    substeps = cfg.plant.substeps
    step, pstep = ctrl.step, plant.step
    x1, x2, sig = plant.x1, plant.x2, ctrl.signals
    stopped = (stop or threading.Event()).is_set
    interrupted = False
    w0 = time.perf_counter()
    k = 0
    if progress is not None:
        progress.total = n
    for k in range(n):
        if k and stopped():  # (at least one step: a result is never empty)
            interrupted = True  # the last row written is step k − 1
            break
        if progress is not None and not k & 1023:
            progress.done = k
        t = k * Ts
        tau = step(t, x1, x2)
        row = log[k]
        row[0] = t
        row[1:4] = x1
        row[4:7] = x2
        row[7:] = sig
        if ctrl.breach:
            break
        pstep(tau, Ts, substeps)
    wall = time.perf_counter() - w0
    steps = k if interrupted else k + 1
    log = log[:steps]
    res_t, res_x1, res_x2 = log[:, 0], log[:, 1:4], log[:, 4:7]
    o_tau, o_v, o_xd = SIGNALS["tau"][0] + 7, SIGNALS["v"][0] + 7, SIGNALS["x1d"][0] + 7
    c = cfg.constraints
    metrics = run_metrics(
        ctrl.name, res_t, res_x1, res_x2, log[:, o_xd : o_xd + 3], log[:, o_tau : o_tau + 3],
        log[:, o_v : o_v + 3], c.kc1, c.kc2, c.tau_min, c.tau_max, Ts,
    )
    o_rho = SIGNALS["rho_hat"][0] + 7
    metrics["effort"] = effort_metrics(log[:, o_tau : o_tau + 3], log[:, o_v : o_v + 3],
                                       log[:, o_rho] if hasattr(ctrl, "rho") else None, c.tau_min, c.tau_max, Ts,
                                       cfg.metrics.transient_s)
    stopped_early = ctrl.breach or interrupted
    reason = ctrl.breach_reason if ctrl.breach else ("signal" if interrupted else ctrl.breach_reason)
    metrics["stopped"] = stopped_early
    metrics["stop_reason"] = reason
    metrics["wall_s"] = wall
    F = true_drift(cfg, res_t, res_x1, res_x2)
    return SimResult(ctrl.name, log, metrics, stopped_early, reason, wall, F)


#: extra trace columns after the contract's
EXTRA_COLUMNS = (
    "vx_d", "vy_d", "omega_d",
    "z1_x", "z1_y", "z1_theta", "z2_x", "z2_y", "z2_theta",
    "alpha_x", "alpha_y", "alpha_theta", "zeta2_x", "zeta2_y", "zeta2_theta",
    "Fhat_x", "Fhat_y", "Fhat_theta", "Ftrue_x", "Ftrue_y", "Ftrue_theta",
    "lam_x", "lam_y", "lam_theta", "rho_hat",
)


def trace_table(res: SimResult, every: int) -> tuple[tuple[str, ...], np.ndarray]:
    """The trace.csv table: contract columns, then internals, every ``every``-th step."""
    sel = slice(None, None, every)
    parts = [
        res.t[sel, None], res.x1[sel], res.x2[sel], res.sig("x1d")[sel], res.sig("tau")[sel], res.sig("v")[sel],
        res.sig("x1d_dot")[sel], res.sig("z1")[sel], res.sig("z2")[sel], res.sig("alpha")[sel],
        res.sig("zeta2")[sel], res.sig("F_hat")[sel], res.F_true[sel], res.sig("lam")[sel],
        res.sig("rho_hat")[sel],
    ]
    return TRACE_COLUMNS + EXTRA_COLUMNS, np.hstack(parts)


def write_run(res: SimResult, out_dir: Path, every: int) -> Path:
    """Write ``out_dir/<controller>/metrics.json`` and ``trace.csv``; returns the folder."""
    d = out_dir / res.controller
    d.mkdir(parents=True, exist_ok=True)
    write_metrics(d / "metrics.json", res.metrics)
    cols, table = trace_table(res, every)
    write_trace(d / "trace.csv", cols, table)
    return d


