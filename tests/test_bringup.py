"""The bring-up (drivers/bringup.py and each protocol's steps) against the motor-driver emulators.

In process, on a python-can virtual bus, on the drives' simulated clock: one control period (1 ms) per
``wait()``, the emulator handling the frames and sending its cyclic ones (heartbeats at 10 Hz, encoder
estimates / DJI feedback at 1 kHz). The ODrive emulator behaves as fw-v0.5.6 does (tests/test_emulators.py):
an idle axis with its watchdog enabled latches WATCHDOG_TIMER_EXPIRED 0x800 — the state of a robot powered up
before its controller, and of the issue's reproduction.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import can
import pytest

from drivers import dji
from drivers import odrive as od
from drivers.bringup import BringUp
from drivers.motor_group import MotorGroup
from drivers.protocol import get_protocol
from drivers.wheel import WheelConfig
from hil.dji_emulator import DJIEmulator
from hil.odrive_emulator import ODriveEmulator

TS = 1e-3
ODRIVE = [WheelConfig(0), WheelConfig(1), WheelConfig(2)]
DJI = [WheelConfig(i, gear_ratio=19.2, torque_constant=0.0156) for i in (1, 2, 3)]


class StillPlant:
    def wheel_angles(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def wheel_speeds(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        pass


class EmulatorWait:
    """One simulated period per wait: the emulator handles what was sent and sends what is due."""

    simulated = True

    def __init__(self, group: MotorGroup, emu: object, t0: float = 0.0, on_wait=None) -> None:
        self.group, self.emu, self.t, self.on_wait = group, emu, t0, on_wait
        self.calls = 0

    def wait(self) -> None:
        self.t += TS
        self.calls += 1
        if self.on_wait is not None:
            self.on_wait(self)
        self.emu.pump(self.t)
        self.group.collect(time.monotonic())


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC, can.BusABC]]:
    """(robot, drives, recorder) ends of one fresh virtual channel."""
    ch = f"bringup-{uuid.uuid4().hex[:8]}-v"
    opened = [can.Bus(interface="virtual", channel=ch, ignore_config=True) for _ in range(3)]
    try:
        yield tuple(opened)  # type: ignore[misc]
    finally:
        for b in opened:
            b.shutdown()


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def _odrive_idle_with_expired_watchdog(bus: can.BusABC, emu_wheels=ODRIVE, **kw) -> ODriveEmulator:
    emu = ODriveEmulator(bus, StillPlant(), emu_wheels, encoder_rate_hz=1000.0, heartbeat_rate_hz=10.0,
                         watchdog_timeout_s=0.5, **kw)
    for k in range(700):  # powered up 0.7 s before the controller: the 0.5 s watchdog has bitten
        emu.tick(k * TS)
    return emu


def test_odrive_bring_up_clears_the_idle_watchdog_error_and_arms(buses) -> None:
    robot, drives, rec = buses
    emu = _odrive_idle_with_expired_watchdog(drives)
    assert emu.axis_error == [0x800] * 3 and emu.axis_state == [1, 1, 1]  # the starting point
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)
    _drain(rec)
    r = BringUp(group, EmulatorWait(group, emu, 0.699), TS, timeout_s=2.0).run()
    assert r.ok and r.armed and r.completed == ["presence", "clear errors", "closed loop", "watchdog"], r
    assert emu.axis_state == [8, 8, 8] and emu.axis_error == [0, 0, 0]
    assert emu.control_mode == [od.ControlMode.TORQUE_CONTROL] * 3
    # the frames, per axis, in bus order: Clear_Errors before the closed-loop request, a zero torque just
    # before it (the drive applies its last input torque on arming), and a zero torque every period after
    sent = [m for m in _drain(rec) if m.arbitration_id & 0x1F not in (od.HEARTBEAT, od.GET_ENCODER_ESTIMATES)]
    for n in (0, 1, 2):
        mine = [(m.arbitration_id & 0x1F, bytes(m.data)) for m in sent if m.arbitration_id >> 5 == n]
        clear = mine.index((od.CLEAR_ERRORS, b""))
        closed = mine.index((od.SET_AXIS_STATE, od.encode_set_axis_state(8)))
        assert clear < closed and mine[closed - 1] == (od.SET_INPUT_TORQUE, od.encode_input_torque(0.0))
        assert all(d == od.encode_input_torque(0.0) for c, d in mine if c == od.SET_INPUT_TORQUE)
        torques_after = [c for c, _ in mine[closed:] if c == od.SET_INPUT_TORQUE]
        # fed every period from the request to the end: ≥ one heartbeat period (100 ms = 100 periods)
        assert len(torques_after) >= 100, len(torques_after)


def test_a_missing_node_is_named_with_the_foreign_node_heard(buses) -> None:
    robot, drives, _ = buses
    # the third drive was given node id 5 instead of 2
    emu = _odrive_idle_with_expired_watchdog(drives, [WheelConfig(0), WheelConfig(1), WheelConfig(5)])
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)
    r = BringUp(group, EmulatorWait(group, emu, 0.699), TS, timeout_s=0.3).run()
    assert not r.ok and r.step == "presence" and not r.armed  # nothing armed: ODrive axes were left IDLE
    assert len(r.problems) == 2, r.problems
    assert r.problems[0].startswith("wheel 2 (node 2): no heartbeat and no encoder estimates")
    assert "axis.config.can.node_id = 2" in r.problems[0] and "terminated" in r.problems[0]
    assert "node id(s) 5 are on the bus" in r.problems[1]
    assert emu.axis_state == [1, 1, 1]  # presence failed before any closed-loop request


def test_a_node_in_error_is_named_with_its_error(buses) -> None:
    robot, drives, _ = buses
    emu = _odrive_idle_with_expired_watchdog(drives)
    emu.inject_error(1, od.AxisError.ENCODER_FAILED, persistent=True)  # its cause stays: Clear_Errors fails
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)
    r = BringUp(group, EmulatorWait(group, emu, 0.699), TS, timeout_s=0.5).run()
    assert not r.ok and r.step == "clear errors" and r.problems == [
        "wheel 1 (node 1): axis error 0x100 (ENCODER_FAILED) is still reported after Clear_Errors — its cause is "
        "still there: read the motor/encoder/controller errors with odrivetool (dump_errors(odrv0)) and fix it "
        "[bring-up step 'clear errors', 0.5 s]"
    ]


def test_a_drive_that_does_not_enter_closed_loop_is_named(buses) -> None:
    robot, drives, _ = buses
    emu = _odrive_idle_with_expired_watchdog(drives)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)

    def uncalibrated(w: EmulatorWait) -> None:  # node 2 refuses closed loop as an uncalibrated motor does
        if emu.axis_state[2] == od.AxisState.CLOSED_LOOP_CONTROL:
            emu.axis_state[2] = od.AxisState.IDLE
            emu.axis_error[2] |= od.AxisError.INVALID_STATE

    r = BringUp(group, EmulatorWait(group, emu, 0.699, on_wait=uncalibrated), TS, timeout_s=0.5).run()
    assert not r.ok and r.step == "closed loop" and r.armed  # armed: the stop sequence is owed
    assert len(r.problems) == 1 and r.problems[0].startswith(
        "wheel 2 (node 2): did not enter CLOSED_LOOP_CONTROL (heartbeat: IDLE, axis error 0x1 (INVALID_STATE))")
    assert "pre_calibrated" in r.problems[0]


def test_an_abort_ends_the_bring_up_and_reports_what_was_armed(buses) -> None:
    robot, drives, _ = buses
    emu = _odrive_idle_with_expired_watchdog(drives)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)
    w = EmulatorWait(group, emu, 0.699)
    r = BringUp(group, w, TS, timeout_s=2.0,
                abort=lambda: "SIGHUP" if emu.axis_state == [8, 8, 8] else "").run()
    assert not r.ok and r.aborted == "SIGHUP" and r.armed and r.step in ("closed loop", "watchdog")


def test_dji_bring_up_waits_for_every_feedback_id(buses) -> None:
    robot, drives, rec = buses
    emu = DJIEmulator(drives, StillPlant(), DJI, feedback_rate_hz=1000.0)
    group = MotorGroup(robot, get_protocol("dji"), DJI)
    r = BringUp(group, EmulatorWait(group, emu), TS, timeout_s=1.0).run()
    assert r.ok and r.armed and r.completed == ["presence"]  # a C620 applies every command: armed at once
    cmds = [m for m in _drain(rec) if m.arbitration_id == 0x200]
    assert cmds and all(dji.decode_command(m.data) == (0, 0, 0, 0) for m in cmds)  # zero current, fed


def test_dji_missing_esc_is_named_with_its_feedback_id(buses) -> None:
    robot, drives, _ = buses
    emu = DJIEmulator(drives, StillPlant(), [DJI[0], DJI[1], WheelConfig(4, torque_constant=0.0156)],
                      feedback_rate_hz=1000.0)
    group = MotorGroup(robot, get_protocol("dji"), DJI)
    r = BringUp(group, EmulatorWait(group, emu), TS, timeout_s=0.2).run()
    assert not r.ok and r.step == "presence"
    assert r.problems[0].startswith("wheel 2 (node 3): no feedback frame 0x203 — check: the ESC is powered")
    assert "its ESC id is 3" in r.problems[0]
    assert "node id(s) 4 are on the bus" in r.problems[1]


def test_retry_reaches_a_drive_that_lost_the_request(buses) -> None:
    robot, drives, _ = buses
    emu = _odrive_idle_with_expired_watchdog(drives)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE)
    lost = {"n": 0}
    handle = emu.handle

    def lossy(msg: can.Message, now: float) -> bool:  # node 1's first closed-loop request is lost
        if msg.arbitration_id == (1 << 5 | od.SET_AXIS_STATE) and not lost["n"]:
            lost["n"] += 1
            return False
        return handle(msg, now)

    emu.handle = lossy  # type: ignore[method-assign]
    r = BringUp(group, EmulatorWait(group, emu, 0.699), TS, timeout_s=2.0).run()
    assert r.ok and lost["n"] == 1 and emu.axis_state == [8, 8, 8]  # resent after retry_s (0.5 s)
