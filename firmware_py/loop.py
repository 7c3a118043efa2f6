"""The fixed-rate control loop: feedback → estimator → controller → safety supervisor → torque frames.

One cycle (SYSTEM.md data flow), period ``sim.Ts``:

1. wait for the cycle — ``realtime``: the absolute deadline start + k·Ts; ``lockstep``: the plant's
   feedback of this cycle (in-process, the plant has already run; across processes, wait for it);
2. collect the wheels' feedback (MotorGroup), note which wheels are fresh;
3. estimate q, q̇ (Kalman filter per wheel + odometry);
4. controller step → τ; the safety supervisor checks the cycle and clamps τ into the torque limits (the one
   place the limit is enforced; eq. 7–8's sat inside eq. 26 is the law's model of the actuator);
5. send τ; push one telemetry row (preallocated ring).

Everything is allocated in the constructor. After the loop: metrics, the trace and the CAN log are
written by the caller from :attr:`ControlLoop.telemetry`.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.motor_group import MotorGroup
from firmware_py.config import Config
from firmware_py.controllers import Controller
from firmware_py.controllers.base import N_SIGNALS
from firmware_py.estimator import StateEstimator
from firmware_py.safety import SafetySupervisor
from firmware_py.telemetry import TelemetryRing
from firmware_py.timing import CLOCKS, DeadlineClock, LoopStats

#: telemetry columns: loop time, estimated state, torques sent, controller signals, true state (if known)
SIGNAL_COLUMNS = tuple(f"sig{i}" for i in range(N_SIGNALS))
#: per-cycle time [µs] of each phase of the step (the loop budget, measured in the loop)
PHASE_COLUMNS = ("us_collect", "us_estimate", "us_control", "us_send")
TELEMETRY_COLUMNS = (
    "t", "ex", "ey", "etheta", "evx", "evy", "eomega", "tau1", "tau2", "tau3", "fresh",
    *SIGNAL_COLUMNS, "x", "y", "theta", "vx", "vy", "omega", *PHASE_COLUMNS,
)
_C = {c: i for i, c in enumerate(TELEMETRY_COLUMNS)}


@dataclass
class LoopResult:
    """What a run of the loop produced (arrays in time order)."""

    telemetry: np.ndarray
    columns: tuple[str, ...]
    cycles: int
    timing: dict[str, Any]
    stopped: bool


class ControlLoop:
    """The robot's control loop around a configured controller and motor group.

    Parameters
    ----------
    cfg : Config
        ``sim.Ts`` (period), ``loop`` (clock, real-time options), ``initial`` (estimator start).
    controller : Controller
        Configured and reset.
    group : MotorGroup
        Started drives.
    estimator : StateEstimator
        Wheel Kalman filters + odometry.
    supervisor : SafetySupervisor
        Checks every cycle and clamps the torque.
    clock : str
        ``lockstep`` or ``realtime``.
    after_send : callable, optional
        Lockstep in-process: called after the torques are sent (the plant runs its cycle there).
    true_state : callable, optional
        Returns the plant's true [x, y, θ, vx, vy, ω] (HIL in-process, for the trace and metrics).
    """

    def __init__(
        self,
        cfg: Config,
        controller: Controller,
        group: MotorGroup,
        estimator: StateEstimator,
        supervisor: SafetySupervisor,
        clock: str,
        after_send: Callable[[], None] | None = None,
        true_state: Callable[[], Any] | None = None,
    ) -> None:
        assert clock in CLOCKS
        self.cfg = cfg
        self.Ts = cfg.sim.Ts
        self.ctrl = controller
        self.group = group
        self.est = estimator
        self.safety = supervisor
        self.clock_mode = clock
        self.after_send = after_send
        self.true_state = true_state
        self.tau_cmd = np.zeros(3)
        self.tau_prev = np.zeros(3)
        self.last_fb_t = np.zeros(3)
        self.fb_age = np.zeros(3)
        self.angle_now = np.zeros(3)  # realtime: wheel angles carried forward to the cycle's time
        self.telemetry = TelemetryRing(TELEMETRY_COLUMNS, cfg.loop.telemetry_rows)
        self._row = np.zeros(len(TELEMETRY_COLUMNS))
        #: the running loop's statistics (deadline misses…), for a status monitor; set by :meth:`run`
        self.stats: LoopStats | None = None

    def prepare(self, duration: float) -> None:
        """Allocate what a run of ``duration`` s needs (the per-cycle timing arrays), unless already there.

        :class:`~firmware_py.runtime.Runtime` calls it before the bring-up: nothing is allocated between the
        drives' arming and the first cycle (a large allocation under mlockall faults every page in).
        """
        need = round(duration / self.Ts) + self.safety.cfg.stop_cycles + 16
        if self.stats is None or self.stats.step_s.shape[0] < need:
            self.stats = LoopStats(need)
        else:
            self.stats.reset()

    def run(self, duration: float, freeze_gc: bool | None = None) -> LoopResult:
        """Run for ``duration`` seconds of loop time, or until the supervisor stops the loop.

        The run ends with a safe stop in every case (``completed`` at the end of the horizon): zero torque
        for ``safety.stop_cycles`` cycles, sent before this returns.

        ``freeze_gc`` (default ``loop.gc_freeze``): collect, freeze and disable the garbage collector for the
        run, and restore it after. :class:`~firmware_py.runtime.Runtime` does that itself before the bring-up
        and passes False.
        """
        Ts = self.Ts
        n = round(duration / Ts)
        self.prepare(duration)
        stats = self.stats
        assert stats is not None
        lockstep = self.clock_mode == "lockstep"
        in_process = self.after_send is not None
        wait_s = 0.0 if in_process else self.cfg.loop.lockstep_timeout_s
        deadline = None if lockstep else DeadlineClock(Ts, spin_s=self.cfg.loop.spin_s, stats=stats)
        group, est, ctrl, safety = self.group, self.est, self.ctrl, self.safety
        fb = group.feedback
        row = self._row
        push = self.telemetry.push_row
        perf, mono = time.perf_counter, time.monotonic
        o_sig, o_true, o_ph = _C["sig0"], _C["x"], _C["us_collect"]
        tau_cmd, tau_prev, last_fb_t, fb_age = self.tau_cmd, self.tau_prev, self.last_fb_t, self.fb_age
        angle_now = self.angle_now
        wall = time.time  # the clock of bus timestamps (python-can: kernel or send time, time.time() base)
        gc_was = gc.isenabled()
        freeze = self.cfg.loop.gc_freeze if freeze_gc is None else freeze_gc
        if freeze:
            gc.collect()
            gc.freeze()
            gc.disable()
        est.reset(self.cfg.initial.x1, self.cfg.initial.x2)
        # the start-up saw every wheel's feedback: ages count from the start of the run
        last_fb_t.fill(0.0)
        t_est0 = wall()
        k = 0
        stopped_early = False
        try:
            if deadline is not None:
                # the garbage-collector work above can take tens of ms: feed the drives' CAN watchdog now,
                # the first cycle is one period away
                group.send_torques(tau_cmd)
                deadline.start()
            while True:
                if deadline is not None:
                    late = deadline.wait()  # absolute deadline start + k·Ts (records the last cycle's timing)
                    k = deadline.k
                    t_wake = perf()
                    group.collect(mono())  # drain what has arrived; never wait in realtime
                else:
                    late = 0.0
                    t_wake = perf()
                    group.collect(mono() + wait_s)
                t_collected = perf()
                t = k * Ts
                if k >= n and safety.running:
                    safety.finish(t)  # end of the horizon: orderly stop
                fresh = fb.fresh
                for i in range(3):
                    if fresh[i]:
                        last_fb_t[i] = t
                    fb_age[i] = t - last_fb_t[i]
                if not safety.running:
                    # safe stop: zero torque to every axis for stop_cycles cycles, then the loop ends
                    if not safety.stopping_cycle():
                        break
                    tau_cmd.fill(0.0)
                    if lockstep:
                        group.tx_timestamp = t
                    group.send_torques(tau_cmd)
                    if self.after_send is not None:
                        self.after_send()
                    if deadline is None:
                        k += 1
                    continue
                if lockstep:
                    group.tx_timestamp = t
                    est.update(t, fb.angle, fb.speed, tau_prev, fresh)
                else:
                    # Realtime: each frame was sampled when the driver sent it, not at this cycle's wake-up.
                    # Carry every fresh angle forward by its own age (φ + ω·age) and estimate at the wall
                    # time of this cycle: a 1 ms phase slip at 2 rad/s is 2e-3 rad, ~10σ of the encoder.
                    t_now = wall()
                    for i in range(3):
                        age = t_now - fb.stamp[i]
                        angle_now[i] = fb.angle[i] + fb.speed[i] * age if 0.0 <= age < 0.05 else fb.angle[i]
                    est.update(t_now - t_est0, angle_now, fb.speed, tau_prev, fresh)
                t_estimated = perf()
                tau = ctrl.step(t, est.x1, est.x2)
                t_controlled = perf()
                if safety.check(t, fb_age, fb.axis_error, ctrl.breach, ctrl.breach_reason, est.x1, est.x2):
                    safety.clamp(tau, tau_cmd)  # second line of defence, whatever the controller said
                else:
                    stopped_early = True
                    tau_cmd.fill(0.0)
                group.send_torques(tau_cmd)
                tau_prev[:] = tau_cmd
                t_done = perf()
                if self.true_state is not None:
                    row[o_true : o_true + 6] = self.true_state()  # the plant at t, before it advances
                else:
                    row[o_true : o_true + 6] = math.nan
                if self.after_send is not None:
                    self.after_send()
                row[0] = t
                row[1:4] = est.x1
                row[4:7] = est.x2
                row[7:10] = tau_cmd
                row[10] = fresh.sum()
                row[o_sig : o_sig + N_SIGNALS] = ctrl.signals
                row[o_ph] = 1e6 * (t_collected - t_wake)
                row[o_ph + 1] = 1e6 * (t_estimated - t_collected)
                row[o_ph + 2] = 1e6 * (t_controlled - t_estimated)
                row[o_ph + 3] = 1e6 * (t_done - t_controlled)  # safety check + clamp + send
                push(row)
                if deadline is None:
                    stats.record(t_done - t_wake, late)
                    k += 1
        finally:
            if freeze:
                gc.unfreeze()
                if gc_was:
                    gc.enable()
        timing = stats.summary(None)  # lockstep has no deadlines; realtime misses come from DeadlineClock
        return LoopResult(self.telemetry.snapshot(), TELEMETRY_COLUMNS, k, timing, stopped_early)
