"""Motor-driver emulators: ODrive axis state machine, watchdog, cyclic rates, quantisation; DJI C620
angle wrap, rpm, current echo and timeout; the fault hook.

Expected numbers: ODrive enum values and the watchdog error 0x800 are the DBC's VAL_ tables (firmware 0.5.x);
frame counts follow from the configured rates; C620 values from the protocol in SYSTEM.md.
"""

from __future__ import annotations

import math
import statistics
import uuid
from collections.abc import Iterator

import can
import pytest

from drivers import dji
from drivers import odrive as od
from drivers.bus import open_bus
from drivers.wheel import WheelConfig
from hil.dji_emulator import DJIEmulator
from hil.emulator import EMULATORS, clone_message, emulator_class, get_emulator
from hil.odrive_emulator import ODriveEmulator

ODRIVE_WHEELS = [WheelConfig(0, 2.0, 1), WheelConfig(1, 5.0, -1), WheelConfig(2, 1.0, 1)]
KT = 0.02
DJI_WHEELS = [WheelConfig(1, 2.0, 1, KT), WheelConfig(2, 5.0, -1, KT), WheelConfig(3, 1.0, 1, KT)]


class FakePlant:
    def __init__(self) -> None:
        self.angles = [0.0, 0.0, 0.0]
        self.speeds = [0.0, 0.0, 0.0]
        self.torques: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def wheel_angles(self) -> list[float]:
        return self.angles

    def wheel_speeds(self) -> list[float]:
        return self.speeds

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        self.torques = (t0, t1, t2)


@pytest.fixture
def pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(emulator's bus, a probe bus that sees what the emulator sends)."""
    ch = f"emu-{uuid.uuid4().hex}"
    with open_bus("virtual", ch) as emu_bus, open_bus("virtual", ch) as probe:
        yield emu_bus, probe


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (m := bus.recv(0.0)) is not None:
        out.append(m)
    return out


def _cmd(node: int, cmd: int, data: bytes = b"") -> can.Message:
    return od.message(node, cmd, data)


def _closed_loop(emu: ODriveEmulator, now: float = 0.0) -> None:
    for n in (0, 1, 2):
        emu.handle(_cmd(n, od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(1, 1)), now)
        emu.handle(_cmd(n, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), now)


# --------------------------------------------------------------------------------------------------
# ODrive
# --------------------------------------------------------------------------------------------------


def test_odrive_torque_only_in_closed_loop_and_torque_mode(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    plant = FakePlant()
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0)
    emu.handle(_cmd(0, od.SET_INPUT_TORQUE, od.encode_input_torque(0.5)), 0.0)
    assert emu.axis_state[0] == od.AxisState.IDLE and plant.torques == (0.0, 0.0, 0.0)
    emu.handle(_cmd(0, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert emu.axis_state[0] == od.AxisState.CLOSED_LOOP_CONTROL
    emu.handle(_cmd(0, od.SET_INPUT_TORQUE, od.encode_input_torque(0.5)), 0.0)
    assert plant.torques == (0.0, 0.0, 0.0)  # still POSITION_CONTROL (power-on default): no torque emulated
    emu.handle(_cmd(0, od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(1, 1)), 0.0)
    assert plant.torques == (1.0, 0.0, 0.0)  # 0.5 N·m · gear 2 · dir +1
    emu.handle(_cmd(1, od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(1, 1)), 0.0)
    emu.handle(_cmd(1, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    emu.handle(_cmd(1, od.SET_INPUT_TORQUE, od.encode_input_torque(0.5)), 0.0)
    assert plant.torques == (1.0, -2.5, 0.0)  # 0.5 · gear 5 · dir −1
    emu.handle(_cmd(0, od.SET_AXIS_STATE, od.encode_set_axis_state(1)), 0.0)
    assert plant.torques == (0.0, -2.5, 0.0) and emu.axis_state[0] == od.AxisState.IDLE


def test_odrive_errors_latch_until_cleared(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0)
    emu.handle(_cmd(2, od.SET_AXIS_STATE, od.encode_set_axis_state(5)), 0.0)  # 5 is not an axis state
    assert emu.axis_error[2] == od.AxisError.INVALID_STATE == 0x1
    # the next request clears INVALID_STATE first (firmware 0.5.6 Axis::run_state_machine_loop: "auto-clear")
    emu.handle(_cmd(2, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert emu.axis_error[2] == 0 and emu.axis_state[2] == od.AxisState.CLOSED_LOOP_CONTROL
    emu.handle(_cmd(2, od.SET_INPUT_TORQUE, od.encode_input_torque(math.nan)), 0.0)
    assert emu.axis_error[2] == od.AxisError.MOTOR_FAILED and emu.axis_state[2] == od.AxisState.IDLE
    emu.handle(_cmd(2, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert emu.axis_state[2] == od.AxisState.IDLE  # an axis with a latched error does not enter closed loop
    emu.handle(_cmd(2, od.CLEAR_ERRORS), 0.0)
    assert emu.axis_error[2] == 0 and emu.axis_state[2] == od.AxisState.IDLE  # clearing keeps the state
    emu.handle(_cmd(2, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert emu.axis_state[2] == od.AxisState.CLOSED_LOOP_CONTROL


def test_odrive_ignores_other_nodes_and_unmodelled_commands(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0)
    assert not emu.handle(_cmd(7, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert not emu.handle(_cmd(0, 0x00D, bytes(8)), 0.0)  # Set_Input_Vel: not emulated
    assert not emu.handle(can.Message(arbitration_id=0x007, is_extended_id=True, data=bytes(8)), 0.0)
    assert emu.ignored == 3 and emu.rx == 3 and emu.axis_state == [1, 1, 1]


def test_odrive_cyclic_rates(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """1 s ticked every 1 ms: 1000 encoder batches at 1 kHz and 10 heartbeat batches at 10 Hz, × 3 axes."""
    bus, probe = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=1000.0, heartbeat_rate_hz=10.0)
    counts = {od.GET_ENCODER_ESTIMATES: 0, od.HEARTBEAT: 0}
    for k in range(1000):
        emu.tick(k * 1e-3)
        for m in _drain(probe):
            counts[m.arbitration_id & 0x1F] += 1
    assert counts == {od.GET_ENCODER_ESTIMATES: 3000, od.HEARTBEAT: 30}
    assert emu.tx == 3030


def test_odrive_heartbeat_content(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=10.0)
    _closed_loop(emu)
    emu.tick(0.0)
    hb = {m.arbitration_id >> 5: od.decode_heartbeat(m.data) for m in _drain(probe)}
    assert hb == {0: (0, 8, 0, 0, 0, 0), 1: (0, 8, 0, 0, 0, 0), 2: (0, 8, 0, 0, 0, 0)}


def test_odrive_watchdog(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    plant = FakePlant()
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, watchdog_timeout_s=0.1)
    _closed_loop(emu, 0.0)
    for n in (0, 1, 2):
        emu.handle(_cmd(n, od.SET_INPUT_TORQUE, od.encode_input_torque(0.25)), 0.05)
    emu.tick(0.15)  # 100 ms since the last command: not yet expired (> timeout trips)
    assert emu.axis_state == [8, 8, 8] and plant.torques == (0.5, -1.25, 0.25)
    emu.tick(0.1501)
    assert emu.axis_state == [1, 1, 1] and emu.axis_error == [0x800] * 3  # WATCHDOG_TIMER_EXPIRED
    assert plant.torques == (0.0, 0.0, 0.0)


def test_odrive_watchdog_fed_by_torque_only(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    emu = ODriveEmulator(
        bus,
        FakePlant(),
        ODRIVE_WHEELS,
        encoder_rate_hz=0,
        heartbeat_rate_hz=0,
        watchdog_timeout_s=0.1,
        watchdog_feed_any_frame=False,
    )
    _closed_loop(emu, 0.0)  # entering closed loop feeds it
    for n in (0, 1, 2):
        emu.handle(_cmd(n, od.CLEAR_ERRORS), 0.09)  # does not feed in this mode
    emu.tick(0.11)
    assert emu.axis_error == [0x800] * 3 and emu.axis_state == [1, 1, 1]
    # the default (firmware 0.5.x): any frame to the axis feeds it
    emu2 = ODriveEmulator(
        bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, watchdog_timeout_s=0.1
    )
    _closed_loop(emu2, 0.0)
    for n in (0, 1, 2):
        emu2.handle(_cmd(n, od.CLEAR_ERRORS), 0.09)
    emu2.tick(0.11)
    assert emu2.axis_error == [0, 0, 0] and emu2.axis_state == [8, 8, 8]


def test_odrive_encoder_quantisation_and_units(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    plant = FakePlant()
    tau = 2 * math.pi
    # wheel 0, gear 2: motor counts = angle/2π · 2 · 8192; 0.06103 rad → 159.03 counts → 159
    plant.angles = [tau * 1000.4 / 8192 / 2.0, -tau * 1000.6 / 8192 / 5.0, tau * 3.5001 / 8192]
    plant.speeds = [1.0, 1.0, -1.0]
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, cpr=8192)
    emu.feedback_now(0.0)
    enc = {m.arbitration_id >> 5: od.decode_encoder_estimates(m.data) for m in _drain(probe)}
    # positions: 1000.4 → 1000 counts; wheel 1 (dir −1): +1000.6 → 1001; 3.5001 → 4
    assert [enc[i][0] for i in range(3)] == [1000 / 8192, 1001 / 8192, 4 / 8192]
    # velocities [rev/s, motor]: 1 rad/s · 2 / 2π; 1 · 5 · −1 / 2π; −1 / 2π (as float32)
    assert [enc[i][1] for i in range(3)] == pytest.approx([2 / tau, -5 / tau, -1 / tau], rel=1.2e-7)


def test_odrive_noise_is_seeded_and_has_the_set_spread(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    emu = ODriveEmulator(
        bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, vel_noise_rev_s=0.01, seed=7
    )
    vel = []
    for k in range(700):
        emu.feedback_now(k * 1e-3)
        vel += [od.decode_encoder_estimates(m.data)[1] for m in _drain(probe)]
    assert len(vel) == 2100
    assert statistics.fmean(vel) == pytest.approx(0.0, abs=0.001)  # 3σ/√n ≈ 0.00065
    assert statistics.stdev(vel) == pytest.approx(0.01, rel=0.1)


def test_odrive_answers_rtr_encoder_request(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0)
    rtr = can.Message(
        arbitration_id=od.arbitration_id(1, od.GET_ENCODER_ESTIMATES), is_extended_id=False, is_remote_frame=True, dlc=8
    )
    assert emu.handle(rtr, 0.0)
    got = _drain(probe)
    assert [m.arbitration_id for m in got] == [0x029] and not got[0].is_remote_frame


def test_odrive_injected_error_disarms_and_latches(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    plant = FakePlant()
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=10.0)
    _closed_loop(emu)
    emu.handle(_cmd(1, od.SET_INPUT_TORQUE, od.encode_input_torque(0.1)), 0.0)
    assert plant.torques == pytest.approx((0.0, -0.5, 0.0))
    emu.inject_error(1, od.AxisError.ENCODER_FAILED)
    assert emu.axis_state == [8, 1, 8] and plant.torques == (0.0, 0.0, 0.0)
    emu.tick(0.0)
    hb = {m.arbitration_id >> 5: od.decode_heartbeat(m.data)[:2] for m in _drain(probe)}
    assert hb == {0: (0, 8), 1: (0x100, 1), 2: (0, 8)}  # ENCODER_FAILED = 0x100


def test_is_torque_command(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    o = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS)
    assert o.is_torque_command(_cmd(2, od.SET_INPUT_TORQUE, bytes(8)))
    assert not o.is_torque_command(_cmd(3, od.SET_INPUT_TORQUE, bytes(8)))  # node 3 is not ours
    assert not o.is_torque_command(_cmd(2, od.SET_AXIS_STATE, bytes(8)))
    d = DJIEmulator(bus, FakePlant(), DJI_WHEELS)
    assert d.is_torque_command(can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(8)))
    assert not d.is_torque_command(can.Message(arbitration_id=0x1FF, is_extended_id=False, data=bytes(8)))


# --------------------------------------------------------------------------------------------------
# fault hook
# --------------------------------------------------------------------------------------------------


def test_fault_hook_drop_delay_corrupt(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    seen: list[can.Message] = []

    def hook(msg: can.Message, now: float) -> list[tuple[float, can.Message]]:
        seen.append(msg)
        node = msg.arbitration_id >> 5
        if node == 0:
            return []  # drop
        if node == 1:
            return [(now + 0.005, msg)]  # delay 5 ms
        msg.data[0] ^= 0xFF  # corrupt (the hook owns this copy)
        return [(now, msg), (now, clone_message(msg))]  # and duplicate

    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0, frame_hook=hook)
    emu.feedback_now(1.0)
    now_frames = _drain(probe)
    assert [m.arbitration_id for m in now_frames] == [0x049, 0x049]
    assert now_frames[0].data[0] == 0xFF  # 0.0 rev encodes as 00 00 00 00; first byte flipped
    assert emu.pending == 1
    assert bytes(emu._enc_msgs[2].data[:4]) == bytes(4)  # the emulator's own buffer is untouched
    emu.tick(1.004)
    assert _drain(probe) == [] and emu.pending == 1
    emu.tick(1.005)
    assert [m.arbitration_id for m in _drain(probe)] == [0x029] and emu.pending == 0
    assert len(seen) == 3 and emu.tx == 3


# --------------------------------------------------------------------------------------------------
# DJI C620
# --------------------------------------------------------------------------------------------------


def test_dji_current_from_its_slot_and_timeout(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    plant = FakePlant()
    emu = DJIEmulator(bus, plant, DJI_WHEELS, feedback_rate_hz=0, command_timeout_s=0.1)
    cmd = can.Message(arbitration_id=0x200, is_extended_id=False, data=dji.encode_command(4096, -8192, 30000, 7))
    assert emu.handle(cmd, 0.0)
    assert emu.current_raw == [4096, -8192, 16384]  # 30000 clamped to the ±16384 full scale; slot 4 unused
    assert emu.currents_A == [5.0, -10.0, 20.0]
    # wheel torque = I · Kt · gear · dir: 5·0.02·2 = 0.2; −10·0.02·5·(−1) = 1.0; 20·0.02·1 = 0.4
    assert plant.torques == pytest.approx((0.2, 1.0, 0.4))
    emu.tick(0.1)
    assert emu.current_raw == [4096, -8192, 16384]  # 100 ms: still applied
    emu.tick(0.1001)
    assert emu.current_raw == [0, 0, 0] and plant.torques == (0.0, 0.0, 0.0)
    assert not emu.handle(can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(6)), 0.2)
    assert not emu.handle(can.Message(arbitration_id=0x1FF, is_extended_id=False, data=bytes(8)), 0.2)


def test_dji_ids_5_to_8_listen_to_0x1ff(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    wheels = [
        WheelConfig(5, torque_constant=KT),
        WheelConfig(8, torque_constant=KT),
        WheelConfig(1, torque_constant=KT),
    ]
    emu = DJIEmulator(bus, FakePlant(), wheels, feedback_rate_hz=0)
    emu.handle(can.Message(arbitration_id=0x1FF, is_extended_id=False, data=dji.encode_command(100, 0, 0, -200)), 0.0)
    emu.handle(can.Message(arbitration_id=0x200, is_extended_id=False, data=dji.encode_command(300, 0, 0, 0)), 0.0)
    assert emu.current_raw == [100, -200, 300]


def test_dji_feedback_angle_wrap_rpm_current(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    plant = FakePlant()
    tau = 2 * math.pi
    # motor revolutions: wheel 0 gear 2: 0.625·2 = 1.25 rev; wheel 1 gear 5 dir −1: 0.05·5·−1 = −0.25 rev;
    # wheel 2: 3.0 + 8191.5/8192 rev
    plant.angles = [tau * 0.625, tau * 0.05, tau * (3.0 + 8191.5 / 8192)]
    # rotor rpm = wheel rad/s · gear · dir · 60/2π: 10 → 190.99 → 191; 1 → −47.75 → −48; −0.01 → −0.095 → 0
    plant.speeds = [10.0, 1.0, -0.01]
    emu = DJIEmulator(bus, plant, DJI_WHEELS, feedback_rate_hz=0, temperature_C=37)
    emu.handle(can.Message(arbitration_id=0x200, is_extended_id=False, data=dji.encode_command(-5, 6, 7, 0)), 0.0)
    emu.feedback_now(0.0)
    fb = {m.arbitration_id: dji.decode_feedback(m.data) for m in _drain(probe)}
    assert fb == {
        0x201: (2048, 191, -5, 37),  # 1.25 rev → 0.25 · 8192
        0x202: (6144, -48, 6, 37),  # −0.25 rev wraps to 0.75 · 8192
        0x203: (8191, 0, 7, 37),
    }


def _dji_noise_frames(probe: can.BusABC, emu: DJIEmulator, n: int) -> list[tuple[int, int, int]]:
    out = []
    for k in range(n):
        emu.feedback_now(k * 1e-3)
        out += [(m.arbitration_id, *dji.decode_feedback(m.data)[:2]) for m in _drain(probe)]
    return out


def test_dji_noise_in_angle_counts_and_rev_s_seeded(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """hil.pos_noise_counts / hil.vel_noise reach the C620 frames: angle noise in its counts (8192/rotor rev), the
    speed noise given in rev/s and sent in rpm (×60), both before the quantisation; same seed, same frames."""
    bus, probe = pair
    plant = FakePlant()
    tau = 2 * math.pi
    # every rotor at 4096.5 counts (wheel 0 gear 2; wheel 1 gear 5 dir −1; wheel 2 gear 1)
    plant.angles = [tau * 0.5 * 4096.5 / 8192, -tau * 0.2 * 4096.5 / 8192, tau * 4096.5 / 8192]
    plant.speeds = [0.0, 0.0, 0.0]
    opts = {"feedback_rate_hz": 0, "pos_noise_counts": 3.0, "vel_noise_rev_s": 0.5, "seed": 11}
    emu = DJIEmulator(bus, plant, DJI_WHEELS, **opts)  # type: ignore[arg-type]
    fb = _dji_noise_frames(probe, emu, 700)
    assert len(fb) == 2100
    angle = [a for _, a, _ in fb]
    rpm = [r for _, _, r in fb]
    # floor(4096.5 + N(0, 3²)): mean 4096.0 (the floor takes 0.5 off), σ = √(3² + 1/12) = 3.014; 3σ/√n ≈ 0.2
    assert statistics.fmean(angle) == pytest.approx(4096.0, abs=0.25)
    assert statistics.stdev(angle) == pytest.approx(3.014, rel=0.1)
    # 0.5 rev/s = 30 rpm σ (rounded: √(30² + 1/12)); 3σ/√n ≈ 2 rpm
    assert statistics.fmean(rpm) == pytest.approx(0.0, abs=2.0)
    assert statistics.stdev(rpm) == pytest.approx(30.0, rel=0.1)
    # seeded: the same seed sends the same frames, another seed others
    assert _dji_noise_frames(probe, DJIEmulator(bus, plant, DJI_WHEELS, **opts), 700) == fb  # type: ignore[arg-type]
    other = DJIEmulator(bus, plant, DJI_WHEELS, **{**opts, "seed": 12})  # type: ignore[arg-type]
    assert _dji_noise_frames(probe, other, 700) != fb


def test_dji_emulator_takes_the_hil_noise_keys() -> None:
    from dataclasses import replace

    from firmware_py.config import load_config

    cfg = load_config()
    cfg = replace(cfg, hil=replace(cfg.hil, pos_noise_counts=0.7, vel_noise=0.003, seed=9))
    for lockstep in (True, False):
        o = DJIEmulator.config_options(cfg, lockstep)
        assert (o["pos_noise_counts"], o["vel_noise_rev_s"], o["seed"]) == (0.7, 0.003, 9)


def test_dji_cyclic_rate(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    emu = DJIEmulator(bus, FakePlant(), DJI_WHEELS, feedback_rate_hz=1000.0)
    n = 0
    for k in range(500):
        emu.tick(k * 1e-3)
        n += len(_drain(probe))
    assert n == 1500  # 500 ms at 1 kHz × 3 ESCs


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_wheel_torque_applied_never_exceeds_the_command(pair: tuple[can.BusABC, can.BusABC], protocol: str) -> None:
    """Motor group → codec → frame → emulated drive: the wheel torque the drive applies is never above the wheel
    torque commanded (the supervisor's limit holds on the bus). Up to the motor group's own double rounding
    (τ · 1/(gear·dir), then × gear·dir: 4 double ulps); rounding to nearest was 1.2e-4 over on DJI (a whole
    command step) and up to 3e-8 (½ float32 ulp) on ODrive."""
    import random

    from drivers.motor_group import MotorGroup
    from drivers.protocol import get_protocol

    bus, probe = pair
    plant = FakePlant()
    wheels = ODRIVE_WHEELS if protocol == "odrive" else [dji.m3508_wheel(1), dji.m3508_wheel(2, -1),
                                                          WheelConfig(3, 1.0, 1, KT)]
    if protocol == "odrive":
        emu: ODriveEmulator | DJIEmulator = ODriveEmulator(bus, plant, wheels, encoder_rate_hz=0, heartbeat_rate_hz=0)
        _closed_loop(emu)
    else:
        emu = DJIEmulator(bus, plant, wheels, feedback_rate_hz=0)
    group = MotorGroup(probe, get_protocol(protocol), wheels)
    rng = random.Random(3)
    cases = [(1.0, -1.0, 1.0), (-1.0, 1.0, -1.0), (0.1, 0.3, 0.7)]
    cases += [tuple(rng.uniform(-1.0, 1.0) for _ in range(3)) for _ in range(2000)]
    for tau in cases:
        group.send_torques(tau)
        for m in _drain(bus):
            emu.handle(m, 0.0)
        for asked, applied in zip(tau, plant.torques, strict=True):
            assert abs(applied) <= abs(asked) * (1.0 + 4 * 2.0**-53), (tau, plant.torques)
    if protocol == "dji":  # at the 1.0 N·m limit an M3508 wheel gets 2730 steps, 0.999756 N·m
        group.send_torques((1.0, 1.0, 1.0))
        for m in _drain(bus):
            emu.handle(m, 0.0)
        assert plant.torques[0] == pytest.approx(0.999756, abs=1e-6)


# --------------------------------------------------------------------------------------------------
# registry, wiring errors
# --------------------------------------------------------------------------------------------------


def test_registry_and_config_errors(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, _ = pair
    assert set(EMULATORS) == {"odrive", "dji"}
    assert emulator_class("odrive") is ODriveEmulator and emulator_class("dji") is DJIEmulator
    assert isinstance(get_emulator("dji", bus, FakePlant(), DJI_WHEELS), DJIEmulator)
    with pytest.raises(ValueError, match="no motor-driver emulator for protocol 'canopen'"):
        emulator_class("canopen")
    with pytest.raises(ValueError, match="3 wheels"):
        ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS[:2])
    with pytest.raises(ValueError, match="torque_constant"):
        DJIEmulator(bus, FakePlant(), [WheelConfig(1), WheelConfig(2), WheelConfig(3)])


def test_odrive_periodic_heartbeats_are_bus_tasks_that_follow_the_axis_state(
    pair: tuple[can.BusABC, can.BusABC],
) -> None:
    """periodic_heartbeat=True: the heartbeats are the bus's periodic tasks (the kernel's BCM on socketcan, a
    python-can thread here), started on the first tick and rewritten on state changes; tick() sends none."""
    import time

    emu_bus, probe = pair
    emu = ODriveEmulator(emu_bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0.0, heartbeat_rate_hz=50.0,
                         periodic_heartbeat=True)
    emu.tick(0.0)
    time.sleep(0.3)  # no tick meanwhile: every heartbeat now comes from the periodic tasks
    hb = [m for m in _drain(probe) if m.arbitration_id & 0x1F == od.HEARTBEAT]
    assert len({m.arbitration_id >> 5 for m in hb}) == 3
    assert len(hb) >= 3 * 5  # 50 Hz for 0.3 s: ~15 per axis; loose
    assert {od.decode_heartbeat(m.data)[1] for m in hb} == {od.AxisState.IDLE}
    _closed_loop(emu)
    emu.tick(0.01)  # the tick rewrites the tasks' data, it does not send a heartbeat itself
    time.sleep(0.2)
    _drain(probe)
    time.sleep(0.2)
    hb = [m for m in _drain(probe) if m.arbitration_id & 0x1F == od.HEARTBEAT]
    assert hb and {od.decode_heartbeat(m.data)[1] for m in hb} == {od.AxisState.CLOSED_LOOP_CONTROL}
    emu_bus.stop_all_periodic_tasks()
    with pytest.raises(ValueError):
        ODriveEmulator(emu_bus, FakePlant(), ODRIVE_WHEELS, periodic_heartbeat=True, frame_hook=lambda m, t: [(t, m)])


# --------------------------------------------------------------------------------------------------
# ODrive firmware fidelity (fw-v0.5.6: Axis::watchdog_check, CANSimple::do_command, Controller::reset)
# --------------------------------------------------------------------------------------------------


def test_odrive_idle_axis_with_watchdog_latches_0x800_and_clear_errors_clears_it(
    pair: tuple[can.BusABC, can.BusABC],
) -> None:
    """An idle ODrive with its watchdog enabled latches WATCHDOG_TIMER_EXPIRED (ODrive::control_loop_cb calls
    watchdog_check for every axis, whatever its state); Clear_Errors clears it and, like every CANSimple frame
    to the axis, feeds the watchdog first (do_command: axis.watchdog_feed()), so it does not latch again."""
    bus, probe = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=10.0,
                         watchdog_timeout_s=0.5)
    emu.tick(0.0)  # power-on: the watchdog starts full
    _drain(probe)
    emu.tick(0.6)  # 0.6 s without a frame > 0.5 s
    hb = {m.arbitration_id >> 5: od.decode_heartbeat(m.data)[:2] for m in _drain(probe)}
    assert hb == {0: (0x800, 1), 1: (0x800, 1), 2: (0x800, 1)}  # IDLE with WATCHDOG_TIMER_EXPIRED
    emu.handle(_cmd(0, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.61)
    assert emu.axis_state[0] == od.AxisState.IDLE  # the latched error keeps it out of closed loop
    emu.handle(_cmd(0, od.CLEAR_ERRORS), 0.62)
    emu.tick(0.63)
    assert emu.axis_error == [0, 0x800, 0x800]  # cleared on node 0 only, and not re-latched (fed by the frame)
    emu.handle(_cmd(0, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.64)
    assert emu.axis_state[0] == od.AxisState.CLOSED_LOOP_CONTROL
    emu.tick(0.64 + 0.49)
    assert emu.axis_state[0] == od.AxisState.CLOSED_LOOP_CONTROL  # fed 0.49 s ago: still armed
    emu.tick(0.64 + 0.51)
    assert emu.axis_state[0] == od.AxisState.IDLE and emu.axis_error[0] == 0x800  # starved: bites again


def test_odrive_keeps_its_input_torque_across_idle(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """Controller::input_torque_ survives IDLE → CLOSED_LOOP (Motor::arm → Controller::reset zeroes the torque
    setpoint, not the input): a drive armed after a torque command applies it at once. The bring-up therefore
    sends zero torque before it requests closed loop."""
    bus, _ = pair
    plant = FakePlant()
    emu = ODriveEmulator(bus, plant, ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0)
    emu.handle(_cmd(0, od.SET_CONTROLLER_MODE, od.encode_set_controller_mode(1, 1)), 0.0)
    emu.handle(_cmd(0, od.SET_INPUT_TORQUE, od.encode_input_torque(0.25)), 0.0)
    assert plant.torques == (0.0, 0.0, 0.0)  # IDLE: nothing applied
    emu.handle(_cmd(0, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.0)
    assert plant.torques == (0.5, 0.0, 0.0)  # 0.25 N·m · gear 2, applied on arming


def test_odrive_persistent_fault_comes_back_after_clear_errors(pair: tuple[can.BusABC, can.BusABC]) -> None:
    bus, probe = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=10.0)
    emu.inject_error(1, od.AxisError.ENCODER_FAILED, persistent=True)
    emu.handle(_cmd(1, od.CLEAR_ERRORS), 0.0)
    assert emu.axis_error[1] == 0  # cleared for a moment …
    emu.tick(0.001)
    assert emu.axis_error[1] == 0x100  # … and set again by the next check: the cause is still there
    hb = {m.arbitration_id >> 5: od.decode_heartbeat(m.data)[:2] for m in _drain(probe)}
    assert hb[1] == (0x100, 1)  # no heartbeat ever shows it cleared
    emu.handle(_cmd(1, od.SET_AXIS_STATE, od.encode_set_axis_state(8)), 0.002)
    assert emu.axis_state[1] == od.AxisState.IDLE


def test_odrive_does_not_hear_its_own_frames(pair: tuple[can.BusABC, can.BusABC]) -> None:
    """A drive's own heartbeat or encoder estimates coming back (the kernel's broadcast manager loops the
    periodic heartbeats back to the plant's raw socket on vcan) must not feed its watchdog: an idle ODrive
    with the watchdog enabled latches 0x800 whatever it sends itself (fw-v0.5.6: a CAN controller does not
    receive its own frames)."""
    bus, _ = pair
    emu = ODriveEmulator(bus, FakePlant(), ODRIVE_WHEELS, encoder_rate_hz=0, heartbeat_rate_hz=0,
                         watchdog_timeout_s=0.5)
    emu.tick(0.0)
    own = [od.message(n, od.HEARTBEAT, od.encode_heartbeat(0, 1)) for n in (0, 1, 2)]
    own += [od.message(n, od.GET_ENCODER_ESTIMATES, od.encode_encoder_estimates(0.0, 0.0)) for n in (0, 1, 2)]
    for k in range(1, 7):  # every 100 ms for 0.6 s
        for m in own:
            assert not emu.handle(m, 0.1 * k)
        emu.tick(0.1 * k)
    assert emu.axis_error == [0x800] * 3
    rtr = can.Message(arbitration_id=0 << 5 | od.GET_ENCODER_ESTIMATES, is_extended_id=False, is_remote_frame=True)
    assert emu.handle(rtr, 0.61)  # a request for estimates is the master's: it is answered (and feeds)
