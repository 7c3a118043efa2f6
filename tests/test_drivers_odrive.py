"""ODrive CANSimple codec: agreement with cantools on the public ODrive DBC and on our subset DBC.

Oracle: ``odrive-cansimple.dbc`` (ODrive's public DBC, VERSION 0.5.6) in ``shared/data`` beside the repo;
the numbers expected below are the DBC's (ids node << 5 | cmd, signal layouts) or plain arithmetic.
"""

from __future__ import annotations

import math
import struct
import tracemalloc
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import drivers
from drivers import odrive as od
from drivers.protocol import (
    REJECT_DLC,
    REJECT_FRAME_TYPE,
    REJECT_NODE,
    REJECT_UNKNOWN_ID,
    REJECT_VALUE,
    ProtocolConfigError,
    bus_load,
    frame_bits,
    get_protocol,
)
from drivers.wheel import WheelConfig, WheelFeedback

PUBLIC_DBC = Path(__file__).resolve().parents[1].parent / "shared/data/odrive-cansimple.dbc"
USED_DBC = Path(drivers.__file__).resolve().parent / "odrive_cansimple_used.dbc"

#: DBC message name suffix per command id we use
FRAMES = {
    od.HEARTBEAT: "Heartbeat",
    od.SET_AXIS_STATE: "Set_Axis_State",
    od.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    od.SET_CONTROLLER_MODE: "Set_Controller_Mode",
    od.SET_INPUT_TORQUE: "Set_Input_Torque",
    od.CLEAR_ERRORS: "Clear_Errors",
}

nodes = st.integers(0, 7)  # the DBC describes axes 0..7
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 2**32 - 1)
bit = st.integers(0, 1)


def _load_public() -> cantools.database.can.Database:
    if not PUBLIC_DBC.is_file():
        pytest.skip(f"public ODrive DBC not found at {PUBLIC_DBC} (it is shared/data/ beside the repo)")
    return cantools.database.load_file(PUBLIC_DBC, strict=True)


@pytest.fixture(scope="module", params=["public", "used"])
def db(request: pytest.FixtureRequest) -> cantools.database.can.Database:
    """Each test runs against the public DBC and against ours (drivers/odrive_cansimple_used.dbc)."""
    if request.param == "public":
        return _load_public()
    return cantools.database.load_file(USED_DBC, strict=True)


def _msg(db: cantools.database.can.Database, node: int, cmd: int) -> cantools.database.can.Message:
    return db.get_message_by_name(f"Axis{node}_{FRAMES[cmd]}")


def _wheels() -> list[WheelConfig]:
    return [WheelConfig(0), WheelConfig(1), WheelConfig(2)]


# --------------------------------------------------------------------------------------------------
# ids, lengths, our DBC subset
# --------------------------------------------------------------------------------------------------


def test_ids_and_lengths_match_dbc(db: cantools.database.can.Database) -> None:
    for node in range(8):
        for cmd in FRAMES:
            m = _msg(db, node, cmd)
            assert m.frame_id == node << 5 | cmd == od.arbitration_id(node, cmd)
            assert not m.is_extended_frame
            assert m.length == od.FRAME_LENGTH[cmd]
    # spot values from the DBC text: BO_ 14 Axis0_Set_Input_Torque, BO_ 73 Axis2_Get_Encoder_Estimates
    assert od.arbitration_id(0, od.SET_INPUT_TORQUE) == 14
    assert od.arbitration_id(2, od.GET_ENCODER_ESTIMATES) == 73
    assert od.split_id(73) == (2, od.GET_ENCODER_ESTIMATES)


def test_used_dbc_is_exact_subset_of_public() -> None:
    public = _load_public()
    used = cantools.database.load_file(USED_DBC, strict=True)
    assert len(used.messages) == 8 * len(FRAMES)  # 6 frames for axes 0..7
    for m in used.messages:
        ref = public.get_message_by_name(m.name)
        assert (m.frame_id, m.length, m.senders, m.cycle_time) == (
            ref.frame_id,
            ref.length,
            ref.senders,
            ref.cycle_time,
        )
        sig = {s.name: s for s in m.signals}
        assert set(sig) == {s.name for s in ref.signals}
        for r in ref.signals:
            s = sig[r.name]
            assert (s.start, s.length, s.byte_order, s.is_signed, s.is_float, s.scale, s.offset) == (
                r.start,
                r.length,
                r.byte_order,
                r.is_signed,
                r.is_float,
                r.scale,
                r.offset,
            ), r.name
            assert s.choices == r.choices


def test_dbc_ships_as_package_data() -> None:
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert 'drivers = ["*.dbc"]' in text
    assert USED_DBC.is_file()


# --------------------------------------------------------------------------------------------------
# every frame we encode or decode, both directions, random values
# --------------------------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(node=nodes, torque=f32)
def test_set_input_torque(db: cantools.database.can.Database, node: int, torque: float) -> None:
    m = _msg(db, node, od.SET_INPUT_TORQUE)
    ours = od.encode_input_torque(torque)
    assert bytes(m.encode({"Input_Torque": torque})) == ours
    assert m.decode(ours)["Input_Torque"] == torque
    assert od.decode_input_torque(ours) == torque
    # the protocol's cycle frame is the same bytes on the same id
    p = get_protocol("odrive")
    p.configure([WheelConfig(node), WheelConfig(node + 8), WheelConfig(node + 16)])
    msgs = p.torque_messages([torque, 0.0, 0.0])
    assert msgs[0].arbitration_id == m.frame_id and not msgs[0].is_extended_id
    assert bytes(msgs[0].data) == ours and msgs[0].dlc == 8


@settings(max_examples=200, deadline=None)
@given(node=nodes, pos=f32, vel=f32)
def test_get_encoder_estimates(db: cantools.database.can.Database, node: int, pos: float, vel: float) -> None:
    m = _msg(db, node, od.GET_ENCODER_ESTIMATES)
    data = bytes(m.encode({"Pos_Estimate": pos, "Vel_Estimate": vel}))
    assert od.decode_encoder_estimates(data) == (pos, vel)
    assert od.encode_encoder_estimates(pos, vel) == data
    # through the protocol: rev → rad at the motor
    p = get_protocol("odrive")
    p.configure([WheelConfig(node), WheelConfig(node + 8), WheelConfig(node + 16)])
    fb = WheelFeedback(3)
    msg = can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data, timestamp=12.5)
    if abs(pos) >= od.POS_LIMIT_REV:  # beyond 2^24 rev a float32 resolves no angle: implausible (issue 10)
        assert p.decode(msg, fb) == REJECT_VALUE and fb.motion_count[0] == 0
        return
    assert p.decode(msg, fb) == 0
    assert fb.motor_pos[0] == pos * 2.0 * math.pi and fb.motor_vel[0] == vel * 2.0 * math.pi
    assert fb.stamp[0] == 12.5 and fb.fresh[0] and fb.motion_count[0] == 1


@settings(max_examples=200, deadline=None)
@given(node=nodes, err=u32, state=st.integers(0, 255), m_flag=bit, e_flag=bit, c_flag=bit, done=bit)
def test_heartbeat(
    db: cantools.database.can.Database,
    node: int,
    err: int,
    state: int,
    m_flag: int,
    e_flag: int,
    c_flag: int,
    done: int,
) -> None:
    m = _msg(db, node, od.HEARTBEAT)
    values = {
        "Axis_Error": err,
        "Axis_State": state,
        "Motor_Error_Flag": m_flag,
        "Encoder_Error_Flag": e_flag,
        "Controller_Error_Flag": c_flag,
        "Trajectory_Done_Flag": done,
    }
    data = bytes(m.encode(values))
    assert od.decode_heartbeat(data) == (err, state, m_flag, e_flag, c_flag, done)
    ours = od.encode_heartbeat(err, state, m_flag, e_flag, c_flag, done)
    assert ours == data
    assert m.decode(ours, decode_choices=False) == values
    p = get_protocol("odrive")
    p.configure([WheelConfig(node + 8), WheelConfig(node), WheelConfig(node + 16)])
    fb = WheelFeedback(3)
    assert p.decode(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data), fb) == 1
    assert (fb.axis_error[1], fb.axis_state[1]) == (err, state)
    assert fb.motion_count[1] == 0 and not fb.fresh[1]  # a status frame is not motion feedback


@settings(max_examples=100, deadline=None)
@given(node=nodes, state=u32)
def test_set_axis_state(db: cantools.database.can.Database, node: int, state: int) -> None:
    m = _msg(db, node, od.SET_AXIS_STATE)
    ours = od.encode_set_axis_state(state)
    assert bytes(m.encode({"Axis_Requested_State": state})) == ours
    assert m.decode(ours, decode_choices=False)["Axis_Requested_State"] == state
    assert od.decode_set_axis_state(ours) == state


@settings(max_examples=100, deadline=None)
@given(node=nodes, control=u32, input_mode=u32)
def test_set_controller_mode(db: cantools.database.can.Database, node: int, control: int, input_mode: int) -> None:
    m = _msg(db, node, od.SET_CONTROLLER_MODE)
    ours = od.encode_set_controller_mode(control, input_mode)
    assert bytes(m.encode({"Control_Mode": control, "Input_Mode": input_mode})) == ours
    assert m.decode(ours, decode_choices=False) == {"Control_Mode": control, "Input_Mode": input_mode}
    assert od.decode_set_controller_mode(ours) == (control, input_mode)


def test_clear_errors_and_enum_values(db: cantools.database.can.Database) -> None:
    m = _msg(db, 3, od.CLEAR_ERRORS)
    assert m.length == 0 and bytes(m.encode({})) == b""
    assert od.message(3, od.CLEAR_ERRORS).dlc == 0
    # our enums carry the DBC's VAL_ tables
    hb = _msg(db, 0, od.HEARTBEAT)
    states = {int(k): str(v) for k, v in hb.get_signal_by_name("Axis_State").choices.items()}
    assert states == {int(s): s.name for s in od.AxisState}
    errors = {int(k): str(v) for k, v in hb.get_signal_by_name("Axis_Error").choices.items()}
    assert errors == {int(e): name for name, e in od.AxisError.__members__.items()}
    assert errors[0x800] == "WATCHDOG_TIMER_EXPIRED"
    modes = _msg(db, 0, od.SET_CONTROLLER_MODE)
    ctrl = {int(k): str(v) for k, v in modes.get_signal_by_name("Control_Mode").choices.items()}
    assert ctrl == {int(c): c.name for c in od.ControlMode}
    inp = {int(k): str(v) for k, v in modes.get_signal_by_name("Input_Mode").choices.items()}
    assert inp == {int(c): c.name for c in od.InputMode}


# --------------------------------------------------------------------------------------------------
# the protocol object: cycle frames, set-up frames, rejects, allocation
# --------------------------------------------------------------------------------------------------


def test_startup_and_stop_frames() -> None:
    p = get_protocol("odrive")
    p.configure(_wheels())
    got = [(m.arbitration_id, bytes(m.data)) for m in p.startup_messages()]
    closed_loop = struct.pack("<II", 8, 0)
    expected = (
        [(n << 5 | 0x018, b"") for n in (0, 1, 2)]
        + [(n << 5 | 0x00B, struct.pack("<II", 1, 1)) for n in (0, 1, 2)]  # TORQUE_CONTROL, PASSTHROUGH
        + [(n << 5 | 0x00E, bytes(8)) for n in (0, 1, 2)]
        + [(n << 5 | 0x007, closed_loop) for n in (0, 1, 2)]
    )
    assert got == expected
    got = [(m.arbitration_id, bytes(m.data)) for m in p.stop_messages()]
    assert got == [(n << 5 | 0x00E, bytes(8)) for n in (0, 1, 2)] + [
        (n << 5 | 0x007, struct.pack("<II", 1, 0)) for n in (0, 1, 2)
    ]
    assert all(not m.is_extended_id for m in p.startup_messages() + p.stop_messages())


def test_torque_messages_reuse_objects_and_sanitise() -> None:
    p = get_protocol("odrive")
    p.configure(_wheels())
    first = p.torque_messages([0.5, -0.25, 1.0])
    frames = list(first)
    second = p.torque_messages([math.nan, math.inf, -7.0])
    assert second is first and all(a is b for a, b in zip(frames, second, strict=True))
    data = [struct.unpack("<f", bytes(m.data[:4]))[0] for m in second]
    # NaN and Inf → 0; −7 passes unchanged: the torque limit is the supervisor's, not the codec's (issue 8)
    assert data == [0.0, 0.0, -7.0]
    assert [m.arbitration_id for m in second] == [0x00E, 0x02E, 0x04E]
    # a finite value beyond float32 is kept encodable (struct would raise OverflowError on it)
    big = p.torque_messages([1e39, -1e39, 0.0])
    assert [od.decode_input_torque(m.data) for m in big] == [od.FLOAT32_MAX, -od.FLOAT32_MAX, 0.0]


def test_no_torque_limit_option_in_the_codec() -> None:
    with pytest.raises(TypeError):
        get_protocol("odrive", torque_limit_Nm=2.0)  # removed: one owner of the limit (the supervisor)


def test_decode_rejects_with_reasons() -> None:
    p = get_protocol("odrive")
    p.configure(_wheels())
    fb = WheelFeedback(3)
    enc1 = od.arbitration_id(1, od.GET_ENCODER_ESTIMATES)

    def dec(**kw: object) -> int:
        return p.decode(can.Message(**kw), fb)  # type: ignore[arg-type]

    assert dec(arbitration_id=enc1, is_extended_id=False, data=od.encode_encoder_estimates(1.0, 2.0)) == 1
    nan = struct.pack("<ff", math.nan, 0.0)
    assert dec(arbitration_id=enc1, is_extended_id=False, data=nan) == REJECT_VALUE
    inf = struct.pack("<ff", 0.0, math.inf)
    assert dec(arbitration_id=enc1, is_extended_id=False, data=inf) == REJECT_VALUE
    assert dec(arbitration_id=enc1, is_extended_id=False, data=bytes(7)) == REJECT_DLC
    assert dec(arbitration_id=enc1, is_extended_id=True, data=bytes(8)) == REJECT_FRAME_TYPE
    assert dec(arbitration_id=enc1, is_extended_id=False, is_remote_frame=True, dlc=8) == REJECT_FRAME_TYPE
    # node 9 is not ours: its feedback is a wiring/id mistake; a command id is just foreign traffic
    assert dec(arbitration_id=od.arbitration_id(9, od.HEARTBEAT), is_extended_id=False, data=bytes(8)) == REJECT_NODE
    assert dec(arbitration_id=od.arbitration_id(0, od.SET_INPUT_TORQUE), is_extended_id=False, data=bytes(8)) == (
        REJECT_UNKNOWN_ID
    )
    # rejected frames left wheel 1's record as the one good frame wrote it
    assert fb.motor_pos[1] == 2.0 * math.pi and fb.motor_vel[1] == 4.0 * math.pi and fb.motion_count[1] == 1


@settings(max_examples=500, deadline=None)
@given(
    arb=st.integers(0, 0x1FFFFFFF),
    extended=st.booleans(),
    remote=st.booleans(),
    error=st.booleans(),
    data=st.binary(min_size=0, max_size=8),
)
def test_decode_never_raises(arb: int, extended: bool, remote: bool, error: bool, data: bytes) -> None:
    p = get_protocol("odrive")
    p.configure(_wheels())
    fb = WheelFeedback(3)
    if not extended:
        arb &= 0x7FF
    msg = can.Message(
        arbitration_id=arb,
        is_extended_id=extended,
        is_remote_frame=remote,
        is_error_frame=error,
        data=b"" if remote else data,
        dlc=len(data),
        check=False,
    )
    code = p.decode(msg, fb)
    assert isinstance(code, int) and -5 <= code <= 2
    assert all(math.isfinite(x) for x in fb.motor_pos) and all(math.isfinite(x) for x in fb.motor_vel)


def test_configure_errors() -> None:
    p = get_protocol("odrive")
    with pytest.raises(ProtocolConfigError, match="distinct"):
        p.configure([WheelConfig(1), WheelConfig(1), WheelConfig(2)])
    with pytest.raises(ProtocolConfigError, match=r"0\.\.63"):
        p.configure([WheelConfig(0), WheelConfig(1), WheelConfig(64)])
    with pytest.raises(ProtocolConfigError, match="unknown motor protocol 'canopen'; choose one of: dji, odrive"):
        get_protocol("canopen")
    with pytest.raises(ValueError, match="direction must be"):
        WheelConfig(0, direction=0)


def test_bus_budget_odrive() -> None:
    """SYSTEM.md: 3 commands + 3 feedbacks of 135 bits (8-byte standard, worst-case stuffing) ≈ 1.2 kHz."""
    p = get_protocol("odrive")
    p.configure(_wheels())
    assert p.cycle_frames() == ((8, 8, 8), (8, 8, 8))
    assert p.cycle_bits() == 6 * 135 == 810
    assert p.cycle_bits(worst_case=False) == 6 * 111
    assert 1_000_000 / p.cycle_bits() == pytest.approx(1234.57, abs=0.01)
    assert bus_load(p.cycle_bits(), 500.0, 1_000_000) == pytest.approx(0.405)
    assert set(p.feedback_ids()) == {0x009, 0x029, 0x049, 0x001, 0x021, 0x041}
    # worst-case stuffing formula (Davis et al. 2007): 47 + 8n + ⌊(34 + 8n − 1)/4⌋, extended 67 + 8n + ⌊(54 + 8n − 1)/4⌋
    assert [frame_bits(n) for n in (0, 4, 8)] == [55, 95, 135]
    assert frame_bits(8, extended=True) == 160 and frame_bits(8, worst_case=False) == 111
    with pytest.raises(ValueError, match=r"0\.\.8 bytes"):
        frame_bits(9)


def test_cycle_path_does_not_allocate() -> None:
    """1000 encode + decode cycles leave no memory behind (the messages and arrays are preallocated)."""
    p = get_protocol("odrive")
    p.configure(_wheels())
    fb = WheelFeedback(3)
    rx = [
        can.Message(
            arbitration_id=od.arbitration_id(i, od.GET_ENCODER_ESTIMATES),
            is_extended_id=False,
            data=od.encode_encoder_estimates(0.5 * i, -1.5),
        )
        for i in range(3)
    ]
    tau = [0.1, -0.2, 0.3]
    for _ in range(10):  # warm up caches
        p.torque_messages(tau)
        for m in rx:
            p.decode(m, fb)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for k in range(1000):
        tau[0] = 0.001 * k
        p.torque_messages(tau)
        for m in rx:
            p.decode(m, fb)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert after - before < 512, f"{after - before} bytes retained over 1000 cycles"


# --------------------------------------------------------------------------------------------------
# the codec never sends more than it was asked (float32 toward zero)
# --------------------------------------------------------------------------------------------------


def _f32_toward_zero_reference(t: float) -> float:
    """numpy's float32 nearest, stepped one float32 towards zero where it landed beyond t."""
    import numpy as np

    f = np.float32(t)
    if abs(float(f)) > abs(t):
        f = np.nextafter(f, np.float32(0.0))
    return float(f)


@settings(max_examples=500, deadline=None)
@given(t=st.one_of(st.floats(-1e3, 1e3), st.floats(allow_nan=False, allow_infinity=False, min_value=-od.FLOAT32_MAX,
                                                     max_value=od.FLOAT32_MAX), f32))
def test_torque_is_float32_toward_zero(t: float) -> None:
    """|sent| ≤ |asked| exactly and the sent value is the float32 next to it toward zero (a float32 goes unchanged,
    so the cantools comparison above still holds). Rounded to nearest, 0.1 went out as 0.10000000149."""
    p = get_protocol("odrive")
    p.configure(_wheels())
    msgs = p.torque_messages([t, -t, 0.0])
    sent = [od.decode_input_torque(m.data) for m in msgs]
    assert abs(sent[0]) <= abs(t) and abs(sent[1]) <= abs(t)
    assert sent[0] == _f32_toward_zero_reference(t) and sent[1] == -sent[0]


def test_torque_float32_examples() -> None:
    p = get_protocol("odrive")
    p.configure(_wheels())
    # 0.1 → float32 0.099999994 (nearest is 0.10000000149 > 0.1); 1.0 is a float32: unchanged;
    # 1 + 2⁻³⁰ → 1.0 (nearest also 1.0); 2⁻¹⁴⁹·1.5 (between subnormals) → 2⁻¹⁴⁹
    got = [od.decode_input_torque(m.data) for m in p.torque_messages([0.1, 1.0, 1.0 + 2.0**-30])]
    assert got == [0.09999999403953552, 1.0, 1.0]
    got = [od.decode_input_torque(m.data) for m in p.torque_messages([1.5 * 2.0**-149, -0.1, 2.0**-126 * (1 - 1e-9)])]
    assert got == [2.0**-149, -0.09999999403953552, 2.0**-126 - 2.0**-149]
