"""What a run on a bus writes (metrics.json, trace.csv), computed after the loop from its telemetry.

:func:`loop_metrics` is shared by the robot (``omr run``, ``omr spin``) and the HIL: the SYSTEM.md metrics
on the state the caller passes (the robot has only its estimate; the HIL passes the plant's true state),
plus ``loop``, ``can``, ``safety`` and ``bring_up``. :func:`robot_outputs` is the robot's whole set: it has
no plant, so its trace holds the estimate and the controller's internals, and nothing of a simulator (no
"true F": that is the HIL's, which knows the true plant).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.bringup import BringUpResult
from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_REASONS, frame_bits
from firmware_py import kernels
from firmware_py.config import Config
from firmware_py.controllers import SIGNALS
from firmware_py.controllers.base import N_SIGNALS
from firmware_py.loop import TELEMETRY_COLUMNS, LoopResult
from firmware_py.metrics import TRACE_COLUMNS, effort_metrics, run_metrics
from firmware_py.safety import SafetySupervisor

_C = {c: i for i, c in enumerate(TELEMETRY_COLUMNS)}
_SIG0 = _C["sig0"]

#: the controller's internals after the contract columns (as in omr sim's trace, without the simulator's F)
INTERNAL_COLUMNS = (
    "vx_d", "vy_d", "omega_d",
    "z1_x", "z1_y", "z1_theta", "z2_x", "z2_y", "z2_theta",
    "alpha_x", "alpha_y", "alpha_theta", "zeta2_x", "zeta2_y", "zeta2_theta",
    "Fhat_x", "Fhat_y", "Fhat_theta", "lam_x", "lam_y", "lam_theta", "rho_hat",
)
#: trace.csv of a run on the robot: the state columns are the estimate (the robot has nothing else)
ROBOT_TRACE_COLUMNS = TRACE_COLUMNS + INTERNAL_COLUMNS


def signal(res: LoopResult, name: str) -> np.ndarray:
    """One controller signal (see :data:`firmware_py.controllers.SIGNALS`) over the run, shape (n, k)."""
    off, n = SIGNALS[name]
    return res.telemetry[:, _SIG0 + off : _SIG0 + off + n]


def estimate(res: LoopResult) -> np.ndarray:
    """The estimated state [x, y, θ, vx, vy, ω] over the run, shape (n, 6)."""
    return res.telemetry[:, 1:7]


def loop_metrics(
    cfg: Config,
    name: str,
    res: LoopResult,
    x1: np.ndarray,
    x2: np.ndarray,
    group: MotorGroup,
    wall_s: float,
    safety: SafetySupervisor,
    bring_up: BringUpResult | None = None,
) -> dict[str, Any]:
    """metrics.json of a run on a bus: SYSTEM.md's metrics on ``x1``, ``x2``, then loop, can, safety."""
    tel = res.telemetry
    t = tel[:, 0]
    tau = tel[:, 7:10]
    c = cfg.constraints
    m = run_metrics(name, t, x1, x2, signal(res, "x1d"), tau, signal(res, "v"), c.kc1, c.kc2, c.tau_min, c.tau_max,
                    cfg.sim.Ts)
    rho = signal(res, "rho_hat")[:, 0] if name != "pd" else None
    m["effort"] = effort_metrics(tau, signal(res, "v"), rho, c.tau_min, c.tau_max, cfg.sim.Ts,
                                 cfg.metrics.transient_s)  # every cycle, not the decimated trace (issue 7)
    m["loop"] = dict(res.timing)
    ph = tel[:, _C["us_collect"] : _C["us_collect"] + 4]
    m["loop"]["phase_us"] = {
        col[3:]: {"p50": float(np.percentile(ph[:, j], 50)), "p99": float(np.percentile(ph[:, j], 99))}
        for j, col in enumerate(("us_collect", "us_estimate", "us_control", "us_send"))
    } if len(ph) else {}
    m["loop"]["clock"] = cfg.loop.clock
    m["loop"]["kernels"] = kernels.name()  # the controller's arithmetic: "c" (compiled) or "python"
    m["loop"]["wall_s"] = wall_s
    dur = max(len(t) * cfg.sim.Ts if cfg.loop.clock == "lockstep" else wall_s, 1e-9)
    bits = frame_bits(8)
    m["can"] = {
        "tx": group.tx, "rx": group.rx, "dropped": group.dropped, "rejected": group.rejected,
        "rejected_by_reason": {REJECT_REASONS[k]: n for k, n in enumerate(group.reject_counts) if k and n},
        "bus_load": (group.tx + group.rx) * bits / (cfg.bus.bitrate * dur),
        "protocol": cfg.motors.protocol, "interface": cfg.bus.interface,
        "kernel_filters": group.kernel_filters,
        "codec": "c" if group.compiled else "python",  # the motor group's cycle: compiled (drivers/_codec.c) or not
    }
    m["safety"] = safety.summary()
    if bring_up is not None:
        m["bring_up"] = {"steps": list(bring_up.completed), "duration_s": round(bring_up.duration_s, 6)}
    return m


def robot_outputs(
    cfg: Config,
    name: str,
    res: LoopResult,
    group: MotorGroup,
    wall_s: float,
    safety: SafetySupervisor,
    bring_up: BringUpResult | None = None,
) -> tuple[dict[str, Any], tuple[str, ...], np.ndarray]:
    """(metrics, trace columns, trace table) of a run on the robot, from its estimate."""
    est = estimate(res)
    x1, x2 = est[:, :3], est[:, 3:]
    m = loop_metrics(cfg, name, res, x1, x2, group, wall_s, safety, bring_up)
    m["state_source"] = "estimate"  # no plant on a robot: constraints and errors are judged on the estimate
    sel = slice(None, None, cfg.sim.trace_every)
    t = res.telemetry[:, 0]
    s = lambda nm: signal(res, nm)[sel]  # noqa: E731
    table = np.hstack([
        t[sel, None], x1[sel], x2[sel], s("x1d"), res.telemetry[sel, 7:10], s("v"), s("x1d_dot"), s("z1"),
        s("z2"), s("alpha"), s("zeta2"), s("F_hat"), s("lam"), s("rho_hat"),
    ])
    assert table.shape[1] == len(ROBOT_TRACE_COLUMNS)
    return m, ROBOT_TRACE_COLUMNS, table


assert N_SIGNALS == sum(n for _, n in SIGNALS.values())
