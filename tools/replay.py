"""``omr replay``: a CAN log decoded offline into wheel states and the estimator's output.

Nothing here decodes a frame itself: the frames go through the robot's own :class:`~drivers.motor_group.MotorGroup`
(the protocol's ``decode`` for feedback, ``decode_command`` for the torque commands, the same wheel configs and
gear/direction conversion) into the robot's own estimator (the loop's Kalman filters and odometry), cycle by
cycle as the loop ran them:

* a control cycle starts at a torque command frame, later than the current cycle's, for a wheel that the current
  cycle has already commanded (the loop sends one command per wheel per cycle: ODrive one frame per axis, DJI one
  frame for up to four ESCs), so no period is assumed: a log with wall-clock timestamps of a slow machine replays
  cycle for cycle too; the start-up's and the safe stop's zero-torque frames are cycles of their own where their
  time differs from the loop's (on wall-clock logs);
* before it, the estimator fuses the feedback received since the previous cycle, with the wheel torques in
  force (the previous cycle's commands) — exactly the loop's collect → estimate → control → send order;
* time is the log's, from the first torque command (t = 0, the loop's first cycle); in a lockstep HIL log that is
  the simulated time the loop ran on. With ``loop.clock: realtime`` each fresh angle is carried forward to the
  cycle's time by its own age and a reading older than five periods is not fused: the loop's own function
  (firmware_py/fusion.py).
"""

from __future__ import annotations

import json
import math
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.bus import open_bus
from drivers.canlog import read_can_log
from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_REASONS, get_protocol
from firmware_py.config import Config
from firmware_py.fusion import carry_forward, carry_speeds, max_reading_age
from firmware_py.results import atomic_open, clear_outputs, write_atomic

#: columns of replay.csv
COLUMNS: tuple[str, ...] = (
    "t",
    "angle1", "angle2", "angle3",      # wheel angles [rad] (wheel side, multi-turn)
    "speed1", "speed2", "speed3",      # wheel speeds reported by the drives [rad/s]
    "tau1", "tau2", "tau3",            # wheel torques commanded in this cycle [N·m]
    "fresh",                           # wheels with new feedback since the previous cycle
    "est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega",
)
FIGURES = ("wheels.png", "estimate.png", "xy.png")
#: every file a replay writes into its folder
OUTPUTS = ("replay.csv", "replay.json", *FIGURES, "replay.mcap")


class ReplayError(ValueError):
    """The log holds nothing to replay with this config (message says what to check)."""


@dataclass
class ReplayResult:
    table: np.ndarray                       # rows of COLUMNS, one per control cycle
    summary: dict[str, Any] = field(default_factory=dict)


def replay_frames(cfg: Config, frames: Iterable[can.Message], source: str = "<frames>",
                  estimate: bool = True) -> ReplayResult:
    """Decode ``frames`` (file order) with ``cfg``'s motors and estimator, one row per control cycle.

    ``estimate=False``: the wheel states and cycles only (the est_* columns stay at the initial state), e.g. to
    find where the loop started in the log (``summary["t0_log_s"]``).
    """
    from firmware_py.drives import wheel_configs  # the motors: section → WheelConfig
    from firmware_py.runtime import make_estimator  # the estimator the loop uses, from the same config

    protocol = get_protocol(cfg.motors.protocol)
    if hasattr(protocol, "speed_aided_unwrap"):  # as the loop's group: bus timestamps are the drive's clock
        protocol.speed_aided_unwrap = cfg.loop.clock == "realtime"  # only in realtime
    est = make_estimator(cfg)
    est.reset(cfg.initial.x1, cfg.initial.x2)
    realtime = cfg.loop.clock == "realtime"
    now = [math.nan]
    with open_bus("virtual", f"omr-replay-{uuid.uuid4().hex[:8]}-v") as bus:  # decoding only: nothing is sent
        group = MotorGroup(bus, protocol, wheel_configs(cfg), clock=lambda: now[0], kernel_filters=False)
        fb = group.feedback
        n = group.n_wheels
        tau_in_force = np.zeros(n)  # the torques applied since the previous cycle (the estimator's input)
        tau_cycle = np.zeros(n)  # the commands of the current cycle, as decoded so far
        tau_frame = np.zeros(n)  # every wheel's last decoded command (handle_command writes it in place)
        angle_now = np.zeros(n)
        speed_now = np.zeros(n)
        fuse = np.zeros(n, dtype=bool)  # realtime: the fresh readings young enough to fuse
        max_age = max_reading_age(cfg.sim.Ts)
        carry = carry_speeds(est)  # estimator.use_speed false: the filter's speeds carry the angles, as in the loop
        rows: list[list[float]] = []
        counts = {"frames": 0, "feedback": 0, "status": 0, "commands": 0}
        rejects = [0] * len(REJECT_REASONS)
        t0 = math.nan
        commanded = 0  # wheels commanded in the current cycle (bit mask)
        cycle_ts = -math.inf  # the log time of the current cycle
        fb.fresh.fill(False)
        for msg in frames:
            counts["frames"] += 1
            ts = float(msg.timestamp)
            now[0] = ts
            mask = group.handle_command(msg, tau_frame)
            if mask > 0:
                counts["commands"] += 1
                # a wheel commanded again, later: the next cycle (frames of one instant belong together: a
                # lockstep log stamps the start-up's frames and the first cycle's, or the last cycle's and the stop's,
                # with the same simulated time)
                new_cycle = bool(mask & commanded) and ts > cycle_ts
                commanded = mask if new_cycle else commanded | mask
                # a new control cycle, once every wheel has reported (before that: the start-up's frames, which
                # the loop does not estimate on either)
                if (new_cycle or not rows) and fb.motion_count.min() > 0:
                    if rows:
                        rows[-1][7 : 7 + n] = tau_cycle  # the previous cycle's commands, now complete
                        tau_in_force[:] = tau_cycle
                    else:
                        t0 = ts
                    cycle_ts = ts
                    t = ts - t0
                    fresh = fb.fresh.copy()
                    if not estimate:
                        pass
                    elif realtime:  # the loop's rule (firmware_py/fusion.py): carried by its age, stale not fused
                        carry_forward(fb.angle, fb.speed, fb.stamp, fresh, ts, max_age, angle_now, speed_now,
                                      fuse, carry)
                        est.update(t, angle_now, speed_now, tau_in_force, fuse)
                    else:
                        est.update(t, fb.angle, fb.speed, tau_in_force, fresh)
                    rows.append([t, *fb.angle, *fb.speed, *tau_frame, float(fresh.sum()), *est.x1, *est.x2])
                    fb.fresh.fill(False)
                tau_cycle[:] = tau_frame
                continue
            i = group.handle(msg)
            if i >= 0:
                counts["feedback" if fb.fresh[i] else "status"] += 1
            else:
                rejects[-i] += 1  # neither a torque command nor feedback of this config's drives
        if rows:
            rows[-1][7 : 7 + n] = tau_cycle
    if not counts["frames"]:
        raise ReplayError(f"{source}: the log holds no frames")
    if not rows:
        what = ("no torque command frames" if not counts["commands"] else
                "no feedback from every configured wheel before the commands")
        raise ReplayError(
            f"{source}: nothing to replay for motors.protocol = {cfg.motors.protocol}, node ids "
            f"{list(cfg.motors.drives().node_ids)}: {what} ({counts['frames']} frames, {counts['feedback']} "
            f"decoded as feedback, {sum(rejects)} not this config's): check --config (protocol, node ids)")
    table = np.array(rows, dtype=float)
    summary = _summary(cfg, table, counts, rejects, source)
    summary["t0_log_s"] = t0  # the log's timestamp of the first cycle (t = 0)
    return ReplayResult(table, summary)


def _summary(cfg: Config, table: np.ndarray, counts: dict[str, int], rejects: list[int],
             source: str) -> dict[str, Any]:
    t = table[:, 0]
    dt = np.diff(t)
    c = cfg.constraints
    ex1, ex2 = table[:, 11:14], table[:, 14:17]
    return {
        "log": source,
        "protocol": cfg.motors.protocol,
        "node_ids": list(cfg.motors.drives().node_ids),
        "cycles": len(table),
        "duration_s": float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        "rate_hz": float(1.0 / np.median(dt)) if len(dt) else None,
        "frames": counts,
        "rejected": {REJECT_REASONS[k]: n for k, n in enumerate(rejects) if n},
        "max_abs_torque": [float(v) for v in np.abs(table[:, 7:10]).max(axis=0)],
        "max_estimate_ratio": {
            "x1": [float(v) for v in (np.abs(ex1).max(axis=0) / np.asarray(c.kc1))],
            "x2": [float(v) for v in (np.abs(ex2).max(axis=0) / np.asarray(c.kc2))],
        },
        "final_estimate": {"x1": [float(v) for v in ex1[-1]], "x2": [float(v) for v in ex2[-1]]},
    }


def replay(cfg: Config, log: Path, out: Path, figures: bool = True) -> ReplayResult:
    """Replay ``log`` and write ``out/replay.csv``, ``out/replay.json`` and (``figures``) the PNGs."""
    res = replay_frames(cfg, read_can_log(log), str(log))
    out.mkdir(parents=True, exist_ok=True)
    # an earlier replay's files never sit beside this one's; each file is written under its partial name and
    # renamed when complete (firmware_py.results): a kill or a full disk leaves it complete or absent
    clear_outputs(out, OUTPUTS)
    write_atomic(out / "replay.csv", lambda tmp: np.savetxt(tmp, res.table, delimiter=",", header=",".join(COLUMNS),
                                                            comments="", fmt="%.9g"))
    with atomic_open(out / "replay.json") as fh:
        fh.write(json.dumps(res.summary, indent=2) + "\n")
    if figures:
        draw(cfg, res.table, out)
    return res


def draw(cfg: Config, table: np.ndarray, out: Path) -> list[Path]:
    """Wheel speeds and torques; the estimated pose and velocity against the bounds; the estimated path."""
    from tools import figures as fg

    t = table[:, 0]
    paths = []
    fig, ax = fg._new_figure(3, 2, "replay: wheels (drive feedback, commanded torque)", (11, 7))
    for i in range(3):
        fg._line(ax[i, 0], t, table[:, 4 + i], color="C0")
        ax[i, 0].set_ylabel(f"wheel {i + 1} speed [rad/s]")
        fg._line(ax[i, 1], t, table[:, 7 + i], color="C1")
        for lim in (cfg.constraints.tau_max[i], -cfg.constraints.tau_min[i]):
            ax[i, 1].axhline(lim, **fg._BOUND_STYLE)
        ax[i, 1].set_ylabel(f"τ{i + 1} [N·m]")
    for a in ax[-1]:
        a.set_xlabel("t [s]")
    paths.append(fg._save(fig, out / FIGURES[0]))

    fig, ax = fg._new_figure(3, 2, "replay: estimated state (Kalman filters + odometry) and the bounds", (11, 7))
    c = cfg.constraints
    for i in range(3):
        fg._line(ax[i, 0], t, table[:, 11 + i], color="C0")
        fg._line(ax[i, 1], t, table[:, 14 + i], color="C0")
        for a, b in ((ax[i, 0], c.kc1[i]), (ax[i, 1], c.kc2[i])):
            a.axhline(b, **fg._BOUND_STYLE)
            a.axhline(-b, **fg._BOUND_STYLE)
        ax[i, 0].set_ylabel(f"{fg.AXIS_LABEL[i]} [{fg.POS_UNIT[i]}]")
        ax[i, 1].set_ylabel(f"{fg.VEL_LABEL[i]} [{fg.VEL_UNIT[i]}]")
    for a in ax[-1]:
        a.set_xlabel("t [s]")
    paths.append(fg._save(fig, out / FIGURES[1]))

    fig, ax = fg._new_figure(1, 1, "replay: estimated path", (6, 6))
    a = ax.flat[0]
    a.plot(table[:, 11], table[:, 12], color="C0", lw=1.0)
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    a.set_aspect("equal", adjustable="datalim")
    paths.append(fg._save(fig, out / FIGURES[2]))
    return paths
