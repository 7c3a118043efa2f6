"""``omr hil`` / ``omr run`` orchestration: buses, plant (in-process or its own process), loop, outputs.

Bus kinds:

* ``virtual`` — python-can's in-process bus; the plant runs in this process (lockstep: interleaved in the
  loop's thread, deterministic; realtime: a plant thread on the wall clock);
* ``socketcand`` — a socketcand hub on 127.0.0.1 (started here) and the plant as its own process
  (``omr plant``), as controller and robot would face each other over a real bus;
* ``socketcan`` — the kernel's CAN (``vcan0`` in HIL, ``can0`` on the robot); plant as its own process.

A third bus on the same channel listens to everything for the CAN log (python-can's BLF/ASC writers).
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import can
import numpy as np
import yaml

from drivers.bus import open_bus
from drivers.motor_group import MotorGroup
from drivers.protocol import frame_bits
from firmware_py.config import Config, feasibility_problems, to_dict
from firmware_py.controllers import SIGNALS, make_controller
from firmware_py.controllers.base import N_SIGNALS
from firmware_py.drives import make_motor_group
from firmware_py.estimator import StateEstimator, WheelStateEstimator
from firmware_py.loop import TELEMETRY_COLUMNS, ControlLoop, LoopResult
from firmware_py.metrics import TRACE_COLUMNS, run_metrics, write_metrics, write_trace
from firmware_py.safety import SafetySupervisor, install_signal_handlers
from firmware_py.timing import realtime_setup, realtime_teardown
from hil.errors import HILSetupError
from hil.plant_sim import PlantSimulator
from hil.sim import EXTRA_COLUMNS, true_drift

_C = {c: i for i, c in enumerate(TELEMETRY_COLUMNS)}
_SIG0 = _C["sig0"]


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
    figures: bool = True
    log_format: str = "blf"
    port: int | None = None
    #: the real robot (``omr run``): no plant, the drives are on ``bus``; real-time measures applied
    robot: bool = False


def effective_config(cfg: Config, o: HILOptions) -> Config:
    """The config with the command line's overrides applied (bus, protocol, clock)."""
    motors = replace(cfg.motors, protocol=o.protocol) if o.protocol else cfg.motors
    bus = replace(cfg.bus, interface=o.bus, channel=o.channel or cfg.bus.channel)
    loop = replace(cfg.loop, clock=o.clock) if o.clock else cfg.loop
    return replace(cfg, motors=motors, bus=bus, loop=loop)


def make_estimator(cfg: Config) -> StateEstimator:
    p = cfg.robot.params()
    e = cfg.estimator
    # the motor group hands over multi-turn wheel angles (it unwraps DJI's 13-bit rotor angle)
    wheels = WheelStateEstimator(
        p, encoder_cpr=e.encoder_cpr, gear_ratio=cfg.motors.drives().gear_ratio[0], wrapped_angle=False,
        speed_sigma=e.speed_sigma, accel_psd=e.accel_psd, angle_sigma=e.angle_sigma or None,
    )
    return StateEstimator(p, wheels)


def _plant_command(cfg_path: Path, cfg: Config, o: HILOptions, log_path: Path, duration: float,
                   port: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "firmware_py", "plant", "--config", str(cfg_path), "--bus", cfg.bus.interface,
           "--channel", cfg.bus.channel, "--protocol", cfg.motors.protocol, "--clock", cfg.loop.clock,
           # a safety net only (the runner ends the plant with SIGTERM): lockstep may run far slower than
           # real time (under UML), a realtime plant starts before the loop does
           "--duration", f"{(3600.0 + 100.0 * duration) if cfg.loop.clock == 'lockstep' else duration + 60.0:g}",
           "--log", str(log_path)]
    if port is not None:
        cmd += ["--port", str(port)]
    if o.faults is not None:
        cmd += ["--faults", str(o.faults)]
    return cmd


def run_hil(cfg: Config, o: HILOptions) -> tuple[dict[str, Any], int]:
    """Run the controller loop against the plant simulator; write outputs; return (metrics, exit code)."""
    cfg = effective_config(cfg, o)
    duration = o.duration if o.duration is not None else cfg.sim.horizon
    out = o.out / o.controller
    out.mkdir(parents=True, exist_ok=True)
    protocol_name = cfg.motors.protocol
    in_process = cfg.bus.interface == "virtual" and not o.robot
    # the name must not end in digits: python-can's BLF writer takes a trailing number as the channel (u16) and
    # its Notifier thread dies on e.g. "omr-hil-fc067378" (struct.error) — the CAN log would stop silently
    channel = cfg.bus.channel if not in_process else (o.channel or f"omr-hil-{uuid.uuid4().hex[:8]}-v")
    ctrl = make_controller(o.controller, cfg)
    c = cfg.constraints
    safety = SafetySupervisor(cfg.safety, c.kc1, c.kc2, c.tau_min, c.tau_max,
                              node_ids=cfg.motors.drives().node_ids)
    est = make_estimator(cfg)
    faults = None
    if o.faults is not None and in_process:
        from hil.faults import FaultInjector, load_faults

        faults = FaultInjector(load_faults(o.faults), seed=cfg.hil.seed)

    with contextlib.ExitStack() as stack:
        port = o.port if o.port is not None else cfg.bus.port
        if cfg.bus.interface == "socketcand":
            # the hub in a process of its own, as socketcand would be: its threads do not share our GIL
            hub, port = _start_hub(o.port if o.port is not None else 0)
            stack.callback(_end_process, hub)
        bus_kw: dict[str, Any] = {"host": "127.0.0.1", "port": port} if cfg.bus.interface == "socketcand" else {}
        lockstep_in_process = in_process and cfg.loop.clock == "lockstep"
        if lockstep_in_process:
            bus_kw["preserve_timestamps"] = True  # frames carry the simulated time (the emulator stamps it)
        robot_bus = stack.enter_context(open_bus(cfg.bus.interface, channel, **bus_kw))
        log_bus = stack.enter_context(open_bus(cfg.bus.interface, channel, **bus_kw))
        log_path = out / f"can.{o.log_format}"
        writer = _OneBusLog(can.Logger(str(log_path)))
        notifier = can.Notifier(log_bus, [writer], timeout=0.05)
        stack.callback(_stop_logging, notifier, writer)

        plant: PlantSimulator | None = None
        plant_thread: threading.Thread | None = None
        plant_stop = threading.Event()
        proc: subprocess.Popen[bytes] | None = None
        plant_log = out / "plant_log.npz"
        if o.robot:
            pass
        elif in_process:
            plant_bus = stack.enter_context(open_bus("virtual", channel, **bus_kw))
            plant = PlantSimulator(cfg, plant_bus, protocol_name, frame_hook=faults.hook if faults else None,
                                   lockstep=cfg.loop.clock == "lockstep")
            plant.record = True
            if faults is not None:
                faults.attach(plant)
        else:
            cfg_path = out / "config.yaml"
            cfg_path.write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
            cmd = _plant_command(cfg_path, cfg, o, plant_log, duration, port)
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(out / "plant.stderr", "wb"))
            stack.callback(_end_process, proc)

        # in lockstep across processes the bus timestamps are wall time, not the plant's: no timing heuristics
        group = make_motor_group(cfg, robot_bus, realtime_stamps=cfg.loop.clock == "realtime")
        # start-up: drivers to closed loop; every configured node must answer
        if plant is not None:
            group.startup()
            plant.emulator.pump(0.0)
            plant.emulator.feedback_now(0.0)
            ready = group.startup(timeout=1.0)
            # wait for every wheel's first motion feedback (a fault may delay it): the drivers' clock runs,
            # the robot does not move before the first torque command
            for j in range(1, 200):
                if all(group.feedback.motion_count > 0):
                    break
                plant.emulator.tick(j * cfg.sim.Ts)
                group.collect(time.monotonic() + 0.002)
        else:
            # a plant process imports and starts (slow under UML); a real robot's drives answer at once
            ready = _wait_ready(group, timeout=cfg.safety.startup_timeout_s if o.robot else 60.0, proc=proc,
                                lockstep=cfg.loop.clock == "lockstep")
        problems = safety.startup_check(_nodes_seen(group), [group.protocol.wheel_ready(group.feedback, i)
                                                              for i in range(3)], feasibility_problems(cfg))
        if not ready or problems:
            group.stop()
            raise HILSetupError("drives not ready: " + "; ".join(problems or ["no feedback from the plant"]))
        group.reset_counters()
        if plant is None and cfg.loop.clock == "lockstep":
            # lockstep across processes: each cycle collects the plant's answer to the previous command, so
            # the first cycle needs one zero-torque command before it (it does not start the robot moving)
            group.send_torques((0.0, 0.0, 0.0))

        after_send = None
        if plant is not None and cfg.loop.clock == "lockstep":
            after_send = plant.lockstep_cycle
            plant.emulator.feedback_now(0.0)
        elif plant is not None:
            plant_thread = threading.Thread(target=plant.run_realtime, args=(plant_stop, duration + 2.0),
                                            daemon=True, name="plant")
            sys.setswitchinterval(0.0005)
            plant_thread.start()
        loop = ControlLoop(cfg, ctrl, group, est, safety, cfg.loop.clock, after_send=after_send,
                           true_state=(plant.true_state if plant is not None and after_send else None))
        restore = install_signal_handlers(safety)
        stack.callback(restore)  # a signal while the results are written only sets the (spent) stop flag
        rt_report: list[str] = []
        if o.robot:
            lc = cfg.loop
            rt_report = realtime_setup(sched_fifo=lc.sched_fifo, priority=lc.priority, mlockall=lc.mlockall,
                                       cpus=list(lc.cpus) or None, gc_freeze=False)
            for line in rt_report:
                print(f"omr run: {line}", file=sys.stderr)
        try:
            w0 = time.perf_counter()
            res = loop.run(duration)
            wall = time.perf_counter() - w0
        finally:
            if rt_report:
                realtime_teardown()
            group.stop()
            plant_stop.set()
            if plant_thread is not None:
                plant_thread.join(timeout=2.0)
            if proc is not None:
                _end_process(proc)
        time.sleep(0.1)  # let the listener take the last frames
        _stop_logging(notifier, writer)

        true_hist = _true_history(plant, plant_log if proc is not None else None)
        metrics, table = _outputs(cfg, o, ctrl.name, res, true_hist, group, wall, safety)
        if faults is not None:
            metrics["faults"] = faults.summary()
        write_metrics(out / "metrics.json", metrics)
        write_trace(out / "trace.csv", TRACE_COLUMNS + EXTRA_COLUMNS + EST_COLUMNS, table)
    if o.figures:
        from tools import figures

        figures.plot_dir(out, cfg)
    # 0: the run completed; 1: a safety stop (or SIGINT/SIGTERM) ended it early
    return metrics, (0 if safety.stop_reason == "completed" else 1)


EST_COLUMNS = ("est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega")


def _nodes_seen(group: MotorGroup) -> list[bool]:
    fb = group.feedback
    return [bool(fb.motion_count[i] > 0 or np.isfinite(fb.status_stamp[i])) for i in range(group.n_wheels)]


def _wait_ready(group: MotorGroup, timeout: float, proc: subprocess.Popen[bytes] | None,
                lockstep: bool = False) -> bool:
    """Cross-process / robot start-up: the start-up frames, then wait until every drive is ready and has sent
    motion feedback. In lockstep the plant's time moves only with commands, so zero-torque cycles are sent
    meanwhile (they do not move the robot)."""
    end = time.monotonic() + timeout
    zeros = (0.0, 0.0, 0.0)
    group.startup()
    next_startup = time.monotonic() + 1.0
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise HILSetupError(f"the plant process exited with code {proc.returncode} during start-up "
                                "(see plant.stderr in the output folder)")
        # zero-torque commands meanwhile: in lockstep they move the plant's clock, in realtime they feed the
        # drives' CAN watchdog (an ODrive trips to IDLE after watchdog_timeout without a command)
        group.send_torques(zeros)
        if lockstep:
            group.collect(time.monotonic() + 0.2)
        else:
            t_poll = time.monotonic() + 0.01
            while time.monotonic() < t_poll:
                group.poll(0.002)
        if group.ready() and all(group.feedback.motion_count > 0):
            return True
        if time.monotonic() >= next_startup:  # a drive that missed the start-up frames gets them again
            group.startup()
            next_startup = time.monotonic() + 1.0
    return False


class _OneBusLog(can.Listener):
    """The CAN log of the one bus of a run: frames go to python-can's writer with ``channel`` cleared.

    python-can's BLF/ASC writers turn a channel *name*'s trailing digits into the channel number
    (``omr-hil-99999`` → 99999), which overflows BLF's u16 field and kills the listener thread; the log of a
    single bus needs no channel number, the writer's default (1) is used.
    """

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = None  # this listener's own copy of the frame (each bus receives its own)
        self.writer.on_message_received(msg)

    def stop(self) -> None:
        self.writer.stop()


def _start_hub(port: int) -> tuple[subprocess.Popen[bytes], int]:
    """Start ``python -m hil.socketcand_hub`` on 127.0.0.1 and return it with the port it listens on."""
    proc = subprocess.Popen([sys.executable, "-m", "hil.socketcand_hub", "--host", "127.0.0.1", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert proc.stdout is not None
    line = proc.stdout.readline().decode(errors="replace").strip()  # "socketcand hub listening on HOST:PORT"
    if "listening on" not in line:
        _end_process(proc)
        raise HILSetupError(f"the socketcand hub did not start (port {port} in use?): {line!r}")
    return proc, int(line.rsplit(":", 1)[1])


def _stop_logging(notifier: can.Notifier, writer: can.Listener) -> None:
    """Stop the CAN log once (idempotent: called on the normal path and again on every exit path)."""
    if getattr(writer, "_omr_stopped", False):
        return
    notifier.stop()  # also stops (flushes, closes) the writer
    writer._omr_stopped = True  # type: ignore[attr-defined]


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


def _outputs(cfg: Config, o: HILOptions, name: str, res: LoopResult, hist: np.ndarray | None,
             group: MotorGroup, wall: float, safety: SafetySupervisor) -> tuple[dict[str, Any], np.ndarray]:
    tel = res.telemetry
    t = tel[:, 0]
    est = tel[:, 1:7]
    tau = tel[:, 7:10]
    sig = tel[:, _SIG0 : _SIG0 + N_SIGNALS]
    true = tel[:, _C["x"] : _C["x"] + 6].copy()
    if hist is not None and len(hist) > 1 and not np.isfinite(true).all():
        # true state at the loop's times (the plant's clock = loop time in lockstep; wall time in realtime)
        for j in range(6):
            true[:, j] = np.interp(t, hist[:, 0], hist[:, 1 + j])
    if not np.isfinite(true).all():
        true = est.copy()  # no plant log (e.g. the real robot): the estimate is all there is
    x1, x2 = true[:, :3], true[:, 3:]

    def s(nm: str) -> np.ndarray:
        off, n = SIGNALS[nm]
        return sig[:, off : off + n]

    c = cfg.constraints
    m = run_metrics(name, t, x1, x2, s("x1d"), tau, s("v"), c.kc1, c.kc2, c.tau_min, c.tau_max, cfg.sim.Ts)
    m["loop"] = res.timing
    ph = tel[:, _C["us_collect"] : _C["us_collect"] + 4]
    m["loop"]["phase_us"] = {
        name[3:]: {"p50": float(np.percentile(ph[:, j], 50)), "p99": float(np.percentile(ph[:, j], 99))}
        for j, name in enumerate(("us_collect", "us_estimate", "us_control", "us_send"))
    } if len(ph) else {}
    m["loop"]["clock"] = cfg.loop.clock
    m["loop"]["wall_s"] = wall
    dur = max(len(t) * cfg.sim.Ts if cfg.loop.clock == "lockstep" else wall, 1e-9)
    bits = frame_bits(8)
    m["can"] = {
        "tx": group.tx, "rx": group.rx, "dropped": group.dropped, "rejected": group.rejected,
        "bus_load": (group.tx + group.rx) * bits / (cfg.bus.bitrate * dur),
        "protocol": cfg.motors.protocol, "interface": cfg.bus.interface,
        "kernel_filters": group.kernel_filters,
    }
    err_v = est[:, 3:] - x2
    err_p = est[:, :3] - x1
    m["estimator"] = {
        "velocity_rms_error": [float(v) for v in np.sqrt(np.mean(err_v**2, axis=0))],
        "velocity_max_error": [float(v) for v in np.abs(err_v).max(axis=0)],
        "pose_rms_error": [float(v) for v in np.sqrt(np.mean(err_p**2, axis=0))],
    }
    m["safety"] = safety.summary()
    F = true_drift(cfg, t, x1, x2)
    every = cfg.sim.trace_every
    sel = slice(None, None, every)
    table = np.hstack([
        t[sel, None], x1[sel], x2[sel], s("x1d")[sel], tau[sel], s("v")[sel], s("x1d_dot")[sel], s("z1")[sel],
        s("z2")[sel], s("alpha")[sel], s("zeta2")[sel], s("F_hat")[sel], F[sel], s("lam")[sel],
        s("rho_hat")[sel], est[sel],
    ])
    return m, table


def run_robot(cfg: Config, controller: str, duration: float | None, out: Path) -> tuple[dict[str, Any], int]:
    """``omr run``: the controller on the real robot's bus (``bus:`` section, socketcan on the robot)."""
    o = HILOptions(controller=controller, bus=cfg.bus.interface, channel=cfg.bus.channel, clock="realtime",
                   duration=duration, out=out, figures=False, robot=True)
    return run_hil(cfg, o)
