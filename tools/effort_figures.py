"""``torque_detail.png``: the applied wheel torques at full rate — a 1 s zoom and their spectrum (issue 7).

Drawn from every control cycle (the simulation log or the HIL telemetry), not from the decimated trace: a torque
that chatters at the control rate is invisible at ``sim.trace_every`` = 10. Left: the last second of the run,
applied τ and demanded v against the limits. Right: the amplitude spectrum of τ after ``metrics.transient_s``
(Welch average of Hann-windowed segments), where estimator noise through the barrier's gain shows as a floor up
to the Nyquist frequency and chattering between the limits as a broad peak.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tools import figures

if TYPE_CHECKING:
    from firmware_py.config import Config
    from hil.sim import SimResult

FILE = "torque_detail.png"
ZOOM_S = 1.0


def spectrum(x: np.ndarray, Ts: float, segment: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum [unit/√Hz] of ``x`` (Welch, Hann windows, 50 % overlap)."""
    n = len(x)
    seg = min(segment, n)
    if seg < 16:
        return np.zeros(0), np.zeros(0)
    w = np.hanning(seg)
    step = seg // 2
    acc = np.zeros(seg // 2 + 1)
    k = 0
    for s0 in range(0, n - seg + 1, step):
        y = x[s0 : s0 + seg]
        y = (y - y.mean()) * w
        acc += np.abs(np.fft.rfft(y)) ** 2
        k += 1
    psd = acc / max(k, 1) * 2.0 * Ts / (w**2).sum()
    f = np.fft.rfftfreq(seg, Ts)
    return f[1:], np.sqrt(psd[1:])


def torque_detail(folder: Path, name: str, t: np.ndarray, tau: np.ndarray, v: np.ndarray,
                  tau_min: Sequence[float], tau_max: Sequence[float], Ts: float, transient_s: float,
                  effort: dict | None = None) -> Path:
    """Write ``folder/torque_detail.png`` from full-rate t (n,), τ (n, 3), v (n, 3)."""
    fig, axs = figures._new_figure(3, 2, f"{name}: wheel torque at full rate (1/Ts = {1 / Ts:g} Hz)", (13, 8))
    zoom = t >= t[-1] - ZOOM_S
    late = t >= transient_s
    for i in range(3):
        ax = axs[i, 0]
        ax.plot(t[zoom], v[zoom, i], color="C1", lw=0.8, alpha=0.8, label="demanded v")
        ax.plot(t[zoom], tau[zoom, i], color="C0", lw=1.0, label="applied τ")
        ax.axhline(tau_max[i], color="k", ls="--", lw=0.8)
        ax.axhline(-tau_min[i], color="k", ls="--", lw=0.8, label="limits")
        ax.set_ylabel(f"wheel {i + 1} [N·m]")
        ax.legend(loc="upper right", fontsize=8)
        bx = axs[i, 1]
        if late.sum() >= 16:
            f, a = spectrum(tau[late, i], Ts)
            bx.loglog(f, np.maximum(a, 1e-12), color="C0", lw=0.8)
        bx.set_ylabel("|τ| [N·m/√Hz]")
        if effort and effort.get("tv_rate") and effort["tv_rate"][i] is not None:
            bx.set_title(f"τ rms {effort['tau_rms'][i]:.3g} N·m, Σ|Δτ|/s {effort['tv_rate'][i]:.3g} N·m/s, "
                         f"at ±τ_max {100 * effort['saturation_fraction'][i]:.2f} %", fontsize=9)
    axs[0, 0].set_title(f"the last {ZOOM_S:g} s", fontsize=11)
    if not axs[0, 1].get_title():
        axs[0, 1].set_title(f"spectrum after t = {transient_s:g} s", fontsize=11)
    axs[-1, 0].set_xlabel("t [s]")
    axs[-1, 1].set_xlabel("frequency [Hz]")
    return figures._save(fig, Path(folder) / FILE)


def from_sim(folder: Path, cfg: Config, res: SimResult) -> Path:
    """``omr sim``: the figure of one controller's run from its full-rate log."""
    c = cfg.constraints
    return torque_detail(folder, res.controller, res.t, res.sig("tau"), res.sig("v"), c.tau_min, c.tau_max,
                         cfg.sim.Ts, cfg.metrics.transient_s, res.metrics.get("effort"))


def from_telemetry(folder: Path, name: str, tel: np.ndarray, cfg: Config, metrics: dict[str, Any]) -> Path | None:
    """``omr hil``: the figure from the loop's full-rate telemetry (torques sent, the controller's v)."""
    from firmware_py.controllers import SIGNALS
    from firmware_py.loop import TELEMETRY_COLUMNS

    if len(tel) < 2:
        return None
    col = {n: i for i, n in enumerate(TELEMETRY_COLUMNS)}
    o = col["sig0"] + SIGNALS["v"][0]
    c = cfg.constraints
    return torque_detail(folder, name, tel[:, col["t"]], tel[:, col["tau1"] : col["tau1"] + 3], tel[:, o : o + 3],
                         c.tau_min, c.tau_max, cfg.sim.Ts, cfg.metrics.transient_s, metrics.get("effort"))
