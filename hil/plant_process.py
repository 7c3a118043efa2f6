"""``omr plant``: the plant simulator alone, in its own process, answering on the bus as the motor drivers.

Kept apart from the controller side (no estimator, no filterpy/scipy import): it starts fast, which matters
under User-Mode Linux where imports are many times slower.
"""

from __future__ import annotations

import contextlib
import gc
import signal
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from drivers.bus import open_bus
from drivers.protocol import get_protocol
from firmware_py.config import Config
from firmware_py.drives import wheel_configs
from firmware_py.results import write_atomic
from firmware_py.status import StatusLine
from hil.plant_sim import PlantSimulator


def run_plant(cfg: Config, bus_kind: str, channel: str, protocol: str, clock: str, duration: float,
              faults_path: Path | None, log: Path | None, port: int | None, status: str = "off",
              can_log: Path | None = None) -> int:
    """``omr plant``: the plant simulator alone, answering on the bus until ``duration`` or SIGINT/SIGTERM/SIGHUP.

    ``status``: a status line (``tty``: rewritten in place; see :mod:`firmware_py.status`) with the drives'
    time, the robot's time and pose, the frames handled and the drives' state. ``can_log``: also log every frame
    on the bus to this file (a listening bus and python-can's Notifier in this process, so that the controller's
    process has no logging thread competing with its loop).
    """
    faults = None
    if faults_path is not None:
        from hil.faults import FaultInjector, load_faults

        faults = FaultInjector(load_faults(faults_path), seed=cfg.hil.seed)
    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    kw: dict[str, Any] = {"host": "127.0.0.1", "port": port or cfg.bus.port} if bus_kind == "socketcand" else {}
    try:
        with contextlib.ExitStack() as stack:
            bus = stack.enter_context(open_bus(bus_kind, channel, **kw))
            if can_log is not None:
                import can

                from drivers.canlog import open_can_log
                from firmware_py.results import CanLog

                log_bus = stack.enter_context(open_bus(bus_kind, channel, **kw))
                writer = CanLog(can_log, open_can_log)  # streamed under the partial name, renamed when closed
                stack.callback(writer.close)
                notifier = can.Notifier(log_bus, [writer], timeout=0.05)
                stack.callback(notifier.stop)  # stops (flushes) the writer; before the bus closes, then close()
            plant = PlantSimulator(cfg, bus, protocol, frame_hook=faults.hook if faults else None,
                                   lockstep=clock == "lockstep",
                                   periodic_heartbeat=bus_kind == "socketcan" and clock == "realtime" and not faults)
            plant.record = log is not None
            if faults is not None:
                faults.attach(plant)
            timer = threading.Timer(duration, stop.set)
            timer.daemon = True
            timer.start()
            monitor = StatusLine(plant.status_text, mode=status, period_s=0.5, prefix="omr plant: ")
            try:
                with monitor:
                    if clock == "lockstep":
                        plant.lockstep_serve(expected_frames=_torque_frames(cfg, protocol), stop=stop)
                    else:  # SCHED_FIFO as the loop's, one priority below (config loop.sched_fifo, loop.priority)
                        fifo = cfg.loop.priority - 1 if cfg.loop.sched_fifo and cfg.loop.priority > 1 else None
                        with _no_gc_pass(cfg.loop.gc_freeze):
                            plant.run_realtime(stop, duration, fifo_priority=fifo)
            finally:
                timer.cancel()
                if log is not None:
                    hist = np.array(plant.history) if plant.history else np.zeros((0, 10))
                    write_atomic(log, lambda tmp: np.savez(tmp, history=hist))  # complete or absent
    finally:
        for s_, h in old.items():
            signal.signal(s_, h)
    return 0


def _torque_frames(cfg: Config, protocol: str) -> int:
    """Torque command frames per control cycle of the configured drives (3 ODrive Set_Input_Torque, 1 DJI 0x200)."""
    p = get_protocol(protocol)
    p.configure(wheel_configs(replace(cfg, motors=replace(cfg.motors, protocol=protocol))))
    return len(p.cycle_frames()[0])


@contextlib.contextmanager
def _no_gc_pass(freeze: bool) -> Iterator[None]:
    """While the realtime plant runs, no pass of the cyclic garbage collector (``loop.gc_freeze``, as the loop).

    A generation-2 collection of this process's ≈ 37 000 tracked objects took 18.5 ms on the project's VM: the
    drives then answer nothing for that long, which a 20 ms feedback timeout reports as ``stale_feedback`` (seen at
    t ≈ 13.7 s of a 20 s ``omr hil --bus socketcand`` run, where the first full collection fell). What the plant
    makes per step is acyclic and freed by reference counting.
    """
    was = gc.isenabled()
    if freeze:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        yield
    finally:
        if freeze:
            gc.unfreeze()
            if was:
                gc.enable()
