"""The start-up handshake with a lockstep plant in another process (hil/runner.py, drivers.bringup.LockstepWait).

The plant answers every cycle's worth of torque frames with one feedback per wheel and announces its power-on
with one such feedback unasked. A command sent before that announcement was either lost or answered after it:
one answer more in flight than the controller could know of, and the loop's cycle 1 read the plant standing
still instead of its answer to cycle 0 (``test_vcan_hil``'s DJI case stopped on a barrier at t = 0.001 s in
some runs under UML). These tests step the plant by hand: the pairing does not depend on timing.
"""

from __future__ import annotations

import uuid
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.bringup import LockstepWait
from firmware_py.config import load_config
from firmware_py.drives import make_motor_group
from hil.inproc_bus import InProcessBus
from hil.plant_sim import PlantSimulator

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"


@pytest.fixture(params=["dji", "odrive"])
def rig(request):
    cfg = load_config(PAPER_YAML)
    cfg = replace(cfg, motors=replace(cfg.motors, protocol=request.param),
                  loop=replace(cfg.loop, clock="lockstep"))
    channel = f"handshake-{uuid.uuid4().hex[:8]}-v"
    ctrl_bus, plant_bus = InProcessBus(channel), InProcessBus(channel)
    group = make_motor_group(cfg, ctrl_bus, realtime_stamps=False)
    plant = PlantSimulator(cfg, plant_bus, request.param, lockstep=True)
    yield group, plant, plant_bus
    ctrl_bus.shutdown()
    plant_bus.shutdown()


def _serve_one_cycle(plant: PlantSimulator, bus: InProcessBus, per_cycle: int, t: float) -> None:
    """What ``lockstep_serve`` does for one cycle: read a cycle's torque frames (queued already), answer."""
    em = plant.emulator
    got = 0
    while got < per_cycle:
        msg = bus.recv(0.0)
        assert msg is not None, "fewer torque frames queued than a cycle's"
        if em.handle(msg, t) and em.is_torque_command(msg):
            got += 1
    em.tick(t)
    em.feedback_now(t)


def test_power_on_sends_nothing_and_reads_the_announcement(rig):
    group, plant, bus = rig
    wait = LockstepWait(group, 0.02)
    assert not wait.power_on(0.02)  # the plant has not announced itself yet
    assert bus.recv(0.0) is None  # and nothing was sent meanwhile: no command can be queued before it serves
    plant.emulator.tick(0.0)
    plant.emulator.feedback_now(0.0)  # lockstep_serve's power-on feedback
    assert wait.power_on(1.0) and wait.outstanding() == 0
    assert bus.recv(0.0) is None


def test_every_commanded_cycle_is_answered_before_the_loop_starts(rig):
    group, plant, bus = rig
    wait = LockstepWait(group, 0.02, settle_s=0.05)
    plant.emulator.feedback_now(0.0)
    assert wait.power_on(1.0)
    n = len(group.protocol.cycle_frames()[0])  # torque frames per cycle (DJI 1, ODrive 3)
    zeros = (0.0, 0.0, 0.0)
    # a bring-up period whose answer comes in time
    group.send_torques(zeros)
    assert wait.outstanding() == 1
    _serve_one_cycle(plant, bus, n, 0.001)
    wait.wait()
    assert wait.outstanding() == 0
    # a period whose answer is late: the bring-up commands the next one before it came
    group.send_torques(zeros)
    wait.wait()  # times out
    group.send_torques(zeros)
    assert wait.outstanding() == 2
    _serve_one_cycle(plant, bus, n, 0.002)  # the late answer …
    wait.wait()  # … read here: the step may be done, the second command's answer is still to come
    assert wait.outstanding() == 1
    _serve_one_cycle(plant, bus, n, 0.003)  # the answer the old wait would have left for the loop's cycle 1
    wait.finish()  # what Runtime.run calls before the loop's first cycle: nothing left in flight
    assert wait.outstanding() == 0
    # a bring-up step's own torque frames (ODrive sends zero torques with its steps) count as well
    for msg in group.protocol.torque_messages([0.0, 0.0, 0.0]):
        group.send_reliably(msg)
    assert wait.outstanding() == 1
    _serve_one_cycle(plant, bus, n, 0.004)
    wait.finish()
    assert wait.outstanding() == 0
    assert bus.recv(0.0) is None  # every torque frame was a cycle's


def test_without_power_on_nothing_is_counted(rig):
    group, _plant, _bus = rig
    wait = LockstepWait(group, 0.02)
    group.send_torques((0.0, 0.0, 0.0))
    assert wait.outstanding() == 0
    wait.finish()  # returns at once
