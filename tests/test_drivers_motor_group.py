"""MotorGroup against the emulators on a python-can virtual bus, and open_bus error messages.

Wheel set-up used throughout (chosen so that every conversion is visible in the numbers):
wheel 0: gear 2, direction +1; wheel 1: gear 5, direction −1; wheel 2: gear 1, direction +1.
wheel torque = motor torque · gear · direction, wheel speed = motor speed / gear · direction (SYSTEM.md).
"""

from __future__ import annotations

import math
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest

from drivers import dji
from drivers import odrive as od
from drivers.bus import BusOpenError, open_bus
from drivers.motor_group import MotorGroup, bus_filters_in_kernel
from drivers.protocol import REJECT_DLC, REJECT_NODE, REJECT_UNKNOWN_ID, get_protocol
from drivers.wheel import WheelConfig
from hil.emulator import get_emulator

GEARS = (2.0, 5.0, 1.0)
DIRS = (1, -1, 1)
ODRIVE_WHEELS = [WheelConfig(n, g, d) for n, g, d in zip((0, 1, 2), GEARS, DIRS, strict=True)]
KT = 0.02
DJI_WHEELS = [WheelConfig(n, g, d, KT) for n, g, d in zip((1, 2, 3), GEARS, DIRS, strict=True)]
#: float32 carries 24 bits: relative error of a round trip through one float32 ≤ 2⁻²⁴ ≈ 6e-8
F32_REL = 1.2e-7


class FakePlant:
    """Wheel angles and speeds set by the test; records the torques the emulator sets."""

    def __init__(self) -> None:
        self.angles = [0.1, 0.2, -0.3]
        self.speeds = [1.0, -2.0, 0.5]
        self.torques: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.calls = 0

    def wheel_angles(self) -> list[float]:
        return self.angles

    def wheel_speeds(self) -> list[float]:
        return self.speeds

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        self.torques = (t0, t1, t2)
        self.calls += 1


@pytest.fixture
def channel() -> str:
    return f"test-{uuid.uuid4().hex}"


@pytest.fixture
def buses(channel: str) -> Iterator[tuple[can.BusABC, can.BusABC, can.BusABC]]:
    """(robot side, plant side, a third node on the same bus for foreign frames)."""
    with (
        open_bus("virtual", channel) as robot,
        open_bus("virtual", channel) as plant,
        open_bus("virtual", channel) as other,
    ):
        yield robot, plant, other


def _deadline(s: float = 0.2) -> float:
    return time.monotonic() + s


# --------------------------------------------------------------------------------------------------
# ODrive
# --------------------------------------------------------------------------------------------------


def test_odrive_startup_torques_feedback(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, _ = buses
    plant = FakePlant()
    emu = get_emulator("odrive", plant_bus, plant, ODRIVE_WHEELS)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS)
    assert not group.kernel_filters  # virtual filters in software: foreign frames must stay countable

    assert emu.axis_state == [1, 1, 1] and emu.control_mode == [3, 3, 3]  # power-on: IDLE, POSITION_CONTROL
    group.startup()
    emu.pump(0.0)  # handles the 12 start-up frames, then sends encoder estimates + heartbeats
    assert emu.axis_state == [8, 8, 8] and emu.control_mode == [1, 1, 1] and emu.input_mode == [1, 1, 1]
    assert group.collect(_deadline())
    assert group.ready() and group.feedback.axis_state.tolist() == [8, 8, 8]

    group.send_torques([0.3, -0.6, 1.2])
    emu.pump(0.001)
    # on the wire (motor side): 0.3/2 = 0.15, −0.6/(5·−1) = 0.12, 1.2/1 = 1.2 N·m
    assert emu.motor_torques == pytest.approx([0.15, 0.12, 1.2], rel=F32_REL)
    assert plant.torques == pytest.approx((0.3, -0.6, 1.2), rel=F32_REL)

    assert group.collect(_deadline())
    # speeds: motor rev/s = wheel · gear · dir / 2π as float32, back to the wheel side
    assert group.speed.tolist() == pytest.approx([1.0, -2.0, 0.5], rel=F32_REL)
    # angles: quantised to 8192 counts per motor rev → |error| ≤ 0.5 count = 2π/16384/gear rad at the wheel
    for i, (g, a) in enumerate(zip(GEARS, plant.angles, strict=True)):
        assert abs(group.angle[i] - a) <= 2 * math.pi / 16384 / g + 1e-9
    assert math.isnan(group.feedback.torque[0])  # ODrive reports no torque in these frames
    assert group.rejected == 0 and group.dropped == 0
    assert group.tx == 12 + 3 and group.rx == 3 * 2 + 3  # 2 encoder batches + 1 heartbeat batch
    assert group.feedback.rx_time[0] <= time.monotonic()


def test_odrive_watchdog_trips_when_commands_stop(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, _ = buses
    plant = FakePlant()
    emu = get_emulator("odrive", plant_bus, plant, ODRIVE_WHEELS, watchdog_timeout_s=0.05, heartbeat_rate_hz=100)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS)
    group.startup()
    t = 0.0
    for _ in range(10):  # 10 cycles of 10 ms with commands: stays in closed loop
        group.send_torques([0.2, 0.2, 0.2])
        emu.pump(t)
        group.collect(_deadline(0.05))
        t += 0.01
    assert group.ready() and plant.torques == pytest.approx((0.2, 0.2, 0.2), rel=F32_REL)
    for _ in range(10):  # 100 ms without commands > 50 ms watchdog
        emu.pump(t)
        group.collect(_deadline(0.05))
        t += 0.01
    assert emu.axis_state == [1, 1, 1]
    assert group.feedback.axis_error.tolist() == [0x800] * 3  # AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert group.feedback.axis_state.tolist() == [1, 1, 1] and not group.ready()
    assert plant.torques == (0.0, 0.0, 0.0)
    # recovering takes the start-up sequence again (Clear_Errors first)
    group.startup()
    emu.pump(t)
    group.collect(_deadline(0.05))
    assert group.ready()


def test_foreign_and_wrong_node_frames_are_rejected_and_counted(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, other = buses
    emu = get_emulator("odrive", plant_bus, FakePlant(), ODRIVE_WHEELS)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS)
    other.send(can.Message(arbitration_id=od.arbitration_id(5, od.HEARTBEAT), is_extended_id=False, data=bytes(8)))
    other.send(
        can.Message(arbitration_id=od.arbitration_id(6, od.GET_ENCODER_ESTIMATES), is_extended_id=False, data=bytes(8))
    )
    other.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))  # node 9, cmd 3
    other.send(
        can.Message(arbitration_id=od.arbitration_id(1, od.GET_ENCODER_ESTIMATES), is_extended_id=False, data=bytes(4))
    )
    emu.pump(0.0)
    assert group.collect(_deadline())
    assert group.rejected == 4 and group.rx == 4 + 6
    assert group.reject_counts[-REJECT_NODE] == 2
    assert group.reject_counts[-REJECT_UNKNOWN_ID] == 1
    assert group.reject_counts[-REJECT_DLC] == 1


def test_collect_respects_deadline_when_a_wheel_is_silent(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, _ = buses
    silent = od.arbitration_id(1, od.GET_ENCODER_ESTIMATES)

    def drop_wheel_1(msg: can.Message, now: float) -> list[tuple[float, can.Message]]:
        return [] if msg.arbitration_id == silent else [(now, msg)]

    emu = get_emulator("odrive", plant_bus, FakePlant(), ODRIVE_WHEELS, frame_hook=drop_wheel_1)
    group = MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS)
    emu.pump(0.0)
    start = time.monotonic()
    assert not group.collect(start + 0.03)
    elapsed = time.monotonic() - start
    assert 0.03 <= elapsed < 0.5
    assert group.feedback.fresh.tolist() == [True, False, True]


def test_send_failures_counted_as_dropped() -> None:
    class FullBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="full")

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            raise can.CanOperationError("Transmit buffer full")

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return None, False

    bus = FullBus()
    group = MotorGroup(bus, get_protocol("odrive"), ODRIVE_WHEELS)
    assert group.send_torques([1.0, 1.0, 1.0]) == 0
    assert group.dropped == 3 and group.tx == 0
    bus.shutdown()


def test_kernel_filters_installed_where_the_bus_filters() -> None:
    class KernelFilteringBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="k")
            self.applied: object = None

        def _apply_filters(self, filters: object) -> None:
            self.applied = filters

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            pass

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return None, True

    bus = KernelFilteringBus()
    assert bus_filters_in_kernel(bus)
    group = MotorGroup(bus, get_protocol("odrive"), ODRIVE_WHEELS)
    assert group.kernel_filters
    assert sorted(f["can_id"] for f in bus.applied) == [0x001, 0x009, 0x021, 0x029, 0x041, 0x049]  # type: ignore[attr-defined]
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in bus.applied)  # type: ignore[attr-defined]
    bus.shutdown()


def test_context_manager_stops_on_error(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, _ = buses
    plant = FakePlant()
    emu = get_emulator("odrive", plant_bus, plant, ODRIVE_WHEELS)
    with pytest.raises(RuntimeError, match="boom"), MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS) as g:
        g.startup()
        g.send_torques([0.5, 0.5, 0.5])
        emu.pump(0.0)
        assert plant.torques != (0.0, 0.0, 0.0)
        raise RuntimeError("boom")
    emu.pump(0.01)
    assert emu.axis_state == [1, 1, 1] and plant.torques == (0.0, 0.0, 0.0)


# --------------------------------------------------------------------------------------------------
# DJI (same group code, other protocol)
# --------------------------------------------------------------------------------------------------


def test_dji_torques_and_feedback(buses: tuple[can.BusABC, ...]) -> None:
    robot, plant_bus, _ = buses
    plant = FakePlant()
    plant.speeds = [10.0, -20.0, 30.0]  # rad/s at the wheel
    emu = get_emulator("dji", plant_bus, plant, DJI_WHEELS)
    group = MotorGroup(robot, get_protocol("dji"), DJI_WHEELS)
    group.startup()
    emu.pump(0.0)
    assert group.collect(_deadline()) and group.ready()
    group.send_torques([0.2, 1.0, -0.1])
    emu.pump(0.001)
    # motor torque 0.2/2 = 0.1 N·m → 5 A → 4096; 1.0/(5·−1) = −0.2 → −10 A → −8192; −0.1 → −5 A → −4096
    assert emu.current_raw == [4096, -8192, -4096]
    assert plant.torques == pytest.approx((0.2, 1.0, -0.1))
    assert group.collect(_deadline())
    # rotor rpm = wheel · gear · dir · 60/2π, rounded: 190.99 → 191, 954.93 → 955, 286.48 → 286
    rpm = [191, 955, 286]
    expected = [r * 2 * math.pi / 60 / g * d for r, g, d in zip(rpm, GEARS, DIRS, strict=True)]
    assert group.speed.tolist() == pytest.approx(expected)
    # the current echo, back to wheel torque
    assert group.feedback.torque.tolist() == pytest.approx([0.2, 1.0, -0.1])
    assert group.feedback.temperature.tolist() == [30.0, 30.0, 30.0]


# --------------------------------------------------------------------------------------------------
# open_bus
# --------------------------------------------------------------------------------------------------


def test_open_virtual_and_refuse_rx_queue_size(channel: str) -> None:
    with open_bus("virtual", channel, bitrate=1_000_000) as a, open_bus("virtual", channel) as b:
        a.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"\x01"))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x10
    with pytest.raises(BusOpenError, match="rx_queue_size"):
        open_bus("virtual", channel, rx_queue_size=10)


def test_open_unknown_interface() -> None:
    with pytest.raises(BusOpenError, match="unknown CAN interface 'vcan'"):
        open_bus("vcan", "vcan0")


def test_socketcan_missing_interface_says_what_to_do() -> None:
    with pytest.raises(BusOpenError) as e:
        open_bus("socketcan", "vcan9")
    msg = str(e.value)
    if "errno 97" in msg:  # this kernel has no AF_CAN at all
        assert "vcan-uml-run" in msg and "virtual" in msg
    else:
        assert msg == (
            "vcan9 not found: run `sudo modprobe vcan && sudo ip link add dev vcan9 type vcan "
            "&& sudo ip link set up vcan9`"
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_socketcand_unreachable_fails_fast() -> None:
    port = _free_port()
    start = time.monotonic()
    with pytest.raises(BusOpenError, match=f"socketcand hub not reachable at 127.0.0.1:{port}"):
        open_bus("socketcand", "can0", host="127.0.0.1", port=port)
    assert time.monotonic() - start < 3.0  # python-can alone would retry for 10 s


def test_socketcand_hub_refusing_channel() -> None:
    """A minimal socketcand server that knows no channel: '< error could not open bus >'."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    port = server.getsockname()[1]

    def serve() -> None:
        for _ in range(2):  # the reachability probe, then python-can's connection
            conn, _ = server.accept()
            with conn:
                conn.sendall(b"< hi >")
                conn.settimeout(1.0)
                try:
                    if conn.recv(256):
                        conn.sendall(b"< error could not open bus >")
                except OSError:
                    pass

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with pytest.raises(BusOpenError, match="refused channel 'nosuch'"):
            open_bus("socketcand", "nosuch", host="127.0.0.1", port=port)
    finally:
        thread.join(3.0)
        server.close()


def test_socketcand_against_the_hub() -> None:
    hub_mod = pytest.importorskip("hil.socketcand_hub")
    with (
        hub_mod.SocketcandHub() as hub,
        open_bus("socketcand", "can0", host=hub.host, port=hub.port) as a,
        open_bus("socketcand", "can0", host=hub.host, port=hub.port) as b,
    ):
        time.sleep(0.1)  # the hub holds frames for a newly joined client for join_delay_s
        a.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=dji.encode_feedback(1, 2, 3, 4)))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x201 and bytes(got.data) == dji.encode_feedback(1, 2, 3, 4)


@pytest.mark.vcan
def test_group_on_kernel_vcan0() -> None:
    """Kernel SocketCAN: filters go to the kernel, so foreign frames never reach the decoder."""
    try:
        robot = open_bus("socketcan", "vcan0")
    except BusOpenError as e:
        pytest.skip(f"no vcan0 here: {e}")
    with robot, open_bus("socketcan", "vcan0") as plant_bus, open_bus("socketcan", "vcan0") as other:
        plant = FakePlant()
        emu = get_emulator("odrive", plant_bus, plant, ODRIVE_WHEELS)
        group = MotorGroup(robot, get_protocol("odrive"), ODRIVE_WHEELS)
        assert group.kernel_filters
        group.startup()
        time.sleep(0.05)
        emu.pump(0.0)
        other.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)))
        assert group.collect(_deadline(1.0)) and group.ready()
        group.send_torques([0.3, -0.6, 1.2])
        time.sleep(0.05)
        emu.pump(0.001)
        assert plant.torques == pytest.approx((0.3, -0.6, 1.2), rel=F32_REL)
        assert group.collect(_deadline(1.0))
        assert group.speed.tolist() == pytest.approx([1.0, -2.0, 0.5], rel=F32_REL)
        assert group.rejected == 0  # 0x123 was dropped by the kernel filter
