"""The fixed-rate control loop: feedback → estimator → controller → safety clamp → torque frames.

One cycle (SYSTEM.md data flow), period ``sim.Ts``:

1. wait for the cycle — ``realtime``: the absolute deadline start + k·Ts; ``lockstep``: the plant's
   feedback of this cycle (in-process, the plant has already run; across processes, wait for it);
2. collect the wheels' feedback (MotorGroup), note which wheels are fresh;
3. estimate q, q̇ (Kalman filter per wheel + odometry);
4. controller step → τ, given the period that passed since the previous step (a skipped period is a longer
   step for its integrators); the safety supervisor checks the cycle — with the loop's own gap, which it does
   not blame on the drives — and clamps τ into the torque limits (the one place the limit is enforced; eq. 7–8's
   sat inside eq. 26 is the law's model of the actuator);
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
from firmware_py.fusion import carry_forward, carry_speeds, compiled_carry_forward, max_reading_age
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

        A cycle allocates nothing (``tests/test_alloc.py`` counts it): the values handed between the pieces
        are Python floats in preallocated lists (numpy element reads would make numpy scalars), the counters
        are floats, the telemetry row is copied through memoryviews. What the bus allocates is the bus's.
        """
        Ts = self.Ts
        n = round(duration / Ts)
        nf = float(n)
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
        o_ph = _C["us_collect"]
        wall = time.time  # the clock of bus timestamps (python-can: kernel or send time, time.time() base)
        # the values passed between the pieces, as floats in lists (see the docstring)
        x1, x2 = getattr(est, "x1_l", est.x1), getattr(est, "x2_l", est.x2)
        angle, speed, angle_now = [0.0] * 3, [0.0] * 3, [0.0] * 3
        tau, tau_cmd, tau_prev = [0.0] * 3, [0.0] * 3, [0.0] * 3
        last_fb_t, fb_age, axis_error = [0.0] * 3, [0.0] * 3, [0] * 3
        fresh_est = [False] * 3  # realtime: the fresh readings young enough to fuse (at most max_age old)
        # realtime: the speed that carries a reading's angle to the loop's time — the drive's own, or with
        # estimator.use_speed false (its speed is not trusted) the filter's latest estimate (fusion.carry_speeds)
        carry = carry_speeds(est)
        max_age = max_reading_age(Ts)
        fb_angle, fb_speed, fb_stamp, fb_error, fresh = fb.angle, fb.speed, fb.stamp, fb.axis_error, fb.fresh
        carry_c = compiled_carry_forward(fb_angle, fb_speed, fb_stamp, fresh)  # None: the Python below
        # telemetry views, made once (slicing per cycle would make a view object each time)
        sig_view = row[_C["sig0"] : _C["sig0"] + N_SIGNALS]
        true_view = row[_C["x"] : _C["x"] + 6]
        signals = ctrl.signals
        # the signals copied buffer to buffer (a memoryview slice assignment: a tenth of np.copyto's cost)
        sig_fast = isinstance(signals, np.ndarray) and signals.dtype == np.float64 and signals.flags.c_contiguous
        sig_dst, sig_src = (memoryview(sig_view), memoryview(signals)) if sig_fast else (None, None)
        if self.true_state is None:
            true_view.fill(math.nan)  # no true state known: NaN in every row (nothing else writes these columns)
        # the controller's integrators advance by the elapsed period, at most the longest gap the supervisor
        # lets the loop continue after (safety.max_loop_gap_s) plus the period itself
        dt_max = self.safety.cfg.max_loop_gap_s + Ts
        t_run0 = perf()
        if deadline is not None:
            group.send_torques(tau_cmd)  # zero torque: the drives' CAN watchdog is fed before the start-up work
        gc_was = gc.isenabled()
        freeze = self.cfg.loop.gc_freeze if freeze_gc is None else freeze_gc
        if freeze:
            gc.collect()
            gc.freeze()
            gc.disable()
        t_gc = perf() - t_run0
        est.reset(self.cfg.initial.x1, self.cfg.initial.x2)
        # the start-up saw every wheel's feedback: ages count from the start of the run
        t_est0 = wall()
        kf = 0.0  # cycle index k as a float (an int above 256 would be a new object per cycle)
        k_prev = -1.0
        stopped_early = False
        try:
            if deadline is not None:
                # the garbage-collector work above can take tens of ms: read the frames queued meanwhile (the
                # latest values win: cycle 0 must not start on a backlog of stale ones), feed the drives' CAN
                # watchdog now, the first cycle is one period away
                for _ in range(100_000):
                    if group.poll(0.0) is None:
                        break
                group.send_torques(tau_cmd)
                deadline.start()
            t_first = perf()
            while True:
                if deadline is not None:
                    late = deadline.wait()  # absolute deadline start + k·Ts (records the last cycle's timing)
                    kf = deadline.kf
                    t_wake = perf()
                    group.collect(mono())  # drain what has arrived; never wait in realtime
                else:
                    late = 0.0
                    t_wake = perf()
                    group.collect(mono() + wait_s)
                t_collected = perf()
                t = kf * Ts
                periods = kf - k_prev  # 1 on time; 1 + the periods skipped after a miss
                k_prev = kf
                gap = (periods - 1.0) * Ts  # how long the loop itself was away beyond one period
                dt = periods * Ts if periods * Ts < dt_max else dt_max
                if kf >= nf and safety.running:
                    safety.finish(t)  # end of the horizon: orderly stop
                n_fresh = 0
                i = 0
                while i < 3:  # (while loops: a for-range makes two objects per loop)
                    if fresh[i]:
                        last_fb_t[i] = t
                        n_fresh += 1
                    fb_age[i] = t - last_fb_t[i]
                    axis_error[i] = fb_error.item(i)
                    i += 1
                if not safety.running:
                    # safe stop: zero torque to every axis for stop_cycles cycles, then the loop ends
                    if not safety.stopping_cycle():
                        break
                    tau_cmd[0] = tau_cmd[1] = tau_cmd[2] = 0.0
                    if lockstep:
                        group.tx_timestamp = t
                    group.send_torques(tau_cmd)
                    if self.after_send is not None:
                        self.after_send()
                    if deadline is None:
                        kf += 1.0
                    continue
                if lockstep:
                    group.tx_timestamp = t
                    i = 0
                    while i < 3:
                        angle[i] = fb_angle.item(i)
                        speed[i] = fb_speed.item(i)
                        i += 1
                    est.update(t, angle, speed, tau_prev, fresh)
                else:
                    # Realtime: each angle carried forward by its own age to the wall time of this cycle, a
                    # reading older than max_age not fused (firmware_py/fusion.py: the rule omr replay applies)
                    t_now = wall()
                    if carry_c is not None:
                        carry_c(t_now, max_age, angle_now, speed, fresh_est, carry)
                    else:
                        carry_forward(fb_angle, fb_speed, fb_stamp, fresh, t_now, max_age, angle_now, speed,
                                      fresh_est, carry)
                    est.update(t_now - t_est0, angle_now, speed, tau_prev, fresh_est)
                t_estimated = perf()
                tau_arr = ctrl.step(t, x1, x2, dt)
                tau[0], tau[1], tau[2] = tau_arr.item(0), tau_arr.item(1), tau_arr.item(2)
                t_controlled = perf()
                if safety.check(t, fb_age, axis_error, ctrl.breach, ctrl.breach_reason, x1, x2, gap):
                    safety.clamp(tau, tau_cmd)  # second line of defence, whatever the controller said
                else:
                    stopped_early = True
                    tau_cmd[0] = tau_cmd[1] = tau_cmd[2] = 0.0
                group.send_torques(tau_cmd)
                tau_prev[0], tau_prev[1], tau_prev[2] = tau_cmd[0], tau_cmd[1], tau_cmd[2]
                t_done = perf()
                if self.true_state is not None:
                    np.copyto(true_view, self.true_state())  # the plant at t, before it advances
                if self.after_send is not None:
                    self.after_send()
                row[0] = t
                row[1], row[2], row[3] = x1[0], x1[1], x1[2]
                row[4], row[5], row[6] = x2[0], x2[1], x2[2]
                row[7], row[8], row[9] = tau_cmd[0], tau_cmd[1], tau_cmd[2]
                row[10] = n_fresh
                if sig_dst is not None:
                    sig_dst[:] = sig_src
                else:
                    np.copyto(sig_view, signals)
                row[o_ph] = 1e6 * (t_collected - t_wake)
                row[o_ph + 1] = 1e6 * (t_estimated - t_collected)
                row[o_ph + 2] = 1e6 * (t_controlled - t_estimated)
                row[o_ph + 3] = 1e6 * (t_done - t_controlled)  # safety check + clamp + send
                push(row)
                if deadline is None:
                    stats.record(t_done - t_wake, late)
                    kf += 1.0
        finally:
            if freeze:
                gc.unfreeze()
                if gc_was:
                    gc.enable()
        timing = stats.summary(None)  # lockstep has no deadlines; realtime misses come from DeadlineClock
        timing["skipped_periods"] = deadline.skipped if deadline is not None else 0
        # the loop's stalls: intervals between consecutive wake-ups longer than Ts by more than 1, 5, 20, 50 ms
        m = min(stats.cycles, len(stats.t_wake))
        gaps = np.diff(stats.t_wake[:m]) - Ts if m > 1 else np.zeros(0)
        timing["gaps_over_ms"] = {str(g): int((gaps > g * 1e-3).sum()) for g in (1, 5, 20, 50)}
        timing["max_gap_ms"] = float(gaps.max() * 1e3) if len(gaps) else 0.0
        # the start-up of the run itself: garbage collection and freeze, then up to the first cycle
        timing["startup_ms"] = {"gc": 1e3 * t_gc, "total": 1e3 * (t_first - t_run0)}
        # the first cycles (cold caches, first calls) against the rest
        first = stats.step_s[: min(m, 100)] * 1e6
        timing["first_100_step_us"] = {"p50": float(np.percentile(first, 50)), "max": float(first.max())} \
            if len(first) else {}
        # how often the wheel filters shared one covariance and how often they reused a steady-state one
        # (firmware_py.estimator.WheelStateEstimator), counted since the estimator was built
        w = getattr(est, "wheels", None)
        if hasattr(w, "steady_updates"):
            timing["estimator_updates"] = {"all": int(w.updates), "shared": int(w.shared_updates),
                                           "steady": int(w.steady_updates), "dt_rebuilds": int(w.rebuilds)}
        for j in range(3):
            self.tau_cmd[j], self.tau_prev[j], self.last_fb_t[j], self.fb_age[j] = (
                tau_cmd[j], tau_prev[j], last_fb_t[j], fb_age[j])
        return LoopResult(self.telemetry.snapshot(), TELEMETRY_COLUMNS, int(kf), timing, stopped_early)
