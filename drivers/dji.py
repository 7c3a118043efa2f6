"""DJI RoboMaster C620 ESC with M3508 motors (also C610/M2006 with other full-scale values).

Frames (1 Mbit/s, standard ids, big-endian):

* command 0x200: 4 × int16 current for ESC ids 1..4 (bytes 0–1 id 1, …, 6–7 id 4); 0x1FF likewise for ids 5..8.
  −16384..16384 ↔ −20..20 A on a C620.
* feedback 0x200 + id (id 1..8), 1 kHz: rotor angle u16 0..8191 (one rotor revolution, wraps), rotor speed
  int16 [rpm], actual current int16 (command scale), temperature u8 [°C], byte 7 unused.

The angle and speed are the rotor's: use the gearbox ratio as ``WheelConfig.gear_ratio`` and the torque
constant at the rotor as ``WheelConfig.torque_constant`` (:func:`m3508_wheel` does it for an M3508).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import can

from drivers.protocol import (
    REJECT_DLC,
    REJECT_FRAME_TYPE,
    REJECT_NODE,
    REJECT_UNKNOWN_ID,
    REJECT_VALUE,
    MotorProtocol,
    ProbeFrame,
    ProtocolConfigError,
    Since,
    Step,
)
from drivers.wheel import WheelConfig, WheelFeedback

COMMAND_ID_1_4 = 0x200
COMMAND_ID_5_8 = 0x1FF
FEEDBACK_ID_BASE = 0x200
MIN_ESC_ID, MAX_ESC_ID = 1, 8

#: Encoder counts per rotor revolution.
ANGLE_COUNTS = 8192
#: C620 current command range: ±16384 ↔ ±20 A. (C610: ±10000 ↔ ±10 A.)
C620_FULL_SCALE_RAW = 16384
C620_FULL_SCALE_A = 20.0
#: M3508 gearbox reduction (3591/187 ≈ 19.2) and the datasheet torque constant at its output [N·m/A].
M3508_GEAR_RATIO = 3591.0 / 187.0
M3508_OUTPUT_TORQUE_CONSTANT = 0.3

_TAU = 2.0 * math.pi
_TURN = float(ANGLE_COUNTS)  # as floats: an int expression above 256 would make a new object each time
_HALF_TURN = _TURN / 2.0
_RAD_PER_COUNT = _TAU / ANGLE_COUNTS
_RAD_S_PER_RPM = _TAU / 60.0
#: Unwrapping uses the reported speeds only across gaps shorter than this [s].
_SPEED_AIDED_MAX_GAP_S = 0.5

_I16 = struct.Struct(">h")
_COMMAND = struct.Struct(">hhhh")
_FEEDBACK_U8 = struct.Struct(">HhhBx")


def m3508_wheel(node_id: int, direction: int = 1, extra_ratio: float = 1.0) -> WheelConfig:
    """A :class:`WheelConfig` for an M3508 (C620 ESC id ``node_id``) driving a wheel through ``extra_ratio``."""
    return WheelConfig(
        node_id=node_id,
        gear_ratio=M3508_GEAR_RATIO * extra_ratio,
        direction=direction,
        torque_constant=M3508_OUTPUT_TORQUE_CONSTANT / M3508_GEAR_RATIO,
    )


def command_id(esc_id: int) -> int:
    """0x200 for ESC ids 1..4, 0x1FF for 5..8."""
    assert MIN_ESC_ID <= esc_id <= MAX_ESC_ID
    return COMMAND_ID_1_4 if esc_id <= 4 else COMMAND_ID_5_8


def command_slot(esc_id: int) -> int:
    """Index 0..3 of the int16 carrying ``esc_id`` in its command frame."""
    return (esc_id - 1) % 4


def feedback_id(esc_id: int) -> int:
    assert MIN_ESC_ID <= esc_id <= MAX_ESC_ID
    return FEEDBACK_ID_BASE + esc_id


def current_to_raw(
    current_A: float, full_scale_raw: int = C620_FULL_SCALE_RAW, full_scale_A: float = C620_FULL_SCALE_A
) -> int:
    """Command value for ``current_A``, rounded toward zero (never more current than asked) and clamped to
    ±full_scale_raw (non-finite → 0)."""
    if not math.isfinite(current_A):
        return 0
    raw = int(current_A * full_scale_raw / full_scale_A)
    return max(-full_scale_raw, min(full_scale_raw, raw))


def raw_to_current(
    raw: int, full_scale_raw: int = C620_FULL_SCALE_RAW, full_scale_A: float = C620_FULL_SCALE_A
) -> float:
    return raw * full_scale_A / full_scale_raw


def encode_command(c1: int, c2: int, c3: int, c4: int) -> bytes:
    """Payload of a 0x200/0x1FF frame (raw int16 currents)."""
    return _COMMAND.pack(c1, c2, c3, c4)


def decode_command(data: bytes | bytearray) -> tuple[int, int, int, int]:
    return _COMMAND.unpack_from(data)


def pack_feedback(buf: bytearray, angle: int, rpm: int, current: int, temperature: int) -> None:
    """Write a feedback payload (angle 0..8191, rpm and current int16, temperature 0..255) into ``buf``."""
    _FEEDBACK_U8.pack_into(buf, 0, angle, rpm, current, temperature)


def encode_feedback(angle: int, rpm: int, current: int, temperature: int) -> bytes:
    return _FEEDBACK_U8.pack(angle, rpm, current, temperature)


def decode_feedback(data: bytes | bytearray) -> tuple[int, int, int, int]:
    """(angle 0..65535 as sent, rpm, current raw, temperature °C)."""
    return _FEEDBACK_U8.unpack_from(data)


def _feedback_fields(data: bytes | bytearray) -> tuple[float, float, float, float]:
    """:func:`decode_feedback` as whole-number floats, read byte by byte: struct would make an int object for
    every field above 256 (the hot path's allocations); floats come from CPython's free list."""
    angle = data[0] * 256.0 + data[1]
    rpm = data[2] * 256.0 + data[3]
    current = data[4] * 256.0 + data[5]
    if rpm >= 32768.0:
        rpm -= 65536.0
    if current >= 32768.0:
        current -= 65536.0
    return angle, rpm, current, float(data[6])


def _round(x: float) -> float:
    """round(x) (half to even) as a float, without an int object."""
    return x - math.remainder(x, 1.0)


def _raw_toward_zero(t: float, raw_per_Nm: float, Nm_per_raw: float, lim: float) -> float:
    """The command step for torque ``t`` (finite): the largest |r| ≤ ``lim`` with |r|·``Nm_per_raw`` ≤ |t| (in float
    arithmetic, as :meth:`DJIProtocol.decode_command` reads it back), with the sign of ``t``; a float, no int object.

    Rounding toward zero: the drive never gets more torque than was asked (rounding to nearest sent 1.0 N·m at the
    supervisor's limit as 1.000122 N·m). ``t · raw_per_Nm`` is within a few ulp of the exact quotient, so its
    integer part is the answer or off by one step either way; the two products check it.
    """
    a = t if t >= 0.0 else -t
    x = a * raw_per_Nm
    r = lim if x >= lim else x - math.fmod(x, 1.0)  # trunc(x), exact
    if r * Nm_per_raw > a:
        r -= 1.0
    elif r < lim and (r + 1.0) * Nm_per_raw <= a:
        r += 1.0
    return r if t >= 0.0 else -r


def _put_i16_be(buf: bytearray, offset: int, value: float) -> None:
    """Write the whole-number float ``value`` (−32768..32767) as a big-endian int16, as ``>h`` would."""
    if value < 0.0:
        value += 65536.0
    hi = value // 256.0
    buf[offset] = int(hi)  # 0..255: CPython's cached small ints, nothing allocated
    buf[offset + 1] = int(value - hi * 256.0)


class DJIProtocol(MotorProtocol):
    """C620-class ESCs commanded in current; torque ↔ current via each wheel's torque constant.

    Parameters
    ----------
    full_scale_raw, full_scale_current_A : int, float
        The command scale: ±full_scale_raw ↔ ±full_scale_current_A (C620: 16384 ↔ 20 A). A command beyond the
        full scale is sent as the full scale (what the field can carry); the torque limit itself is the safety
        supervisor's (see :class:`~drivers.protocol.MotorProtocol`). A torque is sent as the command step
        rounded toward zero: the current commanded never exceeds the torque asked for (so a torque the
        supervisor clamped to its limit is not sent above it).
    realtime_stamps : bool
        See :class:`~drivers.protocol.MotorProtocol`: the default of ``speed_aided_unwrap``.
    speed_aided_unwrap : bool or None
        Use the reported speed and bus timestamps to count whole turns lost in a feedback gap (default: when
        ``realtime_stamps``); off, the shortest-way rule alone (exact while the rotor turns < ½ rev between
        frames).
    """

    name = "dji"
    node_ids = range(MIN_ESC_ID, MAX_ESC_ID + 1)  # feedback ids 0x201..0x208
    node_id_name = "ESC id"

    def __init__(
        self,
        full_scale_raw: int = C620_FULL_SCALE_RAW,
        full_scale_current_A: float = C620_FULL_SCALE_A,
        realtime_stamps: bool = True,
        speed_aided_unwrap: bool | None = None,
    ) -> None:
        super().__init__(realtime_stamps)
        #: recover whole rotor turns hidden by a feedback gap from the reported speed and the frames' bus
        #: timestamps; only valid where those timestamps are the drive's clock (not in a lockstep simulation)
        self.speed_aided_unwrap = self.realtime_stamps if speed_aided_unwrap is None else bool(speed_aided_unwrap)
        if not (isinstance(full_scale_raw, int) and 0 < full_scale_raw <= 32767):
            raise ProtocolConfigError(f"dji: full_scale_raw must be an int in 1..32767, got {full_scale_raw!r}")
        if not (math.isfinite(full_scale_current_A) and full_scale_current_A > 0.0):
            raise ProtocolConfigError(f"dji: full_scale_current_A must be > 0, got {full_scale_current_A!r}")
        self._full_scale_raw = full_scale_raw
        self._full_scale_f = float(full_scale_raw)
        self._A_per_raw = full_scale_current_A / full_scale_raw
        self._raw_limit = full_scale_raw  # the command field's range, not a torque limit
        self._tx: list[can.Message] = []
        self._slots: list[tuple[bytearray, int, float, float]] = []  # (frame data, byte offset, raw/N·m, N·m/raw)
        self._Nm_per_raw: list[float] = []  # per wheel: motor torque of one command step
        self._index: dict[int, int] = {}
        self._torque_constant: list[float] = []
        self._rpm_limit: list[float] = []  # per wheel [rpm at the rotor], from WheelConfig.max_speed
        # multi-turn unwrapping state, per wheel (whole numbers as floats: no int objects in the cycle)
        self._count: list[float] = []
        self._prev_raw: list[float] = []
        self._prev_rpm: list[float] = []
        self._prev_t: list[float] = []

    def _configure(self, wheels: tuple[WheelConfig, ...]) -> None:
        for w in wheels:
            if w.torque_constant is None:
                raise ProtocolConfigError(
                    f"dji: wheel with ESC id {w.node_id} needs torque_constant [N·m/A at the rotor]"
                    " (M3508: 0.3 / (3591/187) ≈ 0.0156)"
                )
        frames: dict[int, can.Message] = {}
        for w in sorted(wheels, key=lambda w: w.node_id):
            cid = command_id(w.node_id)
            if cid not in frames:
                frames[cid] = can.Message(arbitration_id=cid, is_extended_id=False, data=bytearray(8))
        self._tx = [frames[c] for c in sorted(frames, reverse=True)]  # 0x200 first
        self._Nm_per_raw = [self._A_per_raw * w.torque_constant for w in wheels]  # type: ignore[operator]
        self._slots = [
            (frames[command_id(w.node_id)].data, 2 * command_slot(w.node_id), 1.0 / q, q)
            for w, q in zip(wheels, self._Nm_per_raw)
        ]
        self._torque_constant = [float(w.torque_constant) for w in wheels]  # type: ignore[arg-type]
        self._rpm_limit = [w.max_motor_speed / _RAD_S_PER_RPM for w in wheels]
        self._index = {feedback_id(w.node_id): i for i, w in enumerate(wheels)}
        n = len(wheels)
        self._count = [0.0] * n
        self._prev_raw = [-1.0] * n
        self._prev_rpm = [0.0] * n
        self._prev_t = [math.nan] * n

    def reset(self) -> None:
        n = self.n_wheels  # in place: compiled_codec() handed these lists out
        self._count[:] = [0.0] * n
        self._prev_raw[:] = [-1.0] * n
        self._prev_rpm[:] = [0.0] * n
        self._prev_t[:] = [math.nan] * n

    def compiled_codec(self) -> tuple[object, ...] | None:
        self._require_configured()
        return (1, self._index, self._rpm_limit, self._count, self._prev_raw, self._prev_rpm, self._prev_t,
                self._torque_constant, self._tx, self._slots, self.speed_aided_unwrap, self._full_scale_f,
                self._A_per_raw, float(self._raw_limit), float(ANGLE_COUNTS), _TURN, _HALF_TURN,
                _SPEED_AIDED_MAX_GAP_S, _RAD_PER_COUNT, _RAD_S_PER_RPM, FEEDBACK_ID_BASE + MIN_ESC_ID,
                FEEDBACK_ID_BASE + MAX_ESC_ID)

    def torque_messages(self, torques_motor_Nm: Sequence[float]) -> list[can.Message]:
        lim = float(self._raw_limit)
        slots = self._slots
        n = len(slots)
        assert len(torques_motor_Nm) >= n
        i = 0
        while i < n:  # (floats and a while loop: nothing allocated)
            data, offset, raw_per_Nm, Nm_per_raw = slots[i]
            t = torques_motor_Nm[i]
            raw = _raw_toward_zero(t, raw_per_Nm, Nm_per_raw, lim) if math.isfinite(t) else 0.0
            _put_i16_be(data, offset, raw)
            i += 1
        return self._tx

    def decode(self, msg: can.Message, out: WheelFeedback) -> int:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return REJECT_FRAME_TYPE
        arb = msg.arbitration_id
        i = self._index.get(arb)
        if i is None:
            if FEEDBACK_ID_BASE + MIN_ESC_ID <= arb <= FEEDBACK_ID_BASE + MAX_ESC_ID:
                return REJECT_NODE
            return REJECT_UNKNOWN_ID
        data = msg.data
        if msg.dlc != 8 or len(data) != 8:
            return REJECT_DLC
        raw, rpm, current, temperature = _feedback_fields(data)  # whole numbers, as floats
        lim = self._rpm_limit[i]
        fs = self._full_scale_f  # (a float: −int would make an int object per frame)
        # every field is an integer of its range by construction; plausible is narrower: the angle within one
        # rotor turn, the speed within the configured limit, the current within the command scale
        if raw >= ANGLE_COUNTS or not -lim <= rpm <= lim or not -fs <= current <= fs:
            return REJECT_VALUE
        t = msg.timestamp
        prev = self._prev_raw[i]
        if prev < 0:
            self._count[i] = raw
        else:
            d = raw - prev  # shortest way round: (−4096, 4096]
            if d > _HALF_TURN:
                d -= _TURN
            elif d <= -_HALF_TURN:
                d += _TURN
            dt = t - self._prev_t[i]
            if self.speed_aided_unwrap and 0.0 < dt < _SPEED_AIDED_MAX_GAP_S:
                # whole turns missed during a gap: the mean reported speed says how far the rotor went
                expected = (rpm + self._prev_rpm[i]) * (ANGLE_COUNTS / 120.0) * dt
                d += _TURN * _round((expected - d) / _TURN)
            self._count[i] += d
        self._prev_raw[i] = raw
        self._prev_rpm[i] = rpm
        self._prev_t[i] = t
        out.motor_pos[i] = self._count[i] * _RAD_PER_COUNT
        out.motor_vel[i] = rpm * _RAD_S_PER_RPM
        out.motor_torque[i] = current * self._A_per_raw * self._torque_constant[i]
        out.temperature[i] = temperature
        out.stamp[i] = t
        out.fresh[i] = True
        out.motion_count[i] = out.motion_count.item(i) + 1.0
        return i

    def startup_messages(self) -> list[can.Message]:
        """A zero-current command (the C620 needs no set-up: it applies the first command it gets)."""
        return self.stop_messages()

    def stop_messages(self) -> list[can.Message]:
        """A zero-current command frame per command id in use."""
        self._require_configured()
        return [can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=bytes(8)) for m in self._tx]

    def feedback_ids(self) -> tuple[int, ...]:
        return tuple(self._index)

    # ---- bring-up and probing --------------------------------------------------------------------

    def bring_up_steps(self) -> list[Step]:
        """DJI bring-up: every ESC's feedback id (0x200 + id) is on the bus.

        A C620 has no state to set: it applies every current command it gets (:attr:`commands_arm`), and the
        bring-up's zero-current commands at the control rate keep its ~100 ms command timeout from cutting
        the output while the loop starts.
        """
        self._require_configured()
        ids = [w.node_id for w in self._wheels]

        def present(fb: WheelFeedback, i: int, since: Since) -> bool:
            return bool(fb.motion_count[i] > 0)

        def absent(fb: WheelFeedback, i: int, since: Since) -> str:
            return (f"no feedback frame 0x{feedback_id(ids[i]):03X} — check: the ESC is powered (its LED blinks); "
                    f"CAN H/L wired to it and the bus terminated (120 Ω at both ends); its ESC id is {ids[i]} "
                    "(the green LED blinks the id; set it in the ESC's ID-setting mode with its button); "
                    "the link at 1 Mbit/s")

        return [Step("presence", done=present, problem=absent, wall_clock=True)]

    def probe_frame(self, msg: can.Message) -> ProbeFrame | None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd or len(msg.data) != 8:
            return None
        esc = msg.arbitration_id - FEEDBACK_ID_BASE
        if not MIN_ESC_ID <= esc <= MAX_ESC_ID:
            return None
        angle, rpm, current, temperature = decode_feedback(msg.data)
        return ProbeFrame(esc, "feedback", f"angle {angle}, {rpm} rpm, current {raw_to_current(current):.2f} A, "
                          f"{temperature} °C")

    def cycle_frames(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        return (8,) * len(self._tx), (8,) * self.n_wheels

    def decode_command(self, msg: can.Message, out_motor_Nm: list[float]) -> int:
        """A 0x200 / 0x1FF current command: the slot of every configured ESC it carries, in motor N·m."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
            return REJECT_FRAME_TYPE
        arb = msg.arbitration_id
        wheels = [(i, w) for i, w in enumerate(self._wheels) if command_id(w.node_id) == arb]
        if not wheels:
            return REJECT_UNKNOWN_ID
        if msg.dlc != 8 or len(msg.data) != 8:
            return REJECT_DLC
        raw = _COMMAND.unpack_from(msg.data)
        mask = 0
        for i, w in wheels:
            out_motor_Nm[i] = raw[command_slot(w.node_id)] * self._Nm_per_raw[i]
            mask |= 1 << i
        return mask
