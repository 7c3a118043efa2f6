"""The plant simulator: the robot's stand-in on the CAN bus.

True dynamics (:class:`hil.plant.RigidBodyPlant`, the ``plant:`` config section the controller never sees)
behind a motor-driver emulator that answers on the bus exactly as the real drivers would. Two clocks:

* ``lockstep_cycle(t)`` — handle the cycle's torque frames, integrate one control period, emit one
  feedback frame per wheel: deterministic, as fast as the machine allows;
* ``run_realtime(...)`` — wall-clock: integrate to the current time, handle frames, send cyclic frames.
"""

from __future__ import annotations

import os
import threading
import time

import can
import numpy as np

from drivers.motor_group import MotorGroup
from firmware_py.config import Config
from firmware_py.drives import wheel_configs
from firmware_py.timing import DeadlineClock
from hil.emulator import FrameHook, MotorDriverEmulator, emulator_class
from hil.plant import RigidBodyPlant

#: in-process lockstep ``omr hil``: the drives power up this long before the loop's first cycle (t = 0) and the
#: bring-up runs on their clock (:class:`LockstepBringUp`)
LOCKSTEP_POWER_ON_S = -1.0


def lockstep_feedbacks_before_loop(Ts: float, t0: float = LOCKSTEP_POWER_ON_S) -> int:
    """Motion feedbacks a lockstep drive sends from power-on at ``t0`` before the one the loop reads first at t = 0.

    One per bring-up period (:meth:`LockstepBringUp.wait`, k = k0 + 1 … 0); the batched evaluator skips as many
    noise samples (``hil/noise.py``) to draw the ones the loop's readings carry.
    """
    return round(-t0 / Ts)


class PlantSimulator:
    """True robot + motor-driver emulator on ``bus``.

    Parameters
    ----------
    cfg : Config
        Uses ``plant``, ``initial``, ``motors``, ``hil``, ``sim.Ts``.
    bus : can.BusABC
        The plant's end of the bus.
    protocol : str
        Emulated drivers (``odrive`` or ``dji``).
    frame_hook : FrameHook, optional
        Fault injection on every outgoing frame.
    lockstep : bool
        One feedback per cycle from :meth:`lockstep_cycle` / :meth:`lockstep_serve`, no cyclic encoder frames.
    periodic_heartbeat : bool
        Realtime on socketcan: the drives' heartbeats as periodic tasks of the kernel's broadcast manager.
    """

    def __init__(self, cfg: Config, bus: can.BusABC, protocol: str, frame_hook: FrameHook | None = None,
                 lockstep: bool = False, periodic_heartbeat: bool = False) -> None:
        self.cfg = cfg
        self.Ts = cfg.sim.Ts
        self.body = RigidBodyPlant(cfg.plant, wheels=True)
        self.body.reset(cfg.initial.x1, cfg.initial.x2)
        self.tau = [0.0, 0.0, 0.0]
        cls = emulator_class(protocol)
        options = cls.config_options(cfg, lockstep)  # lockstep: one feedback per cycle, none cyclic
        if periodic_heartbeat and cls.periodic_status:
            options["periodic_heartbeat"] = True  # the bus's periodic tasks (kernel BCM on socketcan)
        self.emulator: MotorDriverEmulator = cls(bus, self, wheel_configs(cfg), frame_hook=frame_hook, **options)
        self.t = 0.0
        self.steps = 0
        self.lockstep = lockstep
        #: the experiment starts with the first torque command on the bus (the controller's start-up):
        #: until then a realtime plant stands at its initial state instead of coasting away
        self.started = False
        self._t_start_hint: float | None = None  # realtime: when the first torque command was sent
        #: applied-torque log for the true-state trace: rows t, x1, x2, tau (filled by the caller's choice)
        self.history: list[tuple[float, ...]] = [(0.0, *self.body.s[:6], 0.0, 0.0, 0.0)]
        self.record = False

    # Plant protocol (hil.emulator.Plant) -------------------------------------------------------------
    def wheel_angles(self) -> tuple[float, float, float]:
        return self.body.wheel_angles()

    def wheel_speeds(self) -> tuple[float, float, float]:
        return self.body.wheel_speeds()

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        self.tau[0], self.tau[1], self.tau[2] = t0, t1, t2
        if self.lockstep:
            self.started = True  # lockstep: the first non-zero torque starts the experiment's clock

    # Integration --------------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Integrate the true dynamics over dt with the drivers' present torques held."""
        self.body.step(self.tau, dt, self.cfg.plant.substeps)
        self.t += dt
        self.steps += 1
        if self.record:
            s = self.body.s
            self.history.append((self.t, s[0], s[1], s[2], s[3], s[4], s[5], *self.tau))

    def lockstep_cycle(self) -> None:
        """One control period: handle queued commands at t, integrate to t + Ts, send feedback at t + Ts."""
        em = self.emulator
        em.pump(self.t)
        self.advance(self.Ts)
        em.tick(self.t)
        em.feedback_now(self.t)

    def lockstep_serve(self, expected_frames: int, stop: threading.Event, timeout: float = 5.0) -> None:
        """Cross-process lockstep: wait for each cycle's torque commands, then run one control period.

        A cycle completes when ``expected_frames`` torque frames arrived (or after ``timeout`` s of silence,
        when the drivers' time moves on anyway). The drivers' clock (heartbeats, watchdog) advances every
        cycle; the robot's dynamics only from the first non-zero torque on, so the zero-torque cycles of the
        controller's start-up leave it standing at its initial state.

        The drives announce their power-on with one motion feedback per wheel (and their heartbeats due at 0)
        before the first cycle, unasked: the controller's side sends nothing before it has read them (a command
        queued earlier would be answered after them, one answer more than it could count; hil/runner.py).
        """
        em = self.emulator
        bus = em.bus
        drv_t = 0.0
        em.tick(drv_t)
        em.feedback_now(drv_t)
        while not stop.is_set():
            got = 0
            t_end = time.monotonic() + timeout
            while got < expected_frames and not stop.is_set():
                msg = bus.recv(min(0.05, max(0.0, t_end - time.monotonic())))
                if msg is None:
                    if time.monotonic() >= t_end:
                        break
                    continue
                if em.handle(msg, drv_t) and em.is_torque_command(msg):
                    got += 1
            if stop.is_set():
                break
            if self.started:
                self.advance(self.Ts)
            drv_t += self.Ts
            em.tick(drv_t)
            em.feedback_now(drv_t)

    def run_realtime(self, stop: threading.Event, duration: float | None = None, rate_hz: float | None = None,
                     fifo_priority: int | None = None, cpus: list[int] | None = None) -> None:
        """Wall-clock plant: every period handle frames, integrate to now, send what is due.

        The drivers' clock (cyclic frames, watchdog) is wall time since this call; the plant's own time
        starts with the first applied torque (:attr:`started`), so that the robot stands still while the
        controller starts up, and ``self.t`` is then the experiment's time. ``fifo_priority``: run this thread
        under SCHED_FIFO at that priority (emulated drives do not stall when the machine is busy); ``cpus``: on
        these CPUs only. Where either is not permitted the thread stays as it is.
        """
        if fifo_priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))  # this thread only
            except (OSError, AttributeError):
                pass
        if cpus:
            try:
                os.sched_setaffinity(0, cpus)  # this thread only
            except (OSError, AttributeError, ValueError):
                pass
        rate = rate_hz or max(1.0 / self.Ts, self.cfg.hil.encoder_rate_hz)
        clock = DeadlineClock(1.0 / rate, spin_s=0.0)  # no busy-wait: it would hold the GIL from the loop
        em = self.emulator
        perf = time.perf_counter
        w0 = perf()
        # the drivers' clock is the time since this call; each frame is stamped with the moment its values were
        # sampled (this wake-up) on the bus timestamps' clock (time.time()), as a drive samples and sends at once
        # — not with whenever this thread got to send it (a bus that preserves timestamps carries the stamp)
        em.stamp_offset = time.time() - (perf() - w0)
        t_start: float | None = None
        em.feedback_now(0.0)
        while not stop.is_set():
            clock.wait()
            wall = perf() - w0
            if duration is not None and wall > duration:
                break
            if t_start is not None:
                # integrate to this very moment (whole periods, then the remainder) with the torques in force
                # since the last tick — commands that arrived meanwhile act from now on, even after a stall of
                # the whole process — so that the frames sent now carry the state at their timestamp
                while self.t + self.Ts <= wall - t_start:
                    self.advance(self.Ts)
                rest = wall - t_start - self.t
                if rest > 1e-7:
                    self.advance(rest)
            self._handle_queued(wall)
            if self.started and t_start is None:
                t_start = wall if self._t_start_hint is None else self._t_start_hint
            em.tick(wall)

    def _handle_queued(self, now: float) -> None:
        """Handle every frame already on the bus; the first torque a drive applies (non-zero) starts the
        experiment: the bring-up's zero-torque commands leave the robot standing at its initial state.

        It starts when that frame was sent (its bus timestamp on the drivers' clock, where known), not when this
        thread got to it: the loop's start-up may have held the GIL meanwhile.
        """
        em = self.emulator
        recv = em.bus.recv
        tq = em.wheel_torques
        for _ in range(10_000):
            msg = recv(0.0)
            if msg is None:
                break
            if (em.handle(msg, now) and not self.started and em.is_torque_command(msg)
                    and (tq[0] != 0.0 or tq[1] != 0.0 or tq[2] != 0.0)):
                self.started = True
                sent = msg.timestamp - em.stamp_offset
                self._t_start_hint = sent if em.stamp_offset and now - 1.0 < sent <= now else now

    def true_state(self) -> np.ndarray:
        return np.array(self.body.s[:6])

    def status_text(self) -> str:
        """One line for ``omr plant``'s status (read from another thread)."""
        em = self.emulator
        s = self.body.s
        robot = (f"robot t {self.t:6.2f} s at ({s[0]:+.3f} m, {s[1]:+.3f} m, {s[2]:+.3f} rad)" if self.started
                 else "robot waiting for the first torque")
        drives = em.status_text()
        return f"{robot} | frames rx {em.rx} tx {em.tx}" + (f" | {drives}" if drives else "")

    def bring_up_wait(self, group: MotorGroup, t0: float = LOCKSTEP_POWER_ON_S) -> LockstepBringUp:
        """The bring-up's periods for a lockstep plant in this process (see :class:`LockstepBringUp`)."""
        return LockstepBringUp(self, group, t0)


class LockstepBringUp:
    """A lockstep plant in the controller's process, during the bring-up (a :class:`drivers.bringup.Wait`).

    The drives power up at simulated time ``t0`` < 0 and the bring-up runs on their clock, one control period
    per :meth:`wait` (the emulator handles the commands, sends its cyclic frames and runs its watchdog; the
    robot does not move: the plant integrates only in the loop's cycles). :meth:`finish` feeds zero torque up
    to t = 0, where the loop starts, so that the drives' clock runs on without a jump. Frames before t = 0
    are stamped 0 (CAN log formats count from the log's start; the log's times are the loop's). ``t0`` = −1 s
    leaves ample time for the emulated bring-up (≈ 4 heartbeat periods, 0.4 s at 10 Hz).
    """

    simulated = True

    def __init__(self, plant: PlantSimulator, group: MotorGroup, t0: float) -> None:
        assert plant.lockstep, "LockstepBringUp needs a lockstep PlantSimulator"
        self.plant, self.group = plant, group
        self.Ts = plant.Ts
        self.k0 = -lockstep_feedbacks_before_loop(self.Ts, t0)  # t = k·Ts on the same grid as the loop's
        self.k = self.k0
        plant.emulator.stamp_floor = 0.0  # before the experiment's clock starts, frames are stamped 0
        group.tx_timestamp = 0.0
        plant.emulator.tick(self.t)  # power-on

    @property
    def t(self) -> float:
        return self.k * self.Ts

    def wait(self) -> None:
        self.k += 1
        t = self.t
        em = self.plant.emulator
        em.pump(t)  # the commands sent at t − Ts, then the frames due by t
        if not em.cyclic_motion:
            em.feedback_now(t)  # lockstep: one motion feedback per period
        self.group.collect(time.monotonic())  # what the drives sent (all of it is queued already)
        self.group.tx_timestamp = max(t, 0.0)

    def finish(self) -> None:
        """Feed zero torque up to t = 0 (the loop's first cycle) and leave the first feedback at t = 0."""
        zeros = (0.0,) * self.group.n_wheels
        while self.k < 0:
            self.group.send_torques(zeros)
            self.wait()
        self.plant.emulator.feedback_now(0.0)
