"""The robot runtime: bus → MotorGroup → estimator → controller → supervisor → ControlLoop, from a config.

``omr run`` is this module and nothing else; the HIL (``hil/runner.py``) adds only the plant and its buses
around the same :class:`Runtime`. One run, in this order::

    build        controller, supervisor, estimator, motor group, loop: every allocation (nothing sent yet)
    session      real-time set-up of the process (robot), gc frozen, SIGINT/SIGTERM/SIGHUP → orderly stop
    bring-up     the protocol's steps (drivers.bringup), zero torque fed every period from the first step
    loop         ControlLoop.run: safe stop at the end (zero torque for safety.stop_cycles cycles)
    stop         the protocol's stop frames: zero torque, then IDLE (every exit path once a drive is armed)
    (caller)     results written while the signal handlers still hold; then the session ends

The stop sequence is owed from the first frame that may arm a drive to the last frame sent: whatever raises
in between — a bring-up step, the loop, a bug — the ``finally`` of :meth:`Runtime.run` sends it before the
exception goes on. The signal handlers are installed before the bring-up, so a signal always finds them.

Start-up failures are :class:`StartupError` (exit 1), with one line per wheel at fault naming the wheel, its
node id, what it reports and what to check.
"""

from __future__ import annotations

import contextlib
import gc
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can

from drivers.bringup import BringUp, BringUpResult, LockstepWait, RealtimeWait, StartupError, Wait
from drivers.bus import open_bus
from drivers.motor_group import MotorGroup
from firmware_py.buslog import BusLog
from firmware_py.config import Config, feasibility_problems
from firmware_py.controllers import Controller, make_controller
from firmware_py.drives import make_motor_group
from firmware_py.estimator import StateEstimator, WheelStateEstimator, quantisation_sigma, realtime_angle_sigma
from firmware_py.loop import ControlLoop, LoopResult
from firmware_py.metrics import write_metrics, write_trace
from firmware_py.outputs import robot_outputs
from firmware_py.resources import frame_log_capacity
from firmware_py.results import clear_outputs
from firmware_py.safety import SafetySupervisor, install_signal_handlers
from firmware_py.status import LoopStatus, StatusLine
from firmware_py.timing import realtime_setup, realtime_teardown

__all__ = ["STOP_SIGNALS", "RunResult", "Runtime", "StartupError", "make_estimator", "open_robot_bus", "run_robot"]

#: the signals that end a run in the orderly safe stop (SIGHUP: a dropped SSH session)
STOP_SIGNALS: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def make_estimator(cfg: Config) -> StateEstimator:
    """The wheel Kalman filters + odometry of the ``estimator:`` section (nominal robot parameters)."""
    p = cfg.robot.params()
    e = cfg.estimator
    # the motor group hands over multi-turn wheel angles (it unwraps DJI's 13-bit rotor angle)
    gear = cfg.motors.drives().gear_ratio[0]
    angle_sigma = e.angle_sigma or None
    if angle_sigma is None and cfg.loop.clock == "realtime":  # quantisation and timing (config reference)
        angle_sigma = realtime_angle_sigma(p, cfg.constraints.kc2, quantisation_sigma(e.encoder_cpr, gear),
                                           e.timing_sigma_s)
    wheels = WheelStateEstimator(
        p, encoder_cpr=e.encoder_cpr, gear_ratio=gear, wrapped_angle=False,
        speed_sigma=e.speed_sigma, accel_psd=e.accel_psd, angle_sigma=angle_sigma,
    )
    return StateEstimator(p, wheels, use_speed=e.use_speed)


@dataclass
class RunResult:
    """What one run produced (the caller writes metrics, trace and figures from it)."""

    loop: LoopResult
    bring_up: BringUpResult
    #: wall time of the loop [s]
    wall_s: float
    #: one line per real-time measure asked for (robot), as :func:`firmware_py.timing.realtime_setup` reports
    realtime_report: list[str] = field(default_factory=list)


class Runtime:
    """The control stack of one run on an open bus.

    Parameters
    ----------
    cfg : Config
        The validated configuration (``sim.Ts`` is the period; ``loop``, ``safety``, ``motors``…).
    bus : can.BusABC
        The robot's bus, open (not closed here).
    controller : str or Controller
        A name of :data:`firmware_py.controllers.CONTROLLERS`, or a configured controller (``omr spin``).
    after_send : callable, optional
        Lockstep in-process HIL: runs the plant's cycle after each cycle's torques are sent.
    true_state : callable, optional
        HIL in-process: the plant's true state, for the trace.
    realtime : bool
        Apply the ``loop:`` section's real-time measures (SCHED_FIFO, mlockall, CPU affinity) to this process
        during the session: the robot (``omr run``, ``omr spin``); a HIL shares its process with the plant.
    """

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        controller: str | Controller = "blf-dsc",
        *,
        after_send: Callable[[], None] | None = None,
        true_state: Callable[[], Any] | None = None,
        realtime: bool = False,
    ) -> None:
        self.cfg = cfg
        self.realtime = realtime
        self.controller = make_controller(controller, cfg) if isinstance(controller, str) else controller
        c = cfg.constraints
        self.safety = SafetySupervisor(cfg.safety, c.kc1, c.kc2, c.tau_min, c.tau_max,
                                       node_ids=cfg.motors.drives().node_ids)
        self.estimator = make_estimator(cfg)
        # in lockstep across processes the bus timestamps are wall time, not the drives': no timing heuristics
        self.group: MotorGroup = make_motor_group(cfg, bus, realtime_stamps=cfg.loop.clock == "realtime")
        self.loop = ControlLoop(cfg, self.controller, self.group, self.estimator, self.safety, cfg.loop.clock,
                                after_send=after_send, true_state=true_state)
        self.realtime_report: list[str] = []
        self._bring_up: BringUp | None = None
        self._armed = False
        self._stopped = False
        self._in_session = False

    # ---- the session: real-time set-up, gc, signals ----------------------------------------------

    @contextlib.contextmanager
    def session(self) -> Iterator[Runtime]:
        """Real-time set-up, gc frozen, SIGINT/SIGTERM/SIGHUP → orderly stop; undone on exit.

        Call :meth:`run` and write the results inside it: a signal that arrives while they are written only
        sets the (spent) stop flag. Whatever happens inside, an armed drive gets the stop sequence.
        """
        lc = self.cfg.loop
        gc_was = gc.isenabled()
        restore: Callable[[], None] | None = None
        try:
            if self.realtime:
                self.realtime_report = realtime_setup(sched_fifo=lc.sched_fifo, priority=lc.priority,
                                                      mlockall=lc.mlockall, cpus=list(lc.cpus) or None)
            if lc.gc_freeze:  # before the bring-up: a collection takes tens of ms, a drive's watchdog may not
                gc.collect()
                gc.freeze()
                gc.disable()
            restore = install_signal_handlers(self.safety, STOP_SIGNALS)  # before anything is armed
            self._in_session = True
            yield self
        finally:
            self._in_session = False
            try:
                self.stop()
            finally:
                if lc.gc_freeze:
                    gc.unfreeze()
                    if gc_was:
                        gc.enable()
                if self.realtime:
                    realtime_teardown()
                if restore is not None:
                    restore()

    # ---- the run -----------------------------------------------------------------------------------

    def bring_up_wait(self, lockstep_timeout_s: float | None = None) -> Wait:
        """How a bring-up period passes on this runtime's clock: wall clock (realtime), or one exchange with a
        lockstep plant in another process."""
        if self.cfg.loop.clock == "realtime":
            return RealtimeWait(self.group, self.cfg.sim.Ts)
        return LockstepWait(self.group, lockstep_timeout_s or self.cfg.loop.lockstep_timeout_s)

    def run(
        self,
        duration: float,
        wait: Wait | None = None,
        *,
        presence_timeout_s: float | None = None,
        abort: Callable[[], str] | None = None,
        prime: bool = False,
    ) -> RunResult:
        """Bring the drives up, run the loop for ``duration`` s, stop them; inside :meth:`session`.

        Parameters
        ----------
        wait : Wait, optional
            How a bring-up period passes (default :meth:`bring_up_wait`).
        presence_timeout_s : float, optional
            How long to wait for the drives to appear (default ``safety.startup_timeout_s``).
        abort : callable, optional
            Polled during the bring-up besides the stop flag (see :class:`drivers.bringup.BringUp`).
        prime : bool
            Send one zero-torque command between the bring-up and the first cycle (a lockstep plant in
            another process answers each cycle's commands: the first cycle reads the answer to this one).

        Raises
        ------
        StartupError
            The bring-up failed or was interrupted (after the stop sequence).
        """
        assert self._in_session, "Runtime.run is called inside Runtime.session()"
        cfg, safety, group = self.cfg, self.safety, self.group
        # the config's feasibility (CONTROL.md §3), again: a config changed after loading (command-line
        # overrides) has not been through parse_config. Nothing is sent if it fails.
        infeasible = [f"config: {p}" for p in feasibility_problems(cfg)]
        if infeasible:
            safety.startup_result(infeasible)
            raise StartupError(infeasible, "config")

        def stop_requested() -> str:
            if safety.stop_requested:
                return safety.request_text or "stop requested"
            return abort() if abort is not None else ""

        self.loop.prepare(duration)  # every allocation of the run before the first frame that may arm a drive
        wait = wait or self.bring_up_wait()
        bring = BringUp(group, wait, cfg.sim.Ts, timeout_s=cfg.safety.startup_timeout_s,
                        presence_timeout_s=presence_timeout_s or cfg.safety.startup_timeout_s,
                        abort=stop_requested)
        self._bring_up = bring
        try:
            result = bring.run()
            if not result.ok:
                problems = result.problems or [f"the bring-up was interrupted ({result.aborted}) at its step "
                                               f"'{result.step}'"]
                safety.startup_result(problems)
                raise StartupError(problems, result.step)
            if safety.startup_result([]):
                raise StartupError(safety.startup_problems)
            finish = getattr(wait, "finish", None)
            if finish is not None:
                finish()  # e.g. a lockstep plant in this process: feed zero torque up to the loop's t = 0
            group.reset_counters()
            if prime:
                group.send_torques((0.0,) * group.n_wheels)
            w0 = time.perf_counter()
            res = self.loop.run(duration, freeze_gc=False)
            wall = time.perf_counter() - w0
        finally:
            self.stop()
        return RunResult(res, result, wall, list(self.realtime_report))

    @property
    def armed(self) -> bool:
        """A frame that may enable a drive's power stage has been sent (the stop sequence is owed)."""
        return self._armed or (self._bring_up is not None and self._bring_up.armed)

    def stop(self) -> None:
        """The stop sequence, once, if a drive was armed: the protocol's stop frames (zero torque, then IDLE)."""
        if self._stopped or not self.armed:
            return
        self._stopped = True
        self.group.stop()


# --------------------------------------------------------------------------------------------------
# omr run
# --------------------------------------------------------------------------------------------------


def bus_options(cfg: Config) -> dict[str, Any]:
    """Keyword options of :func:`drivers.bus.open_bus` from the ``bus:`` section."""
    return {"host": cfg.bus.host, "port": cfg.bus.port} if cfg.bus.interface == "socketcand" else {}


def open_robot_bus(cfg: Config) -> can.BusABC:
    """The robot's bus, from the ``bus:`` section (:class:`drivers.bus.BusOpenError` says what to fix)."""
    return open_bus(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate, **bus_options(cfg))


def robot_config(cfg: Config) -> Config:
    """The config as the robot runs it: on the wall clock (``loop.clock`` is a HIL choice)."""
    return replace(cfg, loop=replace(cfg.loop, clock="realtime"))


def run_robot(
    cfg: Config,
    controller: str | Controller = "blf-dsc",
    duration: float | None = None,
    out: Path = Path("out/run"),
    *,
    status: str = "lines",
    report: Callable[[str], None] | None = None,
) -> tuple[dict[str, Any], int]:
    """``omr run`` (and ``omr spin``): the runtime on the robot's bus; writes ``out/<controller>/``
    metrics.json, trace.csv and the CAN log can.blf (each complete or absent, firmware_py.results); returns
    (metrics, exit code).

    Exit code 0: the run completed (and its CAN log is complete); 1: a safety stop or a signal ended it.
    Raises :class:`StartupError` when the drives cannot be brought up (exit 1),
    :class:`drivers.bus.BusOpenError` when the bus cannot be opened.
    ``status``: the one-line-per-second status (``lines``, ``tty`` or ``off``); ``report``: where the start-up
    lines go (real-time measures), default stderr.
    """
    cfg = robot_config(cfg)
    duration = cfg.sim.horizon if duration is None else duration
    say = report or (lambda line: print(line, file=sys.stderr))
    with contextlib.ExitStack() as stack:
        bus = stack.enter_context(open_robot_bus(cfg))
        ctrl = make_controller(controller, cfg) if isinstance(controller, str) else controller
        folder = out / ctrl.name
        folder.mkdir(parents=True, exist_ok=True)
        log_path = folder / "can.blf"
        # the log from the run's own bus (no second handle): every frame sent and read (firmware_py/buslog.py);
        # the ring holds a run's frames both ways (3.5 per cycle each way), beyond it a background writer starts
        can_log = stack.enter_context(BusLog(bus, log_path, frame_log_capacity(2 * round(duration / cfg.sim.Ts))))
        runtime = Runtime(cfg, can_log.bus, ctrl, realtime=True)
        name = runtime.controller.name
        with runtime.session():
            for line in runtime.realtime_report:
                say(line)
            say(f"bringing up {cfg.motors.protocol} drives {list(cfg.motors.drives().node_ids)} on "
                f"{cfg.bus.interface} {cfg.bus.channel} (control period {cfg.sim.Ts * 1e3:g} ms)")
            monitor = StatusLine(LoopStatus(runtime.loop, runtime.safety, cfg.dsc.kb1, cfg.dsc.kb2, duration),
                                 mode=status, prefix=f"omr {'run' if name != 'spin' else 'spin'}: ")
            with monitor:
                rr = runtime.run(duration)
            log_error = can_log.stop()
            metrics, columns, table = robot_outputs(cfg, name, rr.loop, runtime.group, rr.wall_s, runtime.safety,
                                                    rr.bring_up)
            metrics["realtime"] = list(rr.realtime_report)
            metrics["can"]["log_error"] = log_error  # None: the CAN log is complete
            clear_outputs(folder, keep=[log_path] if log_error is None else [])  # no earlier run's files beside
            write_metrics(folder / "metrics.json", metrics)
            write_trace(folder / "trace.csv", columns, table)
    return metrics, (0 if runtime.safety.stop_reason == "completed" and log_error is None else 1)
