"""DJI C620/M3508 codec: byte layout, scale and clamping, 13-bit angle unwrapping, rejects.

Numbers come from the RoboMaster C620 protocol as SYSTEM.md states it: command 0x200 = 4 × int16
big-endian current, ±16384 ↔ ±20 A; feedback 0x200 + id = angle u16 0..8191, rpm i16, current i16, temp u8.
"""

from __future__ import annotations

import math
import tracemalloc

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import dji
from drivers.protocol import (
    REJECT_DLC,
    REJECT_FRAME_TYPE,
    REJECT_NODE,
    REJECT_UNKNOWN_ID,
    REJECT_VALUE,
    ProtocolConfigError,
    get_protocol,
)
from drivers.wheel import WheelConfig, WheelFeedback

KT = 0.02  # N·m/A at the rotor: 0.1 N·m ↔ 5 A ↔ 4096 raw, easy to check by hand


def _protocol(ids: tuple[int, int, int] = (1, 2, 3), **options: object) -> dji.DJIProtocol:
    p = get_protocol("dji", **options)
    assert isinstance(p, dji.DJIProtocol)
    p.configure([WheelConfig(i, torque_constant=KT) for i in ids])
    return p


def _feedback(esc_id: int, angle: int, rpm: int, current: int = 0, temp: int = 30, t: float = 0.0) -> can.Message:
    return can.Message(
        arbitration_id=0x200 + esc_id,
        is_extended_id=False,
        data=dji.encode_feedback(angle, rpm, current, temp),
        timestamp=t,
    )


def test_byte_layout_big_endian() -> None:
    assert dji.encode_command(1, -1, 16384, -16384) == bytes.fromhex("0001ffff4000c000")
    assert dji.decode_command(bytes.fromhex("0001ffff4000c000")) == (1, -1, 16384, -16384)
    assert dji.encode_feedback(8191, -100, 1000, 45) == bytes.fromhex("1fffff9c03e82d00")
    assert dji.decode_feedback(bytes.fromhex("1fffff9c03e82d00")) == (8191, -100, 1000, 45)


@settings(max_examples=300, deadline=None)
@given(c=st.tuples(*[st.integers(-32768, 32767)] * 4))
def test_command_round_trip(c: tuple[int, int, int, int]) -> None:
    assert dji.decode_command(dji.encode_command(*c)) == c


@settings(max_examples=300, deadline=None)
@given(
    angle=st.integers(0, 8191), rpm=st.integers(-32768, 32767), cur=st.integers(-32768, 32767), temp=st.integers(0, 255)
)
def test_feedback_round_trip(angle: int, rpm: int, cur: int, temp: int) -> None:
    assert dji.decode_feedback(dji.encode_feedback(angle, rpm, cur, temp)) == (angle, rpm, cur, temp)


def test_current_scale_and_limits() -> None:
    assert dji.current_to_raw(20.0) == 16384
    assert dji.current_to_raw(-10.0) == -8192
    assert dji.current_to_raw(25.0) == 16384 and dji.current_to_raw(-1e9) == -16384  # clamped
    assert dji.current_to_raw(1e-4) == 0  # 1e-4 A = 0.08 raw → 0
    assert dji.current_to_raw(math.nan) == 0 and dji.current_to_raw(math.inf) == 0
    assert dji.raw_to_current(16384) == 20.0 and dji.raw_to_current(-4096) == -5.0


def test_torque_messages_slots_scale_and_clamp() -> None:
    p = _protocol(ids=(3, 1, 2))  # wheel 0 is ESC 3 (slot 2), wheel 1 ESC 1 (slot 0), wheel 2 ESC 2 (slot 1)
    msgs = p.torque_messages([0.1, -0.05, 1.0])
    assert len(msgs) == 1 and msgs[0].arbitration_id == 0x200 and not msgs[0].is_extended_id
    # 0.1 N·m / 0.02 N·m/A = 5 A → 4096; −0.05 → −2.5 A → −2048; 1.0 → 50 A → clamped to 16384 (20 A)
    assert dji.decode_command(msgs[0].data) == (-2048, 16384, 4096, 0)
    again = p.torque_messages([math.nan, 0.0, -math.inf])
    assert again is msgs and dji.decode_command(again[0].data) == (0, 0, 0, 0)


def test_no_current_limit_in_the_codec() -> None:
    # the torque limit is the supervisor's (issue 8): the codec only keeps the field's range, ±16384 = ±20 A
    p = _protocol()
    assert dji.decode_command(p.torque_messages([1.0, -1.0, 0.1])[0].data) == (16384, -16384, 4096, 0)  # 50 A
    with pytest.raises(TypeError):
        get_protocol("dji", current_limit_A=10.0)


def test_ids_5_to_8_use_0x1ff() -> None:
    p = _protocol(ids=(1, 5, 8))
    msgs = p.torque_messages([0.1, 0.1, -0.1])
    assert [m.arbitration_id for m in msgs] == [0x200, 0x1FF]
    assert dji.decode_command(msgs[0].data) == (4096, 0, 0, 0)
    assert dji.decode_command(msgs[1].data) == (4096, 0, 0, -4096)
    assert p.cycle_frames() == ((8, 8), (8, 8, 8))
    assert set(p.feedback_ids()) == {0x201, 0x205, 0x208}


def test_decode_units() -> None:
    p = _protocol()
    fb = WheelFeedback(3)
    assert p.decode(_feedback(2, angle=2048, rpm=600, current=-4096, temp=41, t=1.0), fb) == 1
    assert fb.motor_pos[1] == pytest.approx(math.pi / 2)  # 2048 / 8192 rev
    assert fb.motor_vel[1] == pytest.approx(600 * 2 * math.pi / 60)  # 62.83 rad/s
    assert fb.motor_torque[1] == pytest.approx(-5.0 * KT)  # −4096 raw = −5 A
    assert fb.temperature[1] == 41 and fb.stamp[1] == 1.0 and fb.fresh[1]


def test_angle_unwraps_across_8191_to_0() -> None:
    p = _protocol()
    fb = WheelFeedback(3)
    seq = [(8000, 0.000), (8150, 0.001), (100, 0.002), (300, 0.003), (8100, 0.004)]
    positions = []
    for raw, t in seq:
        # rpm consistent with ~150 counts/ms forward: 150/8192 rev per ms = 1098.6 rpm
        p.decode(_feedback(1, raw, rpm=1099, t=t), fb)
        positions.append(fb.motor_pos[0] / (2 * math.pi) * 8192)
    # 8000 → 8150 (+150) → 100 (+142 through the wrap) → 300 (+200) → 8100 (−392, the short way back)
    assert positions == pytest.approx([8000, 8150, 8292, 8492, 8100])


def test_unwrap_uses_speed_across_a_gap() -> None:
    """A 0.1 s gap at 1200 rpm (20 rev/s) hides 2 whole turns; the reported speeds recover them."""
    p = _protocol()
    fb = WheelFeedback(3)
    p.decode(_feedback(1, 0, rpm=1200, t=10.0), fb)
    p.decode(_feedback(1, 100, rpm=1200, t=10.1), fb)
    # (1200 + 1200)/2 rpm · 0.1 s = 2 rev = 16384 counts expected; the frame says +100 mod 8192
    assert fb.motor_pos[0] / (2 * math.pi) * 8192 == pytest.approx(16384 + 100)
    p.reset()
    positions = []
    for raw in (8100, 50, 8150, 4000):  # no usable timestamps (all 0): the shortest way round
        p.decode(_feedback(1, raw, rpm=1200, t=0.0), fb)
        positions.append(fb.motor_pos[0] / (2 * math.pi) * 8192)
    # 8100 → 50: +142 through the wrap; 50 → 8150: −92 back through it; 8150 → 4000: −4150 < −4096, so +4042
    assert positions == pytest.approx([8100, 8242, 8150, 12192])


def test_decode_rejects() -> None:
    p = _protocol()
    fb = WheelFeedback(3)
    assert p.decode(_feedback(4, 0, 0), fb) == REJECT_NODE  # 0x204: an ESC id we do not drive
    bad_angle = can.Message(arbitration_id=0x201, is_extended_id=False, data=dji.encode_feedback(8192, 0, 0, 0))
    assert p.decode(bad_angle, fb) == REJECT_VALUE
    assert p.decode(can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(6)), fb) == REJECT_DLC
    assert p.decode(can.Message(arbitration_id=0x201, is_extended_id=True, data=bytes(8)), fb) == REJECT_FRAME_TYPE
    assert p.decode(can.Message(arbitration_id=0x200, is_extended_id=False, data=bytes(8)), fb) == REJECT_UNKNOWN_ID
    assert p.decode(can.Message(arbitration_id=0x009, is_extended_id=False, data=bytes(8)), fb) == REJECT_UNKNOWN_ID
    assert fb.motion_count.tolist() == [0, 0, 0]


@settings(max_examples=500, deadline=None)
@given(
    arb=st.integers(0, 0x1FFFFFFF),
    extended=st.booleans(),
    remote=st.booleans(),
    error=st.booleans(),
    data=st.binary(min_size=0, max_size=8),
    t=st.floats(allow_nan=True, allow_infinity=True),
)
def test_decode_never_raises(arb: int, extended: bool, remote: bool, error: bool, data: bytes, t: float) -> None:
    p = _protocol()
    fb = WheelFeedback(3)
    if not extended:
        arb = 0x200 + (arb % 16) if arb % 2 else arb & 0x7FF  # half the examples near the DJI ids
    msg = can.Message(
        arbitration_id=arb,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=error,
        data=b"" if remote else data,
        dlc=len(data),
        timestamp=t,
        check=False,
    )
    for _ in range(2):  # twice: the second decode exercises the unwrapping with a previous sample
        code = p.decode(msg, fb)
        assert isinstance(code, int) and -5 <= code <= 2


def test_config_errors() -> None:
    with pytest.raises(ProtocolConfigError, match=r"1\.\.8"):
        _protocol(ids=(0, 1, 2))
    with pytest.raises(ProtocolConfigError, match="torque_constant"):
        get_protocol("dji").configure([WheelConfig(1), WheelConfig(2), WheelConfig(3)])
    with pytest.raises(ProtocolConfigError, match="full_scale_current_A"):
        get_protocol("dji", full_scale_current_A=0.0)


def test_m3508_wheel_values() -> None:
    w = dji.m3508_wheel(2, direction=-1)
    assert w.gear_ratio == pytest.approx(19.2032, abs=1e-4)  # 3591/187
    assert w.torque_constant == pytest.approx(0.3 / 19.2032, rel=1e-5)  # 0.015622 N·m/A at the rotor
    # wheel torque per amp is the datasheet's 0.3 N·m/A at the output
    assert w.torque_constant * w.gear_ratio == pytest.approx(0.3)  # type: ignore[operator]


def test_bus_budget_dji() -> None:
    """SYSTEM.md: DJI needs 1 command + 3 feedbacks per cycle, 4 × 135 bits ≈ 1.85 kHz at 1 Mbit/s."""
    p = _protocol()
    assert p.cycle_bits() == 540
    assert 1_000_000 / p.cycle_bits() == pytest.approx(1851.85, abs=0.01)


def test_cycle_path_does_not_allocate() -> None:
    """1000 encode + decode cycles leave no memory behind (messages, slots and arrays are preallocated)."""
    p = _protocol()
    fb = WheelFeedback(3)
    rx = [_feedback(i + 1, 100 * i, rpm=50, t=0.0) for i in range(3)]
    tau = [0.1, -0.2, 0.3]
    for _ in range(10):
        p.torque_messages(tau)
        for m in rx:
            p.decode(m, fb)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for k in range(1000):
        tau[0] = 0.0001 * k
        for m in rx:
            m.timestamp = 0.001 * k
        p.torque_messages(tau)
        for m in rx:
            p.decode(m, fb)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert after - before < 512, f"{after - before} bytes retained over 1000 cycles"


# --------------------------------------------------------------------------------------------------
# the codec never sends more than it was asked (rounding toward zero)
# --------------------------------------------------------------------------------------------------


def test_torque_at_the_limit_is_not_sent_above_it() -> None:
    """An M3508 wheel at the supervisor's 1.0 N·m: 1.0 / 19.2 N·m at the rotor = 3.3333 A = 2730.67 steps. Rounded to
    nearest that went out as 2731 steps = 1.000122 N·m at the wheel; toward zero it is 2730 = 0.999756 N·m."""
    w = dji.m3508_wheel(1)
    p = get_protocol("dji")
    p.configure([w, dji.m3508_wheel(2), dji.m3508_wheel(3)])
    tau_motor = 1.0 / w.torque_scale  # what the motor group sends for 1.0 N·m at the wheel
    raw = dji.decode_command(p.torque_messages([tau_motor, -tau_motor, 0.0])[0].data)
    assert raw == (2730, -2730, 0, 0)
    A = dji.C620_FULL_SCALE_A / dji.C620_FULL_SCALE_RAW
    wheel = raw[0] * A * w.torque_constant * w.torque_scale  # type: ignore[operator]
    assert wheel == pytest.approx(0.999756, abs=1e-6) and wheel <= 1.0


@settings(max_examples=300, deadline=None)
@given(
    t=st.one_of(st.floats(-2.0, 2.0), st.integers(-20000, 20000).map(lambda k: k * 0.02 * 20.0 / 16384)),
    kt=st.sampled_from([KT, dji.M3508_OUTPUT_TORQUE_CONSTANT / dji.M3508_GEAR_RATIO, 0.0137]),
)
def test_command_never_exceeds_the_torque_asked(t: float, kt: float) -> None:
    """|sent| ≤ |asked| exactly, as the codec's own decode_command reads the frame back, and tight: one step more
    would exceed it (unless at the ±16384 full scale). The second strategy hits whole steps of KT exactly."""
    p = get_protocol("dji")
    p.configure([WheelConfig(i, torque_constant=kt) for i in (1, 2, 3)])
    msg = p.torque_messages([t, -t, 0.0])[0]
    out = [0.0, 0.0, 0.0]
    p.decode_command(msg, out)
    step = dji.C620_FULL_SCALE_A / dji.C620_FULL_SCALE_RAW * kt
    raw = dji.decode_command(msg.data)
    for sent, asked, r in ((out[0], t, raw[0]), (out[1], -t, raw[1])):
        assert abs(sent) <= abs(asked)
        assert sent == 0.0 or math.copysign(1.0, sent) == math.copysign(1.0, asked)
        if abs(r) < dji.C620_FULL_SCALE_RAW:
            assert (abs(r) + 1) * step > abs(asked)


def test_current_to_raw_rounds_toward_zero() -> None:
    # 2.5 A · 16384/20 = 2048 exactly; 2.4999 A = 2047.92 → 2047 (not 2048); −2.4999 → −2047
    assert dji.current_to_raw(2.5) == 2048
    assert dji.current_to_raw(2.4999) == 2047 and dji.current_to_raw(-2.4999) == -2047
