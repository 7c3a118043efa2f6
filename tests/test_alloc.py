"""Nothing allocates per cycle on the robot path: the whole ControlLoop cycle, counted with tracemalloc.

How it is counted. tracemalloc sees every block Python's allocators hand out (objects, lists' item arrays,
numpy's data and array objects). A block allocated during a cycle raises the traced *peak* above the level
the cycle started at, even if it is freed before the cycle ends; one kept raises the *current* level. So for
each cycle: ``peak − start`` = bytes allocated in the cycle (0 ⇔ no allocation; the number of cycles with any
is the count asserted), ``end − start`` = bytes retained. (A block freed and another of the same size
allocated afterwards in the same cycle would not raise the peak; with nothing allocated, nothing of the
cycle's own is freed either, and the negative control below shows a single list per cycle is caught.)

What is measured: the lockstep in-process HIL loop (the runner's set-up, hil/inproc_bus.py as the bus) for a
few hundred cycles after a warm-up, the cycle being everything of ``ControlLoop.run`` between two calls of
the plant: telemetry, loop statistics, collect (bus recv, decode, motor group), estimator, controller,
supervisor check and clamp, codec, send. The plant's own cycle (the robot's stand-in, ``after_send``) is
excluded, and ``true_state`` (HIL only) is not used. Float objects come from CPython's free list and small
ints from its cache: neither is an allocation, by design of the code (counters are floats, loops are
``while`` loops, numpy is read with ``.item``).
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from drivers.motor_group import MotorGroup
from drivers.protocol import get_protocol
from firmware_py.buslog import LoggedBus
from firmware_py.config import load_config
from firmware_py.controllers import make_controller
from firmware_py.drives import wheel_configs
from firmware_py.framelog import RingWriter
from firmware_py.loop import ControlLoop
from firmware_py.runtime import make_estimator
from firmware_py.safety import SafetySupervisor
from hil.inproc_bus import FrameLog, InProcessBus
from hil.plant_sim import PlantSimulator

WARMUP = 60  # first cycles: specialising interpreter, first-call caches, deque blocks
MEASURED = 300


class _NullListener:
    def on_message_received(self, msg: object) -> None:
        pass

    def stop(self) -> None:
        pass


class CycleProbe:
    """``after_send`` wrapper: reads tracemalloc around the plant's cycle (which is excluded)."""

    def __init__(self, plant_cycle: Callable[[], None], n: int) -> None:
        self.plant_cycle = plant_cycle
        self.allocated = np.zeros(n, dtype=np.int64)
        self.retained = np.zeros(n, dtype=np.int64)
        self._start = np.zeros(1, dtype=np.int64)
        self.k = 0
        self.active = False

    def __call__(self) -> None:
        # the probe's own objects are made after the reading and gone before the next start is taken
        if self.active:
            cur, peak = tracemalloc.get_traced_memory()  # read before the result tuple exists
            k = self.k
            if k < len(self.allocated):
                start = int(self._start[0])
                self.allocated[k] = peak - start
                self.retained[k] = cur - start
                del start
            self.k = k + 1
            del cur, peak, k
        self.plant_cycle()
        if self.active:
            self._start[0] = tracemalloc.get_traced_memory()[0]  # stored in an array: no int kept alive
            tracemalloc.reset_peak()


def build_loop(protocol: str, controller: str, with_log: bool, robot_log: bool = False
               ) -> tuple[ControlLoop, CycleProbe, list]:
    cfg = load_config()
    cfg = replace(cfg, motors=replace(cfg.motors, protocol=protocol), loop=replace(cfg.loop, telemetry_rows=2000))
    if controller != "blf-dsc":
        # start on the reference (x1d(0) = 0, ẋ1d(0) = [0.2, 0.15, 0.05], CONTROL.md §5): the comparison
        # controllers then stay inside the bounds for the run instead of ending it in a safe stop
        cfg = replace(cfg, initial=replace(cfg.initial, x1=(0.0, 0.0, 0.0), x2=(0.2, 0.15, 0.05)))
    channel = f"alloc-test-{protocol}-{controller}-x"
    robot_bus = InProcessBus(channel, preserve_timestamps=True)
    plant_bus = InProcessBus(channel, preserve_timestamps=True)
    log = FrameLog(channel, _NullListener()) if with_log else None
    robot_writer = None
    if robot_log:  # the robot's own log (firmware_py/buslog.py): every frame sent and read, on the loop's bus
        robot_writer = RingWriter(_NullListener(), capacity=1 << 16)
        robot_bus = LoggedBus(robot_bus, robot_writer, stamp_sent=True)
    plant = PlantSimulator(cfg, plant_bus, protocol, lockstep=True)
    group = MotorGroup(robot_bus, get_protocol(protocol), wheel_configs(cfg))
    group.startup()
    plant.emulator.pump(0.0)
    plant.emulator.feedback_now(0.0)
    assert group.startup(timeout=1.0)
    c = cfg.constraints
    safety = SafetySupervisor(cfg.safety, c.kc1, c.kc2, c.tau_min, c.tau_max)
    assert safety.startup_check([True] * 3, [True] * 3) == []
    plant.emulator.feedback_now(0.0)
    probe = CycleProbe(plant.lockstep_cycle, MEASURED)
    loop = ControlLoop(cfg, make_controller(controller, cfg), group, make_estimator(cfg), safety, "lockstep",
                       after_send=probe)
    return loop, probe, [robot_bus, plant_bus, log, robot_writer]


def run_counted(loop: ControlLoop, probe: CycleProbe) -> None:
    cycles = 0

    def counting() -> None:  # switch the probe on after the warm-up
        nonlocal cycles
        cycles += 1
        if cycles == WARMUP:
            probe.active = True
            tracemalloc.reset_peak()
            probe._start[0] = tracemalloc.get_traced_memory()[0]

    inner = probe.plant_cycle

    def plant_cycle() -> None:
        counting()
        inner()

    probe.plant_cycle = plant_cycle
    tracemalloc.start()
    try:
        loop.run((WARMUP + MEASURED + 5) * loop.Ts)
    finally:
        tracemalloc.stop()
    assert probe.k >= MEASURED, probe.k


def describe(probe: CycleProbe) -> str:
    bad = np.flatnonzero((probe.allocated != 0) | (probe.retained != 0))
    return (f"{len(bad)} of {len(probe.allocated)} cycles allocated; first ones (cycle: allocated B, retained B): "
            + ", ".join(f"{k}: {probe.allocated[k]}, {probe.retained[k]}" for k in bad[:8]))


@pytest.mark.parametrize(("protocol", "controller"), [("odrive", "blf-dsc"), ("dji", "blf-dsc"),
                                                      ("odrive", "quadratic-dsc"), ("dji", "pd")])
def test_control_loop_cycle_allocates_nothing(protocol: str, controller: str) -> None:
    # ODrive with the in-process channel's frame log, DJI with the robot's log on its own bus
    loop, probe, closers = build_loop(protocol, controller, with_log=protocol == "odrive",
                                      robot_log=protocol == "dji")
    try:
        run_counted(loop, probe)
    finally:
        for c in closers:
            if c is not None:
                (c.close if isinstance(c, RingWriter) else c.shutdown)()
        if protocol == "dji":  # the robot's log really recorded the cycles (sent and read)
            assert closers[3].written >= 2 * MEASURED
    # every cycle after the warm-up: 0 bytes allocated (transiently or kept), i.e. 0 allocations
    assert np.count_nonzero(probe.allocated) == 0 and np.count_nonzero(probe.retained) == 0, describe(probe)
    assert loop.safety.stop_reason == "completed"  # the loop really ran its cycles (no early stop)


def test_probe_counts_one_small_allocation_per_cycle() -> None:
    # negative control: the same loop with a controller whose step makes one 3-element list per cycle
    loop, probe, closers = build_loop("odrive", "blf-dsc", with_log=False)
    step = loop.ctrl.step

    def leaky_step(t, x1, x2, dt=None):  # type: ignore[no-untyped-def]
        tmp = [x1[0], x1[1], x1[2]]  # a list: its item array is a heap block, freed at return
        return step(t, tmp, x2, dt)

    loop.ctrl.step = leaky_step  # type: ignore[method-assign]
    try:
        run_counted(loop, probe)
    finally:
        for c in closers:
            if c is not None:
                c.shutdown()
    # every measured cycle shows it (the item array: ≥ 24 B), and nothing is retained
    assert np.all(probe.allocated >= 24), describe(probe)
    assert np.count_nonzero(probe.retained) == 0, describe(probe)
