"""``omr hil``: the robot's runtime (:class:`firmware_py.runtime.Runtime`) against the plant simulator.

The HIL adds only the plant and its buses around the same runtime ``omr run`` uses (bring-up, loop,
supervisor, stop sequence, signals); where the plant runs depends on the bus (:data:`hil.buses.HIL_BUSES`):

* ``virtual`` — an in-process bus (``hil/inproc_bus.py``, or python-can's with ``hil.virtual_bus: python-can``);
  the plant runs in this process (lockstep: interleaved in the loop's thread, deterministic; realtime: a plant
  thread on the wall clock, SCHED_FIFO one priority below the loop);
* ``socketcand`` — a socketcand hub on 127.0.0.1 (started here) and the plant as its own process
  (``omr plant``), as controller and robot would face each other over a real bus;
* ``socketcan`` — the kernel's CAN (``vcan0``); the plant as its own process.

The CAN log (python-can's writers, the format by suffix, complete or absent): on the in-process bus every sender
records its frames in a ring, written when the run ends (no third bus, no notifier thread beside the loop);
across processes the plant's process writes it (``omr plant --can-log``); on python-can's virtual bus the loop's
own bus records what it sends and reads, as on the robot (firmware_py/buslog.py). The figures are the CLI's to
draw (this module imports nothing of ``tools``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from drivers.bringup import LockstepWait, RealtimeWait, Wait
from drivers.bus import open_bus
from firmware_py.config import Config, to_dict
from firmware_py.loop import TELEMETRY_COLUMNS, LoopResult
from firmware_py.metrics import TRACE_COLUMNS, write_metrics, write_trace
from firmware_py.outputs import estimate, loop_metrics
from firmware_py.outputs import signal as loop_signal
from firmware_py.results import atomic_open, clear_outputs
from firmware_py.runtime import RunResult, Runtime
from firmware_py.status import LoopStatus, StatusLine
from hil.buses import IN_PROCESS
from hil.errors import HILSetupError
from hil.hil_log import open_hil_log
from hil.inproc_bus import open_virtual
from hil.plant_sim import PlantSimulator
from hil.sim import EXTRA_COLUMNS, true_drift

#: how long a plant process may take to come up on the bus (imports are slow under User-Mode Linux) [s]
PLANT_START_TIMEOUT_S = 60.0


@dataclass
class HILOptions:
    controller: str = "blf-dsc"
    bus: str = "virtual"
    channel: str | None = None
    protocol: str | None = None
    clock: str | None = None
    duration: float | None = None
    faults: Path | None = None
    out: Path = Path("out/hil")
    #: the CLI draws the figures of the run folder when set (this module never imports tools)
    figures: bool = True
    log_format: str = "blf"
    port: int | None = None
    #: the status line while running: ``off``, ``tty`` (rewritten in place) or ``lines`` (firmware_py.status)
    status: str = "off"
    #: called with the loop's full-rate telemetry after the run (the CLI's torque-detail figure needs every cycle)
    on_telemetry: Callable[[np.ndarray], None] | None = None


def effective_config(cfg: Config, o: HILOptions) -> Config:
    """The config with the command line's overrides applied (bus, protocol, clock)."""
    motors = replace(cfg.motors, protocol=o.protocol) if o.protocol else cfg.motors
    bus = replace(cfg.bus, interface=o.bus, channel=o.channel or cfg.bus.channel)
    loop = replace(cfg.loop, clock=o.clock) if o.clock else cfg.loop
    return replace(cfg, motors=motors, bus=bus, loop=loop)


def _plant_command(cfg_path: Path, cfg: Config, o: HILOptions, log_path: Path, duration: float,
                   port: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "firmware_py", "plant", "--config", str(cfg_path), "--bus", cfg.bus.interface,
           "--channel", cfg.bus.channel, "--protocol", cfg.motors.protocol, "--clock", cfg.loop.clock,
           # a safety net only (the runner ends the plant with SIGTERM): lockstep may run far slower than
           # real time (under UML), a realtime plant starts before the loop does
           "--duration", f"{(3600.0 + 100.0 * duration) if cfg.loop.clock == 'lockstep' else duration + 60.0:g}",
           "--log", str(log_path), "--quiet", "--can-log", str(log_path.parent / f"can.{o.log_format}")]
    if port is not None:
        cmd += ["--port", str(port)]
    if o.faults is not None:
        cmd += ["--faults", str(o.faults)]
    return cmd


def run_hil(cfg: Config, o: HILOptions) -> tuple[dict[str, Any], int]:
    """Run the robot's runtime against the plant simulator; write outputs; return (metrics, exit code).

    Raises :class:`firmware_py.runtime.StartupError` if the (emulated) drives cannot be brought up, and
    :class:`hil.errors.HILSetupError` if the plant side cannot be set up (hub, plant process).
    """
    cfg = effective_config(cfg, o)
    duration = o.duration if o.duration is not None else cfg.sim.horizon
    out = o.out / o.controller
    out.mkdir(parents=True, exist_ok=True)
    protocol_name = cfg.motors.protocol
    in_process = cfg.bus.interface in IN_PROCESS
    lockstep = cfg.loop.clock == "lockstep"
    # the name must not end in digits: python-can's BLF writer takes a trailing number as the channel (u16) and
    # its Notifier thread dies on e.g. "omr-hil-fc067378" (struct.error) — the CAN log would stop silently
    channel = cfg.bus.channel if not in_process else (o.channel or f"omr-hil-{uuid.uuid4().hex[:8]}-v")
    faults = None
    if o.faults is not None and in_process:
        from hil.faults import FaultInjector, load_faults

        faults = FaultInjector(load_faults(o.faults), seed=cfg.hil.seed)

    with contextlib.ExitStack() as stack:
        port = o.port if o.port is not None else cfg.bus.port
        if cfg.bus.interface == "socketcand":
            # the hub in a process of its own, as socketcand would be: its threads do not share our GIL; in a
            # realtime run under SCHED_FIFO one priority below the loop (a bus must not stall while the loop runs)
            fifo = cfg.loop.priority - 1 if not lockstep and cfg.loop.sched_fifo else 0
            hub, port = _start_hub(o.port if o.port is not None else 0, fifo)
            stack.callback(_end_process, hub)
        bus_kw: dict[str, Any] = {"host": "127.0.0.1", "port": port} if cfg.bus.interface == "socketcand" else {}
        if in_process and lockstep:
            bus_kw["preserve_timestamps"] = True  # frames carry the simulated time (the emulator stamps it)
        if in_process:  # hil/inproc_bus.py (no copy per receiver) or python-can's (hil.virtual_bus)
            robot_bus = stack.enter_context(open_virtual(cfg.hil.virtual_bus, channel, **bus_kw))
        else:
            robot_bus = stack.enter_context(open_bus(cfg.bus.interface, channel, cfg.bus.bitrate, **bus_kw))
        log_path = out / f"can.{o.log_format}"
        can_log = stack.enter_context(open_hil_log(cfg, channel, log_path, in_process, bus_kw,
                                                   round(duration / cfg.sim.Ts), robot_bus))
        robot_bus = getattr(can_log, "bus", robot_bus)  # python-can's virtual bus: the log is the robot's own

        plant: PlantSimulator | None = None
        proc: subprocess.Popen[bytes] | None = None
        plant_log = out / "plant_log.npz"
        if in_process:
            # the plant's frames keep the emulator's stamp: lockstep the simulated time, realtime the moment the
            # drives sampled (hil/plant_sim.py)
            plant_bus = stack.enter_context(open_virtual(cfg.hil.virtual_bus, channel,
                                                         **{**bus_kw, "preserve_timestamps": True}))
            plant = PlantSimulator(cfg, plant_bus, protocol_name, frame_hook=faults.hook if faults else None,
                                   lockstep=lockstep)
            plant.record = True
            if faults is not None:
                faults.attach(plant)
        else:
            cfg_path = out / "config.yaml"
            with atomic_open(cfg_path) as fh:
                fh.write(yaml.safe_dump(to_dict(cfg), sort_keys=False))
            cmd = _plant_command(cfg_path, cfg, o, plant_log, duration, port)
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(out / "plant.stderr", "wb"))
            stack.callback(_end_process, proc)

        lockstep_plant = plant if plant is not None and lockstep else None
        plant_cpus: list[int] | None = None  # the plant thread's CPUs (None: unchanged)
        if plant is not None and not lockstep and (cfg.hil.plant_with_loop or cfg.hil.pin_threads):
            mine = sorted(os.sched_getaffinity(0))
            loop_cpus = list(cfg.loop.cpus) or mine[-1:]
            if cfg.hil.plant_with_loop:
                # the plant's thread on the loop's CPU: a stall of that CPU stalls both (credited as the loop's gap)
                plant_cpus = loop_cpus
            else:
                # the loop on its CPU(s), the plant's thread on the others: neither migrates onto the other's caches
                plant_cpus = [c for c in mine if c not in loop_cpus] or None
            if plant_cpus is not None:
                cfg = replace(cfg, loop=replace(cfg.loop, cpus=tuple(loop_cpus)))
        # a realtime run gets the loop's real-time measures (SCHED_FIFO, …) as on the robot
        runtime = Runtime(cfg, robot_bus, o.controller,
                          after_send=lockstep_plant.lockstep_cycle if lockstep_plant else None,
                          true_state=lockstep_plant.true_state if lockstep_plant else None, realtime=not lockstep)
        plant_stop = threading.Event()
        plant_thread: threading.Thread | None = None
        if plant is not None and not lockstep:
            # the drives power up with the plant, before the bring-up (as on a robot): a plant thread on the wall
            # clock; it must not stall while the loop runs: SCHED_FIFO one priority below the loop (hil/plant_sim.py),
            # the GIL handed over within hil.switch_interval_s
            fifo = cfg.loop.priority - 1 if cfg.loop.sched_fifo and cfg.loop.priority > 1 else None
            plant_thread = threading.Thread(target=plant.run_realtime, args=(plant_stop, duration + 120.0),
                                            kwargs={"fifo_priority": fifo, "cpus": plant_cpus}, daemon=True,
                                            name="plant")
            stack.callback(sys.setswitchinterval, sys.getswitchinterval())
            sys.setswitchinterval(cfg.hil.switch_interval_s)
            plant_thread.start()
        wait: Wait
        if lockstep_plant is not None:
            wait = lockstep_plant.bring_up_wait(runtime.group)
        elif lockstep:
            wait = runtime.bring_up_wait(lockstep_timeout_s=0.2)
        else:
            wait = RealtimeWait(runtime.group, cfg.sim.Ts)

        def plant_process_died() -> str:
            if proc is not None and proc.poll() is not None:
                raise HILSetupError(f"the plant process exited with code {proc.returncode} during start-up "
                                    "(see plant.stderr in the output folder)")
            return ""

        monitor = StatusLine(LoopStatus(runtime.loop, runtime.safety, cfg.dsc.kb1, cfg.dsc.kb2, duration),
                             mode=o.status, period_s=0.5 if o.status == "tty" else 1.0, prefix="omr hil: ")
        with runtime.session():
            for line in runtime.realtime_report:
                print(f"omr hil: {line}", file=sys.stderr)
            if not lockstep:  # (the in-process CAN log is written at the end: a run's start is told here)
                print(f"omr hil: loop starting ({1.0 / cfg.sim.Ts:g} Hz realtime, {duration:g} s)", file=sys.stderr,
                      flush=True)
            try:
                with monitor:
                    if isinstance(wait, LockstepWait) and proc is not None:
                        _await_lockstep_plant(wait, runtime, plant_process_died)
                    rr = runtime.run(duration, wait, abort=plant_process_died, prime=proc is not None and lockstep,
                                     presence_timeout_s=PLANT_START_TIMEOUT_S if proc is not None else None)
            finally:
                plant_stop.set()
                if plant_thread is not None:
                    plant_thread.join(timeout=2.0)
                if proc is not None:
                    _end_process(proc)
            log_error = can_log.stop()
            true_hist = _true_history(plant, plant_log if proc is not None else None)
            metrics, table = _outputs(cfg, o, runtime, rr, true_hist)
            if o.on_telemetry is not None:
                o.on_telemetry(rr.loop.telemetry)
            if faults is not None:
                metrics["faults"] = faults.summary()
            metrics["can"]["log_error"] = log_error  # None: the CAN log is complete
            ours = ([log_path] if log_error is None else []) + (
                [cfg_path, plant_log, out / "plant.stderr"] if proc is not None else [])
            clear_outputs(out, keep=ours)  # an earlier run's files never sit beside this run's
            write_metrics(out / "metrics.json", metrics)
            write_trace(out / "trace.csv", TRACE_COLUMNS + EXTRA_COLUMNS + EST_COLUMNS, table)
    # 0: the run completed; 1: a safety stop (or SIGINT/SIGTERM/SIGHUP) ended it early, or the CAN log is incomplete
    return metrics, (0 if runtime.safety.stop_reason == "completed" and log_error is None else 1)


def _await_lockstep_plant(wait: LockstepWait, runtime: Runtime, plant_process_died: Callable[[], str]) -> None:
    """A lockstep plant in another process: nothing is sent before its power-on feedback has arrived.

    The plant answers every cycle's worth of torque frames it receives, and announces itself once with a feedback
    per wheel when it starts serving (hil/plant_sim.py, ``lockstep_serve``). A frame the bring-up sent while the
    plant was still starting was lost (its socket not yet open) or answered after that announcement (queued
    meanwhile): the two are indistinguishable here, and in the second case one answer too many stayed in flight
    after the bring-up — the loop's cycle 1 then read the plant standing still instead of its answer to cycle 0
    (a barrier stop at t = 0.001 s with the DJI drives, whose bring-up ends on their first feedback). Listening
    first makes every later answer countable (:class:`drivers.bringup.LockstepWait`).
    """
    safety = runtime.safety

    def abort() -> str:
        if safety.stop_requested:
            return safety.request_text or "stop requested"
        return plant_process_died()

    if not wait.power_on(PLANT_START_TIMEOUT_S, abort) and not safety.stop_requested:
        raise HILSetupError(f"the plant process sent no power-on feedback within {PLANT_START_TIMEOUT_S:g} s "
                            "(see plant.stderr in the output folder)")


EST_COLUMNS = ("est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega")


def _start_hub(port: int, fifo_priority: int = 0) -> tuple[subprocess.Popen[bytes], int]:
    """Start ``python -m hil.socketcand_hub`` on 127.0.0.1 and return it with the port it listens on."""
    proc = subprocess.Popen([sys.executable, "-m", "hil.socketcand_hub", "--host", "127.0.0.1", "--port", str(port),
                             "--sched-fifo", str(max(0, fifo_priority))],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    line = proc.stdout.readline().decode(errors="replace").strip()  # "socketcand hub listening on HOST:PORT"
    if "listening on" not in line:
        _end_process(proc)
        raise HILSetupError(f"the socketcand hub did not start (port {port} in use?): {line!r}")
    return proc, int(line.rsplit(":", 1)[1])


def _end_process(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _true_history(plant: PlantSimulator | None, log: Path | None) -> np.ndarray | None:
    """Rows t, x, y, θ, vx, vy, ω, τ1..3 of the true plant (in-process record or the plant's log file)."""
    if plant is not None:
        return np.array(plant.history) if plant.history else None
    if log is not None and log.is_file():
        with np.load(log) as z:
            return z["history"]
    return None


def _outputs(cfg: Config, o: HILOptions, runtime: Runtime, rr: RunResult,
             hist: np.ndarray | None) -> tuple[dict[str, Any], np.ndarray]:
    """metrics.json and trace.csv of a HIL run: judged on the plant's true state, the estimate beside it."""
    res = rr.loop
    tel = res.telemetry
    t = tel[:, 0]
    est = estimate(res)
    true = _true_columns(res)
    if hist is not None and len(hist) > 1 and not np.isfinite(true).all():
        # true state at the loop's times (the plant's clock = loop time in lockstep; wall time in realtime)
        for j in range(6):
            true[:, j] = np.interp(t, hist[:, 0], hist[:, 1 + j])
    if not np.isfinite(true).all():
        true = est.copy()  # no plant log: the estimate is all there is
    x1, x2 = true[:, :3], true[:, 3:]
    m = loop_metrics(cfg, runtime.controller.name, res, x1, x2, runtime.group, rr.wall_s, runtime.safety,
                     rr.bring_up)
    err_v = est[:, 3:] - x2
    err_p = est[:, :3] - x1
    m["estimator"] = {
        "velocity_rms_error": [float(v) for v in np.sqrt(np.mean(err_v**2, axis=0))],
        "velocity_max_error": [float(v) for v in np.abs(err_v).max(axis=0)],
        "pose_rms_error": [float(v) for v in np.sqrt(np.mean(err_p**2, axis=0))],
    }
    F = true_drift(cfg, t, x1, x2)  # the plant's true F + d: the HIL knows it, a robot does not

    def s(nm: str) -> np.ndarray:
        return loop_signal(res, nm)[sel]

    sel = slice(None, None, cfg.sim.trace_every)
    table = np.hstack([
        t[sel, None], x1[sel], x2[sel], s("x1d"), tel[sel, 7:10], s("v"), s("x1d_dot"), s("z1"), s("z2"),
        s("alpha"), s("zeta2"), s("F_hat"), F[sel], s("lam"), s("rho_hat"), est[sel],
    ])
    return m, table


def _true_columns(res: LoopResult) -> np.ndarray:
    """The true state the loop recorded (lockstep in-process), NaN where it had none."""
    i = TELEMETRY_COLUMNS.index("x")
    return res.telemetry[:, i : i + 6].copy()
