"""Three DJI C620 ESCs with M3508 motors in front of the plant.

Emulated, per ESC:

* current from its int16 slot of the 0x200 (ids 1..4) or 0x1FF (ids 5..8) command, clamped to ±full scale;
  frames of another DLC than 8 are ignored; motor torque = current · torque_constant;
* no command for ``command_timeout_s`` (about 100 ms on a C620): the current drops to zero;
* feedback 0x200 + id at ``feedback_rate_hz``: rotor angle 0..8191 (13 bits per rotor revolution, wraps),
  rotor speed [rpm] rounded to an integer, the current being applied (an ideal current loop), temperature;
* measurement noise (``hil.pos_noise_counts``, ``hil.vel_noise``, as the ODrive emulator takes them): Gaussian,
  added before the quantisation, so the frames carry it as a C620's would — the angle noise in the C620's own
  angle counts (8192 per rotor revolution), the speed noise given in rotor rev/s and sent ×60 in rpm, then
  rounded to the whole count / rpm (:mod:`hil.noise`: seeded, the batched evaluator draws the same samples).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import can

from drivers import dji
from drivers.wheel import WheelConfig
from firmware_py.config import Config
from hil.emulator import CyclicSchedule, FrameHook, MotorDriverEmulator, Plant
from hil.noise import NormalStream

_TAU = 2.0 * math.pi
_I16_MAX = 32767


class DJIEmulator(MotorDriverEmulator):
    """Three C620 ESCs answering the DJI RoboMaster CAN protocol.

    Parameters
    ----------
    bus, plant, wheels, frame_hook
        See :class:`~hil.emulator.MotorDriverEmulator`; ``wheels[i].node_id`` is the ESC id (1..8) and
        ``wheels[i].torque_constant`` [N·m/A at the rotor] is required.
    feedback_rate_hz : float
        Feedback rate per ESC (0 = off; lockstep runs use :meth:`feedback_now`).
    command_timeout_s : float
        Without a command for this long the ESC outputs zero current (0 disables the timeout).
    temperature_C : int
        Reported temperature [°C].
    full_scale_raw, full_scale_current_A : int, float
        ±full_scale_raw ↔ ±full_scale_current_A (C620: 16384 ↔ 20 A).
    pos_noise_counts : float
        Standard deviation of Gaussian noise on the rotor angle [C620 angle counts, 8192 per rotor revolution;
        before it is truncated to a whole count].
    vel_noise_rev_s : float
        Standard deviation of Gaussian noise on the rotor speed [rev/s; reported ×60 in rpm, before rounding].
    seed : int or None
        Seed of the noise generator.
    """

    name = "dji"

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        wheels: Sequence[WheelConfig],
        *,
        feedback_rate_hz: float = 1000.0,
        command_timeout_s: float = 0.1,
        temperature_C: int = 30,
        full_scale_raw: int = dji.C620_FULL_SCALE_RAW,
        full_scale_current_A: float = dji.C620_FULL_SCALE_A,
        pos_noise_counts: float = 0.0,
        vel_noise_rev_s: float = 0.0,
        seed: int | None = None,
        frame_hook: FrameHook | None = None,
    ) -> None:
        super().__init__(bus, plant, wheels, frame_hook=frame_hook)
        for w in self.wheels:
            if not dji.MIN_ESC_ID <= w.node_id <= dji.MAX_ESC_ID:
                raise ValueError(f"dji emulator: ESC id must be 1..8, got {w.node_id}")
            if w.torque_constant is None:
                raise ValueError(f"dji emulator: ESC id {w.node_id} needs a torque_constant [N·m/A]")
        if not command_timeout_s >= 0.0:
            raise ValueError(f"dji emulator: command_timeout_s must be >= 0, got {command_timeout_s!r}")
        if not 0 <= temperature_C <= 255:
            raise ValueError(f"dji emulator: temperature_C must be 0..255, got {temperature_C!r}")
        if not (pos_noise_counts >= 0.0 and vel_noise_rev_s >= 0.0):
            raise ValueError("dji emulator: noise standard deviations must be >= 0")
        self.command_timeout_s = command_timeout_s
        self.temperature_C = int(temperature_C)
        self.pos_noise_counts = pos_noise_counts
        self.vel_noise_rpm = 60.0 * vel_noise_rev_s
        self.full_scale_raw = int(full_scale_raw)
        self._A_per_raw = full_scale_current_A / full_scale_raw
        self._noise = NormalStream(seed)
        self._feedback = CyclicSchedule(feedback_rate_hz)
        #: per ESC, public for tests and fault models: the raw current being applied
        self.current_raw = [0] * 3
        self._last_cmd = [math.nan] * 3
        groups: dict[int, list[tuple[int, int]]] = {}
        for i, w in enumerate(self.wheels):
            groups.setdefault(dji.command_id(w.node_id), []).append((i, dji.command_slot(w.node_id)))
        self._groups = groups
        self._rev_per_rad = [w.gear_ratio * w.direction / _TAU for w in self.wheels]
        self._wheel_Nm_per_raw = [
            self._A_per_raw * w.torque_constant * w.torque_scale  # type: ignore[operator]
            for w in self.wheels
        ]
        self._fb_msgs = [
            can.Message(arbitration_id=dji.feedback_id(w.node_id), is_extended_id=False, data=bytearray(8))
            for w in self.wheels
        ]

    @classmethod
    def config_options(cls, cfg: Config, lockstep: bool) -> dict[str, object]:
        h = cfg.hil
        return {"feedback_rate_hz": 0.0 if lockstep else h.encoder_rate_hz,
                "command_timeout_s": h.watchdog_timeout_s or 0.1,
                "pos_noise_counts": h.pos_noise_counts, "vel_noise_rev_s": h.vel_noise, "seed": h.seed}

    @property
    def cyclic_motion(self) -> bool:
        return self._feedback.period > 0.0

    @property
    def currents_A(self) -> list[float]:
        """Currents being applied [A]."""
        return [r * self._A_per_raw for r in self.current_raw]

    def is_torque_command(self, msg: can.Message) -> bool:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        return msg.arbitration_id in self._groups

    def _handle(self, msg: can.Message, now: float) -> bool:
        if msg.is_extended_id or msg.is_error_frame or msg.is_fd or msg.is_remote_frame:
            return False
        group = self._groups.get(msg.arbitration_id)
        if group is None or len(msg.data) != 8:
            return False
        values = dji.decode_command(msg.data)
        fs = self.full_scale_raw
        for i, slot in group:
            self.current_raw[i] = max(-fs, min(fs, values[slot]))
            self._last_cmd[i] = now
            self._apply(i)
        return True

    def _apply(self, i: int) -> None:
        self._set_wheel_torque(i, self.current_raw[i] * self._wheel_Nm_per_raw[i])

    def _tick(self, now: float) -> None:
        timeout = self.command_timeout_s
        if timeout > 0.0:
            for i in range(3):
                if self.current_raw[i] != 0 and now - self._last_cmd[i] > timeout:
                    self.current_raw[i] = 0
                    self._apply(i)
        if self._feedback.due(now):
            self._feedback_now(now)

    def _feedback_now(self, now: float) -> None:
        angles = self.plant.wheel_angles()
        speeds = self.plant.wheel_speeds()
        for i in range(3):
            k = self._rev_per_rad[i]
            counts = angles[i] * k * dji.ANGLE_COUNTS
            rpm = speeds[i] * k * 60.0
            if self.pos_noise_counts > 0.0:  # the order of hil/noise.py: angle, then speed
                counts += self.pos_noise_counts * self._noise.next()
            if self.vel_noise_rpm > 0.0:
                rpm += self.vel_noise_rpm * self._noise.next()
            angle = math.floor(counts) % dji.ANGLE_COUNTS
            rpm = max(-_I16_MAX, min(_I16_MAX, round(rpm)))
            dji.pack_feedback(self._fb_msgs[i].data, angle, rpm, self.current_raw[i], self.temperature_C)
            self._emit(self._fb_msgs[i], now)
