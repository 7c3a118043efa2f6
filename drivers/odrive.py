"""ODrive CANSimple (firmware 0.5.x, the public ``odrive-cansimple.dbc`` VERSION 0.5.6).

Arbitration id = node_id << 5 | cmd (11-bit standard ids), payloads little-endian. The frames used:

=====================  =====  ===  =====================================================================
frame                  cmd    DLC  payload
=====================  =====  ===  =====================================================================
Heartbeat              0x001  8    axis_error u32, axis_state u8, motor / encoder / controller error flags
                                   (bit 0 of bytes 5, 6, 7), trajectory_done (bit 7 of byte 7)
Set_Axis_State         0x007  8    requested state u32
Get_Encoder_Estimates  0x009  8    pos float32 [rev], vel float32 [rev/s] (motor shaft)
Set_Controller_Mode    0x00B  8    control_mode u32, input_mode u32
Set_Input_Torque       0x00E  8    torque float32 [N·m] (motor shaft)
Clear_Errors           0x018  0    —
=====================  =====  ===  =====================================================================

The plain functions below are the codec (``struct.Struct`` objects compiled once); ``cantools`` with the
DBC is the oracle in the tests, never used here. :class:`ODriveProtocol` is the :class:`MotorProtocol`.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Sequence
from enum import IntEnum, IntFlag

import can

from drivers.protocol import (
    REJECT_DLC,
    REJECT_FRAME_TYPE,
    REJECT_NODE,
    REJECT_UNKNOWN_ID,
    REJECT_VALUE,
    MotorProtocol,
    ProbeFrame,
    Since,
    Step,
)
from drivers.wheel import WheelConfig, WheelFeedback

# --------------------------------------------------------------------------------------------------
# Ids and enumerations (values from the DBC's VAL_ tables)
# --------------------------------------------------------------------------------------------------

NUM_CMD_ID_BITS = 5
CMD_MASK = (1 << NUM_CMD_ID_BITS) - 1
MAX_NODE_ID = 0x3F

HEARTBEAT = 0x001
SET_AXIS_STATE = 0x007
GET_ENCODER_ESTIMATES = 0x009
SET_CONTROLLER_MODE = 0x00B
SET_INPUT_TORQUE = 0x00E
CLEAR_ERRORS = 0x018

#: The frame size of each command we use (the DBC's message length).
FRAME_LENGTH = {
    HEARTBEAT: 8,
    SET_AXIS_STATE: 8,
    GET_ENCODER_ESTIMATES: 8,
    SET_CONTROLLER_MODE: 8,
    SET_INPUT_TORQUE: 8,
    CLEAR_ERRORS: 0,
}


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class AxisError(IntFlag):
    NONE = 0
    INVALID_STATE = 0x1
    MOTOR_FAILED = 0x40
    SENSORLESS_ESTIMATOR_FAILED = 0x80
    ENCODER_FAILED = 0x100
    CONTROLLER_FAILED = 0x200
    WATCHDOG_TIMER_EXPIRED = 0x800
    MIN_ENDSTOP_PRESSED = 0x1000
    MAX_ENDSTOP_PRESSED = 0x2000
    ESTOP_REQUESTED = 0x4000
    HOMING_WITHOUT_ENDSTOP = 0x20000
    OVER_TEMP = 0x40000
    UNKNOWN_POSITION = 0x80000


def error_names(code: int) -> str:
    """``0x800 (WATCHDOG_TIMER_EXPIRED)``: an axis error word with the names of its bits."""
    if not code:
        return "0x0 (none)"
    names = [f.name for f in AxisError if f.value and code & f.value]
    unknown = code & ~sum(f.value for f in AxisError)
    if unknown:
        names.append(f"0x{unknown:x}")
    return f"0x{code:x} ({' | '.join(n or '?' for n in names)})"


def state_name(state: int) -> str:
    """``CLOSED_LOOP_CONTROL`` (or the number, for a state the DBC does not name)."""
    try:
        return AxisState(state).name
    except ValueError:
        return f"state {state}" if state >= 0 else "no heartbeat yet"


# plain ints for the hot paths
_CLOSED_LOOP = int(AxisState.CLOSED_LOOP_CONTROL)
_TAU = 2.0 * math.pi
#: Largest finite float32: bigger magnitudes cannot be packed as "f".
FLOAT32_MAX = 3.4028234663852886e38
#: Plausibility limit on a reported position [rev]: beyond 2²⁴ a float32 cannot resolve one revolution, so the
#: value carries no angle (a real pos_estimate gets there after 2²⁴ motor turns, 46 h at 100 rev/s).
POS_LIMIT_REV = float(2**24)

# --------------------------------------------------------------------------------------------------
# Codec
# --------------------------------------------------------------------------------------------------

_FLOAT_PAD = struct.Struct("<f4x")  # Set_Input_Torque
_U32_PAD = struct.Struct("<I4x")  # Set_Axis_State
_U32_U32 = struct.Struct("<II")  # Set_Controller_Mode
_FLOAT_FLOAT = struct.Struct("<ff")  # Get_Encoder_Estimates
_HEARTBEAT = struct.Struct("<IBBBB")  # axis_error, axis_state, motor flag, encoder flag, ctrl flag | traj<<7


#: float32 spacing at x [a normal float32, as a double] per double spacing (24 vs 53 significant bits)
_F32_ULP_PER_F64_ULP = 2.0**29
#: float32 spacing below the smallest normal float32 (subnormals)
_F32_SUBNORMAL_ULP = 2.0**-149
_F32_MIN_NORMAL = 2.0**-126


def float32_toward_zero(t: float, scratch: array.array) -> float:
    """The float32 nearest ``t`` toward zero (|result| ≤ |t|), as a double; ``t`` finite, |t| ≤ FLOAT32_MAX.

    A torque packed as float32 rounds to nearest, up to ½ float32 ulp (3e-8 relative) above what was asked;
    rounded toward zero, the drive never gets more than the supervisor allowed. ``scratch``: a one-element
    ``array('f')`` (its item assignment is the C cast, round to nearest; reading it back makes only a float).
    """
    scratch[0] = t
    f = scratch[0]
    if (f <= t) if t >= 0.0 else (f >= t):
        return f
    # f is one float32 step beyond t: the float32 before it (towards zero)
    a = f if f >= 0.0 else -f
    step = math.ulp(a) * _F32_ULP_PER_F64_ULP if a > _F32_MIN_NORMAL else _F32_SUBNORMAL_ULP
    # a − step/2 is the float32 before a where a is a power of two (the spacing halves below it), else a tie
    # between that float32 and a (round to even picks either); a − step is the one before a in the other case
    scratch[0] = a - 0.5 * step
    g = scratch[0]
    if g >= a:
        g = a - step
    return g if t >= 0.0 else -g


def arbitration_id(node_id: int, cmd: int) -> int:
    """CANSimple id: node_id << 5 | cmd."""
    assert 0 <= node_id <= MAX_NODE_ID and 0 <= cmd <= CMD_MASK
    return node_id << NUM_CMD_ID_BITS | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """(node_id, cmd) of a CANSimple id."""
    return arb_id >> NUM_CMD_ID_BITS, arb_id & CMD_MASK


def pack_input_torque(buf: bytearray, torque_Nm: float) -> None:
    """Write Set_Input_Torque into an 8-byte ``buf`` (torque must fit a float32)."""
    _FLOAT_PAD.pack_into(buf, 0, torque_Nm)


def encode_input_torque(torque_Nm: float) -> bytes:
    return _FLOAT_PAD.pack(torque_Nm)


def decode_input_torque(data: bytes | bytearray) -> float:
    return _FLOAT_PAD.unpack_from(data)[0]


def pack_encoder_estimates(buf: bytearray, pos_rev: float, vel_rev_s: float) -> None:
    _FLOAT_FLOAT.pack_into(buf, 0, pos_rev, vel_rev_s)


def encode_encoder_estimates(pos_rev: float, vel_rev_s: float) -> bytes:
    return _FLOAT_FLOAT.pack(pos_rev, vel_rev_s)


def decode_encoder_estimates(data: bytes | bytearray) -> tuple[float, float]:
    """(pos [rev], vel [rev/s]) of a Get_Encoder_Estimates payload."""
    return _FLOAT_FLOAT.unpack_from(data)


def pack_heartbeat(
    buf: bytearray,
    axis_error: int,
    axis_state: int,
    motor_error_flag: int = 0,
    encoder_error_flag: int = 0,
    controller_error_flag: int = 0,
    trajectory_done: int = 0,
) -> None:
    _HEARTBEAT.pack_into(
        buf,
        0,
        axis_error,
        axis_state,
        motor_error_flag & 1,
        encoder_error_flag & 1,
        (controller_error_flag & 1) | (trajectory_done & 1) << 7,
    )


def encode_heartbeat(
    axis_error: int,
    axis_state: int,
    motor_error_flag: int = 0,
    encoder_error_flag: int = 0,
    controller_error_flag: int = 0,
    trajectory_done: int = 0,
) -> bytes:
    buf = bytearray(8)
    pack_heartbeat(
        buf, axis_error, axis_state, motor_error_flag, encoder_error_flag, controller_error_flag, trajectory_done
    )
    return bytes(buf)


def decode_heartbeat(data: bytes | bytearray) -> tuple[int, int, int, int, int, int]:
    """(axis_error, axis_state, motor_error_flag, encoder_error_flag, controller_error_flag, trajectory_done)."""
    err, state, motor, encoder, last = _HEARTBEAT.unpack_from(data)
    return err, state, motor & 1, encoder & 1, last & 1, last >> 7


def encode_set_axis_state(state: int) -> bytes:
    return _U32_PAD.pack(state)


def decode_set_axis_state(data: bytes | bytearray) -> int:
    return _U32_PAD.unpack_from(data)[0]


def encode_set_controller_mode(control_mode: int, input_mode: int) -> bytes:
    return _U32_U32.pack(control_mode, input_mode)


def decode_set_controller_mode(data: bytes | bytearray) -> tuple[int, int]:
    """(control_mode, input_mode)."""
    return _U32_U32.unpack_from(data)


def message(node_id: int, cmd: int, data: bytes | bytearray = b"") -> can.Message:
    """A new standard data frame to ``node_id`` (for set-up frames; the cycle reuses its own)."""
    return can.Message(arbitration_id=arbitration_id(node_id, cmd), is_extended_id=False, data=data)


# --------------------------------------------------------------------------------------------------
# The protocol
# --------------------------------------------------------------------------------------------------


class ODriveProtocol(MotorProtocol):
    """Three ODrive axes in torque control over CANSimple.

    The codec keeps a torque command encodable as a float32 (non-finite → 0, magnitude ≤ FLOAT32_MAX) and
    rounds it to float32 toward zero (:func:`float32_toward_zero`: the torque sent never exceeds the torque
    asked for, so a torque the supervisor clamped to its limit is not sent above it); the torque limit itself
    is the safety supervisor's (see :class:`~drivers.protocol.MotorProtocol`), and the ODrive applies its own
    ``motor.config.torque_lim`` / ``current_lim`` as well.

    Parameters
    ----------
    realtime_stamps : bool
        See :class:`~drivers.protocol.MotorProtocol` (not used: CANSimple decoding needs no timestamps).
    """

    name = "odrive"
    #: an IDLE axis ignores torque commands: only Set_Axis_State CLOSED_LOOP_CONTROL enables the power stage
    commands_arm = False
    node_ids = range(0, MAX_NODE_ID + 1)  # 6 bits of the 11-bit id (node_id << 5 | cmd)

    def __init__(self, realtime_stamps: bool = True) -> None:
        super().__init__(realtime_stamps)
        self._limit = FLOAT32_MAX  # the float32 field's range, not a torque limit
        self._tx: list[can.Message] = []
        self._tx_data: list[bytearray] = []
        self._encoder_index: dict[int, int] = {}
        self._heartbeat_index: dict[int, int] = {}
        self._vel_limit: list[float] = []  # per wheel [rev/s at the motor], from WheelConfig.max_speed
        self._f32 = array.array("f", [0.0])  # float32_toward_zero's scratch

    def _configure(self, wheels: tuple[WheelConfig, ...]) -> None:
        self._tx = [message(w.node_id, SET_INPUT_TORQUE, bytearray(8)) for w in wheels]
        self._tx_data = [m.data for m in self._tx]
        self._encoder_index = {arbitration_id(w.node_id, GET_ENCODER_ESTIMATES): i for i, w in enumerate(wheels)}
        self._heartbeat_index = {arbitration_id(w.node_id, HEARTBEAT): i for i, w in enumerate(wheels)}
        self._vel_limit = [w.max_motor_speed / _TAU for w in wheels]

    def torque_messages(self, torques_motor_Nm: Sequence[float]) -> list[can.Message]:
        data = self._tx_data
        n = len(data)
        assert len(torques_motor_Nm) >= n
        lim = self._limit
        i = 0
        while i < n:  # (no iterator, no bound method in a local: nothing allocated)
            t = torques_motor_Nm[i]
            if not math.isfinite(t):
                t = 0.0
            elif t > lim:
                t = lim
            elif t < -lim:
                t = -lim
            _FLOAT_PAD.pack_into(data[i], 0, float32_toward_zero(t, self._f32))  # exact: a float32 already
            i += 1
        return self._tx

    def decode(self, msg: can.Message, out: WheelFeedback) -> int:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return REJECT_FRAME_TYPE
        arb = msg.arbitration_id
        data = msg.data
        i = self._encoder_index.get(arb)
        if i is not None:
            if msg.dlc != 8 or len(data) != 8:
                return REJECT_DLC
            pos, vel = _FLOAT_FLOAT.unpack_from(data)
            lim = self._vel_limit[i]
            # physical limits, not only finiteness (a NaN fails every comparison): ±3.4e38 is a float32 too
            if not (-POS_LIMIT_REV < pos < POS_LIMIT_REV and -lim < vel < lim):
                return REJECT_VALUE
            out.motor_pos[i] = pos * _TAU
            out.motor_vel[i] = vel * _TAU
            out.stamp[i] = msg.timestamp
            out.fresh[i] = True
            out.motion_count[i] = out.motion_count.item(i) + 1.0
            return i
        i = self._heartbeat_index.get(arb)
        if i is not None:
            if msg.dlc != 8 or len(data) != 8:
                return REJECT_DLC
            err, state, _m, _e, _c = _HEARTBEAT.unpack_from(data)
            out.axis_error[i] = err
            out.axis_state[i] = state
            out.status_stamp[i] = msg.timestamp
            out.status_count[i] = out.status_count.item(i) + 1.0  # (floats: no int objects per frame)
            return i
        cmd = arb & CMD_MASK
        if cmd == HEARTBEAT or cmd == GET_ENCODER_ESTIMATES:
            return REJECT_NODE
        return REJECT_UNKNOWN_ID

    def compiled_codec(self) -> tuple[object, ...] | None:
        self._require_configured()
        return (0, self._encoder_index, self._heartbeat_index, self._vel_limit, self._tx, self._tx_data,
                POS_LIMIT_REV, _TAU, self._limit, CMD_MASK, HEARTBEAT, GET_ENCODER_ESTIMATES)

    def startup_messages(self) -> list[can.Message]:
        """Per axis: Clear_Errors, Set_Controller_Mode (torque, passthrough), zero torque, closed loop."""
        self._require_configured()
        ids = [w.node_id for w in self._wheels]
        return (
            [message(n, CLEAR_ERRORS) for n in ids]
            + [
                message(
                    n,
                    SET_CONTROLLER_MODE,
                    encode_set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH),
                )
                for n in ids
            ]
            + [message(n, SET_INPUT_TORQUE, encode_input_torque(0.0)) for n in ids]
            + [message(n, SET_AXIS_STATE, encode_set_axis_state(AxisState.CLOSED_LOOP_CONTROL)) for n in ids]
        )

    def stop_messages(self) -> list[can.Message]:
        """Per axis: zero torque, then axis state IDLE (power stage off)."""
        self._require_configured()
        ids = [w.node_id for w in self._wheels]
        return [message(n, SET_INPUT_TORQUE, encode_input_torque(0.0)) for n in ids] + [
            message(n, SET_AXIS_STATE, encode_set_axis_state(AxisState.IDLE)) for n in ids
        ]

    def feedback_ids(self) -> tuple[int, ...]:
        return tuple(self._encoder_index) + tuple(self._heartbeat_index)

    def cycle_frames(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        n = self.n_wheels
        return (FRAME_LENGTH[SET_INPUT_TORQUE],) * n, (FRAME_LENGTH[GET_ENCODER_ESTIMATES],) * n

    def wheel_ready(self, fb: WheelFeedback, i: int) -> bool:
        """The last heartbeat says CLOSED_LOOP_CONTROL with no axis error."""
        return bool(fb.axis_state[i] == _CLOSED_LOOP and fb.axis_error[i] == 0)

    # ---- bring-up and probing --------------------------------------------------------------------

    def bring_up_steps(self) -> list[Step]:
        """ODrive bring-up (fw 0.5.x CANSimple), in order:

        1. *presence*: every axis sends heartbeats and encoder estimates (its cyclic frames);
        2. *clear errors*: Clear_Errors, Set_Controller_Mode TORQUE_CONTROL / PASSTHROUGH and a zero torque; a
           heartbeat sent after them must show no axis error (an idle drive whose watchdog is enabled has
           latched WATCHDOG_TIMER_EXPIRED, 0x800: cleared here; a fault whose cause remains comes back);
        3. *closed loop*: zero torque again (the drive keeps its last input torque and applies it when it
           arms), then Set_Axis_State CLOSED_LOOP_CONTROL; a later heartbeat must show the state;
        4. *watchdog*: one more heartbeat, still CLOSED_LOOP_CONTROL without error, while the bring-up feeds
           every axis a zero torque each control period: the drives' CAN watchdog is armed and fed, and the
           loop's first command follows the last of these within a period.

        CANSimple 0.5 cannot set ``axis.config.enable_watchdog`` / ``watchdog_timeout``: configure them once
        with odrivetool (README, "On the robot").
        """
        self._require_configured()
        ids = [w.node_id for w in self._wheels]
        zero = encode_input_torque(0.0)
        mode = encode_set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH)
        closed = encode_set_axis_state(AxisState.CLOSED_LOOP_CONTROL)

        def present(fb: WheelFeedback, i: int, since: Since) -> bool:
            return bool(fb.status_count[i] > 0 and fb.motion_count[i] > 0)

        def absent(fb: WheelFeedback, i: int, since: Since) -> str:
            hb, enc = fb.status_count[i] > 0, fb.motion_count[i] > 0
            if hb and not enc:
                return ("heartbeats but no encoder estimates (Get_Encoder_Estimates) — set "
                        "axis.config.can.encoder_rate_ms (e.g. the control period in ms) and save the configuration")
            if enc and not hb:
                return ("encoder estimates but no heartbeat — set axis.config.can.heartbeat_rate_ms (e.g. 100) "
                        "and save the configuration")
            return (f"no heartbeat and no encoder estimates — check: the drive is powered; CAN H/L wired to it "
                    f"and the bus terminated (120 Ω at both ends); axis.config.can.node_id = {ids[i]}; "
                    "odrv.can.config.baud_rate equal to the link's bit rate")

        def cleared(fb: WheelFeedback, i: int, since: Since) -> bool:
            return since.status(fb, i) and fb.axis_error[i] == 0

        def not_cleared(fb: WheelFeedback, i: int, since: Since) -> str:
            if not since.status(fb, i):
                return "no heartbeat after Clear_Errors (the drive stopped sending)"
            return (f"axis error {error_names(int(fb.axis_error[i]))} is still reported after Clear_Errors — "
                    "its cause is still there: read the motor/encoder/controller errors with odrivetool "
                    "(dump_errors(odrv0)) and fix it")

        def closed_loop(fb: WheelFeedback, i: int, since: Since) -> bool:
            return since.status(fb, i) and self.wheel_ready(fb, i)

        def not_closed_loop(fb: WheelFeedback, i: int, since: Since) -> str:
            err = int(fb.axis_error[i])
            what = (f"did not enter CLOSED_LOOP_CONTROL (heartbeat: {state_name(int(fb.axis_state[i]))}, "
                    f"axis error {error_names(err)})")
            if err & AxisError.WATCHDOG_TIMER_EXPIRED:
                return (what + " — its CAN watchdog expired: is axis.config.watchdog_timeout shorter than the "
                        "control period, or the bus too loaded to deliver the commands?")
            return (what + " — is the motor calibrated and the encoder ready (motor.config.pre_calibrated and "
                    "encoder.config.pre_calibrated, or a start-up calibration)? Try "
                    "`odrv0.axis0.requested_state = AXIS_STATE_CLOSED_LOOP_CONTROL` in odrivetool")

        def lost_closed_loop(fb: WheelFeedback, i: int, since: Since) -> str:
            return (f"left CLOSED_LOOP_CONTROL while fed a zero torque every control period (heartbeat: "
                    f"{state_name(int(fb.axis_state[i]))}, axis error {error_names(int(fb.axis_error[i]))})")

        return [
            Step("presence", done=present, problem=absent, wall_clock=True),
            Step("clear errors", done=cleared, problem=not_cleared,
                 frames=lambda i: [message(ids[i], CLEAR_ERRORS), message(ids[i], SET_CONTROLLER_MODE, mode),
                                   message(ids[i], SET_INPUT_TORQUE, zero)]),
            Step("closed loop", done=closed_loop, problem=not_closed_loop, arms=True,
                 frames=lambda i: [message(ids[i], SET_INPUT_TORQUE, zero),
                                   message(ids[i], SET_AXIS_STATE, closed)]),
            Step("watchdog", done=closed_loop, problem=lost_closed_loop),
        ]

    def probe_frame(self, msg: can.Message) -> ProbeFrame | None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd or len(msg.data) != 8:
            return None
        node, cmd = split_id(msg.arbitration_id)
        if cmd == HEARTBEAT:
            err, state, motor, encoder, ctrl, _traj = decode_heartbeat(msg.data)
            flags = [n for n, f in (("motor", motor), ("encoder", encoder), ("controller", ctrl)) if f]
            summary = f"{state_name(state)}, axis error {error_names(err)}"
            if flags:
                summary += f", {'/'.join(flags)} error flag"
            return ProbeFrame(node, "heartbeat", summary, err)
        if cmd == GET_ENCODER_ESTIMATES:
            pos, vel = decode_encoder_estimates(msg.data)
            return ProbeFrame(node, "encoder", f"pos {pos:.3f} rev, vel {vel:.3f} rev/s")
        return None
    def decode_command(self, msg: can.Message, out_motor_Nm: list[float]) -> int:
        """Set_Input_Torque (0x00E, float32 N·m) of a configured axis."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return REJECT_FRAME_TYPE
        index = {arbitration_id(w.node_id, SET_INPUT_TORQUE): i for i, w in enumerate(self._wheels)}
        i = index.get(msg.arbitration_id)
        if i is None:
            return REJECT_UNKNOWN_ID
        if msg.dlc != FRAME_LENGTH[SET_INPUT_TORQUE] or len(msg.data) != msg.dlc:
            return REJECT_DLC
        t = decode_input_torque(msg.data)
        if not math.isfinite(t):
            return REJECT_VALUE
        out_motor_Nm[i] = t
        return 1 << i
