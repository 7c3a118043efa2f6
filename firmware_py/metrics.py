"""Run metrics (SYSTEM.md contract ``metrics.json``) and the ``trace.csv`` writer — out of the loop.

Both work on whole logged arrays after a run; nothing here is called from a control step.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.results import atomic_open

#: the columns every trace.csv starts with (SYSTEM.md contract)
TRACE_COLUMNS = (
    "t", "x", "y", "theta", "vx", "vy", "omega", "x_d", "y_d", "theta_d",
    "tau1", "tau2", "tau3", "v1", "v2", "v3",
)


def run_metrics(
    controller: str,
    t: np.ndarray,
    x1: np.ndarray,
    x2: np.ndarray,
    x1d: np.ndarray,
    tau: np.ndarray,
    v: np.ndarray,
    kc1: Sequence[float],
    kc2: Sequence[float],
    tau_min: Sequence[float],
    tau_max: Sequence[float],
    Ts: float,
) -> dict[str, Any]:
    """The metrics of SYSTEM.md from full-rate logs (one row per control step).

    ``violation_time_s`` {x1, x2} is the time during which any axis is at or beyond its bound;
    ``violation_time_s_axis`` gives it per axis.
    """
    n = len(t)
    assert n > 0 and x1.shape == (n, 3) and tau.shape == (n, 3)
    kc1a, kc2a = np.asarray(kc1, float), np.asarray(kc2, float)
    r1 = np.abs(x1) / kc1a
    r2 = np.abs(x2) / kc2a
    v1 = r1 >= 1.0
    v2 = r2 >= 1.0
    e = x1 - x1d
    tail = e[int(0.8 * n) :] if n >= 5 else e
    lo, hi = -np.asarray(tau_min, float), np.asarray(tau_max, float)
    sat = (v < lo - 1e-12) | (v > hi + 1e-12)
    return {
        "controller": controller,
        "duration_s": float(n * Ts),
        "steps": int(n),
        "max_state_ratio": {"x1": _l(r1.max(axis=0)), "x2": _l(r2.max(axis=0))},
        "violation_time_s": {"x1": float(v1.any(axis=1).sum() * Ts), "x2": float(v2.any(axis=1).sum() * Ts)},
        "violation_time_s_axis": {"x1": _l(v1.sum(axis=0) * Ts), "x2": _l(v2.sum(axis=0) * Ts)},
        "max_abs_torque": _l(np.abs(tau).max(axis=0)),
        "max_abs_demand": _l(np.abs(v).max(axis=0)),
        "rms_error": _l(np.sqrt(np.mean(e**2, axis=0))),
        "final_rms_error": _l(np.sqrt(np.mean(tail**2, axis=0))),
        "saturation_fraction": _l(sat.mean(axis=0)),
    }


def effort_metrics(
    tau: np.ndarray,
    v: np.ndarray,
    rho_hat: np.ndarray | None,
    tau_min: Sequence[float],
    tau_max: Sequence[float],
    Ts: float,
    transient_s: float,
) -> dict[str, Any]:
    """The ``effort`` block of metrics.json from every control cycle after ``transient_s``.

    Parameters
    ----------
    tau : ndarray, shape (n, 3)
        Applied (sent) wheel torques of every cycle [N·m] — the full-rate log, never a decimated trace.
    v : ndarray, shape (n, 3)
        Designed (unsaturated) torques v of eq. 7–8 [N·m].
    rho_hat : ndarray, shape (n,), or None
        ρ̂ of the robust term (eq. 29) per cycle; None for a controller without one (PD).
    tau_min, tau_max : sequences of 3 float
        Torque limits, τ ∈ [−tau_min, tau_max] [N·m].
    Ts : float
        Control period [s].
    transient_s : float
        Cycles with t < transient_s are left out (``metrics.transient_s``).

    Returns
    -------
    dict
        ``transient_s``, ``window_s`` (time the block covers), per wheel ``tau_rms`` [N·m] (rms of τ),
        ``tv_rate`` [N·m/s] (Σ|τ[k] − τ[k−1]| over the window divided by its length: the chattering index,
        total variation per second), ``saturation_fraction`` (share of the window's cycles with τ at a limit
        or the demand v beyond it) and ``rho_hat_final`` (ρ̂ at the last cycle; null without ρ̂). With no cycle
        after the transient (a run shorter than it) every figure is null.
    """
    n = len(tau)
    assert tau.shape == (n, 3) and v.shape == (n, 3)
    k0 = min(n, math.ceil(transient_s / Ts - 1e-9))
    w = tau[k0:]
    m = len(w)
    out: dict[str, Any] = {"transient_s": float(transient_s), "window_s": float(m * Ts)}
    if m == 0:
        out.update({"tau_rms": [None] * 3, "tv_rate": [None] * 3, "saturation_fraction": [None] * 3,
                    "rho_hat_final": None})
        return out
    lo, hi = -np.asarray(tau_min, float), np.asarray(tau_max, float)
    tol = 1e-9 * np.maximum(hi, -lo)
    vw = v[k0:]
    at_limit = (w >= hi - tol) | (w <= lo + tol) | (vw > hi + 1e-12) | (vw < lo - 1e-12)
    # the first difference reaches back one cycle before the window when there is one (Σ over the window's
    # own m cycles, divided by their m·Ts)
    prev = tau[k0 - 1 : k0] if k0 > 0 else w[:1]
    tv = np.abs(np.diff(np.vstack([prev, w]), axis=0)).sum(axis=0) / (m * Ts)
    out["tau_rms"] = _l(np.sqrt(np.mean(w**2, axis=0)))
    out["tv_rate"] = _l(tv)
    out["saturation_fraction"] = _l(at_limit.mean(axis=0))
    out["rho_hat_final"] = None if rho_hat is None or len(rho_hat) == 0 else _f(float(rho_hat[-1]))
    return out


def _l(a: np.ndarray) -> list[float]:
    return [_f(x) for x in np.asarray(a, float).tolist()]


def _f(x: float) -> float | None:
    return x if math.isfinite(x) else None  # JSON has no NaN/Inf: null


def write_metrics(path: Path, metrics: dict[str, Any]) -> None:
    """Write metrics.json atomically (complete or absent; :mod:`firmware_py.results`)."""
    text = json.dumps(metrics, indent=2, allow_nan=False) + "\n"
    with atomic_open(path) as fh:
        fh.write(text)


def write_trace(path: Path, columns: Sequence[str], data: np.ndarray) -> None:
    """Header row, then one row per logged step (``%.9g``: full float32, ample for float64 states)."""
    assert data.ndim == 2 and data.shape[1] == len(columns)
    assert tuple(columns[: len(TRACE_COLUMNS)]) == TRACE_COLUMNS
    fmt = ",".join(["%.9g"] * len(columns))
    with atomic_open(path, newline="") as fh:  # complete or absent (firmware_py.results)
        fh.write(",".join(columns) + "\n")
        fh.write("\n".join(fmt % tuple(row) for row in data.tolist()))
        fh.write("\n")


def read_trace(path: Path) -> tuple[list[str], np.ndarray]:
    """Read a trace.csv back (for plots and tests)."""
    with path.open(encoding="utf-8") as fh:
        cols = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return cols, data
