"""Three ODrive axes (firmware 0.5.x CANSimple) in front of the plant.

Emulated, per axis:

* the axis state machine: IDLE (1) at power-on; Set_Axis_State CLOSED_LOOP_CONTROL (8) enters closed loop
  unless an axis error is latched (as the firmware, which drops straight back to IDLE); IDLE leaves it;
  states that are not in the DBC's table set ``INVALID_STATE`` and go IDLE; every new state request first
  clears ``INVALID_STATE`` (``Axis::run_state_machine_loop``: "auto-clear any invalid state error");
  calibration and other states are not emulated (the request is ignored);
* Clear_Errors clears the axis error (the state is unchanged); Set_Controller_Mode sets control/input mode.
  (The firmware's Clear_Errors clears every axis of the board, ``odrv.clear_errors()``; which wheels share a
  board is not known here, so each axis is its own board.) A *persistent* fault (:meth:`inject_error` with
  ``persistent=True``: its cause is still there, e.g. an encoder unplugged) is set again at the next tick
  after a Clear_Errors, as the firmware's per-cycle checks do;
* torque: the last Set_Input_Torque, applied only in CLOSED_LOOP_CONTROL with control mode TORQUE_CONTROL
  (other control modes are not emulated: zero torque), clamped to ``torque_limit_Nm`` (the drive's own limit);
  input mode is recorded, every input mode acts as PASSTHROUGH; a non-finite torque sets ``MOTOR_FAILED`` and
  the axis goes IDLE. The input torque is kept across states, as ``Controller::input_torque_`` is: an axis
  that enters closed loop applies the last torque it was sent (the bring-up sends zero before it asks);
* cyclic Get_Encoder_Estimates and Heartbeat (rates settable, 0 = off), and the RTR request for encoder
  estimates; position quantised to ``cpr`` counts per motor revolution, optional Gaussian noise (before the
  quantisation; :mod:`hil.noise`: seeded, the batched evaluator draws the same samples);
* the CAN watchdog (``axis.config.watchdog_timeout``): if not fed for ``watchdog_timeout_s`` the axis error
  ``WATCHDOG_TIMER_EXPIRED`` (0x800) is set, in any state (as ``Axis::watchdog_check``), and a closed-loop axis
  goes IDLE. Firmware 0.5.x feeds it on every frame addressed to the axis (``CANSimple::do_command``);
  ``watchdog_feed_any_frame=False`` feeds it only on Set_Input_Torque (and on entering closed loop).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import can

from drivers import odrive as od
from drivers.wheel import WheelConfig
from firmware_py.config import Config
from hil.emulator import CyclicSchedule, FrameHook, MotorDriverEmulator, Plant
from hil.noise import NormalStream

_IDLE = int(od.AxisState.IDLE)
_CLOSED_LOOP = int(od.AxisState.CLOSED_LOOP_CONTROL)
_TORQUE_CONTROL = int(od.ControlMode.TORQUE_CONTROL)
_KNOWN_STATES = frozenset(int(s) for s in od.AxisState)
_WATCHDOG_TIMER_EXPIRED = int(od.AxisError.WATCHDOG_TIMER_EXPIRED)
_MOTOR_FAILED = int(od.AxisError.MOTOR_FAILED)
_INVALID_STATE = int(od.AxisError.INVALID_STATE)
#: the frames an axis sends (the DBC's "Sender: ODrive_Axis"), as data frames
_AXIS_SENT = frozenset({od.HEARTBEAT, od.GET_ENCODER_ESTIMATES})
_TAU = 2.0 * math.pi
_F32 = struct.Struct("<f")  # the first signal of a frame, read however short the rest is
_U32 = struct.Struct("<I")


class ODriveEmulator(MotorDriverEmulator):
    """Three ODrive axes answering CANSimple frames.

    Parameters
    ----------
    bus, plant, wheels, frame_hook
        See :class:`~hil.emulator.MotorDriverEmulator`; ``wheels[i].node_id`` is ``axis.config.can.node_id``.
    encoder_rate_hz, heartbeat_rate_hz : float
        Cyclic Get_Encoder_Estimates and Heartbeat rates (0 = off; lockstep runs use :meth:`feedback_now`).
    watchdog_timeout_s : float or None
        CAN watchdog timeout [s]; None or 0 disables it (``enable_watchdog = False``).
    watchdog_feed_any_frame : bool
        True: every frame to the axis feeds the watchdog (firmware 0.5.x); False: only torque commands.
    cpr : int
        Encoder counts per motor revolution (position quantisation).
    pos_noise_counts, vel_noise_rev_s : float
        Standard deviations of Gaussian noise on position [counts, before quantisation] and velocity [rev/s].
    seed : int or None
        Seed of the noise generator (:class:`hil.noise.NormalStream`).
    torque_limit_Nm : float
        The axis' torque limit [N·m, motor].
    control_mode : int
        Control mode at power-on (the ODrive default is POSITION_CONTROL: start-up must switch to torque).
    """

    name = "odrive"
    periodic_status = True

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        wheels: Sequence[WheelConfig],
        *,
        encoder_rate_hz: float = 1000.0,
        heartbeat_rate_hz: float = 10.0,
        watchdog_timeout_s: float | None = None,
        watchdog_feed_any_frame: bool = True,
        cpr: int = 8192,
        pos_noise_counts: float = 0.0,
        vel_noise_rev_s: float = 0.0,
        seed: int | None = None,
        torque_limit_Nm: float = math.inf,
        control_mode: int = od.ControlMode.POSITION_CONTROL,
        frame_hook: FrameHook | None = None,
        periodic_heartbeat: bool = False,
    ) -> None:
        super().__init__(bus, plant, wheels, frame_hook=frame_hook)
        if periodic_heartbeat and frame_hook is not None:
            raise ValueError("odrive emulator: periodic_heartbeat needs frame_hook=None (faults act per frame)")
        for w in self.wheels:
            if w.node_id > od.MAX_NODE_ID:
                raise ValueError(f"odrive emulator: node_id must be 0..{od.MAX_NODE_ID}, got {w.node_id}")
        if not (isinstance(cpr, int) and cpr > 0):
            raise ValueError(f"odrive emulator: cpr must be a positive integer, got {cpr!r}")
        if watchdog_timeout_s is not None and not watchdog_timeout_s >= 0.0:
            raise ValueError(f"odrive emulator: watchdog_timeout_s must be >= 0, got {watchdog_timeout_s!r}")
        if not (pos_noise_counts >= 0.0 and vel_noise_rev_s >= 0.0):
            raise ValueError("odrive emulator: noise standard deviations must be >= 0")
        if not torque_limit_Nm > 0.0:
            raise ValueError(f"odrive emulator: torque_limit_Nm must be > 0, got {torque_limit_Nm!r}")
        self.watchdog_timeout_s = watchdog_timeout_s or 0.0
        self.watchdog_feed_any_frame = watchdog_feed_any_frame
        self.cpr = cpr
        self.pos_noise_counts = pos_noise_counts
        self.vel_noise_rev_s = vel_noise_rev_s
        self.torque_limit_Nm = torque_limit_Nm
        self._noise = NormalStream(seed)
        self._encoder = CyclicSchedule(encoder_rate_hz)
        self._heartbeat = CyclicSchedule(heartbeat_rate_hz)
        #: per axis, public for tests and fault models
        self.axis_state = [_IDLE] * 3
        self.axis_error = [0] * 3
        #: faults whose cause stays: set again on every tick (see :meth:`inject_error`)
        self.persistent_error = [0] * 3
        self.control_mode = [int(control_mode)] * 3
        self.input_mode = [int(od.InputMode.PASSTHROUGH)] * 3
        self.input_torque = [0.0] * 3
        self.motor_torques = [0.0] * 3
        self._last_feed = [math.nan] * 3
        self._node_index = {w.node_id: i for i, w in enumerate(self.wheels)}
        self._rev_per_rad = [w.gear_ratio * w.direction / _TAU for w in self.wheels]
        self._enc_msgs = [od.message(w.node_id, od.GET_ENCODER_ESTIMATES, bytearray(8)) for w in self.wheels]
        self._hb_msgs = [od.message(w.node_id, od.HEARTBEAT, bytearray(8)) for w in self.wheels]
        #: heartbeats as the bus's periodic tasks (socketcan: the kernel's broadcast manager sends them on its
        #: own clock, as a drive would); the tick only rewrites their data when state or error change
        self.periodic_heartbeat = periodic_heartbeat
        self._hb_rate = heartbeat_rate_hz
        self._hb_tasks: list[can.ModifiableCyclicTaskABC] = []
        self._hb_sent = [(-1, -1)] * 3

    @classmethod
    def config_options(cls, cfg: Config, lockstep: bool) -> dict[str, object]:
        h = cfg.hil
        return {
            "encoder_rate_hz": 0.0 if lockstep else h.encoder_rate_hz, "heartbeat_rate_hz": h.heartbeat_rate_hz,
            "watchdog_timeout_s": h.watchdog_timeout_s or None, "cpr": cfg.estimator.encoder_cpr,
            "pos_noise_counts": h.pos_noise_counts, "vel_noise_rev_s": h.vel_noise, "seed": h.seed,
        }

    @property
    def cyclic_motion(self) -> bool:
        return self._encoder.period > 0.0

    def status_text(self) -> str:
        return "axes " + ", ".join(
            f"{w.node_id}:{od.state_name(s)}" + (f" 0x{e:x}" if e else "")
            for w, s, e in zip(self.wheels, self.axis_state, self.axis_error))

    # ---- public extras ---------------------------------------------------------------------------

    def is_torque_command(self, msg: can.Message) -> bool:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return False
        node, cmd = od.split_id(msg.arbitration_id)
        return cmd == od.SET_INPUT_TORQUE and node in self._node_index

    def inject_error(self, i: int, code: int, persistent: bool = False) -> None:
        """Latch axis error ``code`` on wheel ``i``'s axis (fault injection): as the firmware, a closed-loop
        axis with an error disarms and goes IDLE; the error is reported in the heartbeat until Clear_Errors.

        ``persistent``: the fault's cause stays (hardware): Clear_Errors clears the word, the next tick sets
        it again, so the axis never re-enters closed loop.
        """
        if not code:
            return
        self.axis_error[i] |= int(code)
        if persistent:
            self.persistent_error[i] |= int(code)
        self.axis_state[i] = _IDLE
        self._apply(i)

    # ---- commands --------------------------------------------------------------------------------

    def _handle(self, msg: can.Message, now: float) -> bool:
        if msg.is_extended_id or msg.is_error_frame or msg.is_fd:
            return False
        node, cmd = od.split_id(msg.arbitration_id)
        i = self._node_index.get(node)
        if i is None:
            return False
        if cmd in _AXIS_SENT and not msg.is_remote_frame:
            # a frame the axis itself transmits (heartbeat, encoder estimates): a CAN controller does not
            # receive its own frames, so it neither feeds the watchdog nor does anything else. On socketcan the
            # kernel's broadcast manager loops this emulator's periodic heartbeats back to its own raw socket.
            return False
        if self.watchdog_feed_any_frame:
            self._last_feed[i] = now
        data = msg.data
        if msg.is_remote_frame:
            if cmd == od.GET_ENCODER_ESTIMATES:
                self._send_encoder(i, now, self.plant.wheel_angles(), self.plant.wheel_speeds())
                return True
            return False
        if cmd == od.SET_INPUT_TORQUE:
            if len(data) < 4:
                return False
            torque = _F32.unpack_from(data)[0]
            self._last_feed[i] = now
            if not math.isfinite(torque):  # NaN reaches the current controller: motor error, disarm
                self.axis_error[i] |= _MOTOR_FAILED
                self.axis_state[i] = _IDLE
                torque = 0.0
            self.input_torque[i] = torque
        elif cmd == od.SET_AXIS_STATE:
            if len(data) < 4:
                return False
            self._request_state(i, _U32.unpack_from(data)[0], now)
        elif cmd == od.CLEAR_ERRORS:
            self.axis_error[i] = 0
        elif cmd == od.SET_CONTROLLER_MODE:
            if len(data) < 8:
                return False
            self.control_mode[i], self.input_mode[i] = od.decode_set_controller_mode(data)
        else:
            return False  # a CANSimple command this emulator does not model
        self._apply(i)
        return True

    def _request_state(self, i: int, requested: int, now: float) -> None:
        self.axis_error[i] &= ~_INVALID_STATE  # the firmware's auto-clear when it takes a request
        if requested == _IDLE:
            self.axis_state[i] = _IDLE
        elif requested == _CLOSED_LOOP:
            if self.axis_error[i] == 0:
                # the input torque is kept (Controller::input_torque_ is not reset on arming)
                self.axis_state[i] = _CLOSED_LOOP
                self._last_feed[i] = now
        elif requested not in _KNOWN_STATES:
            self.axis_error[i] |= _INVALID_STATE
            self.axis_state[i] = _IDLE
        # calibration, homing, lock-in…: not emulated, the request is ignored

    def _apply(self, i: int) -> None:
        tau = 0.0
        if self.axis_state[i] == _CLOSED_LOOP and self.control_mode[i] == _TORQUE_CONTROL:
            lim = self.torque_limit_Nm
            tau = max(-lim, min(lim, self.input_torque[i]))
        self.motor_torques[i] = tau
        self._set_wheel_torque(i, tau * self.wheels[i].torque_scale)

    # ---- cyclic ----------------------------------------------------------------------------------

    def _tick(self, now: float) -> None:
        for i in range(3):
            code = self.persistent_error[i]
            if code and (self.axis_error[i] & code) != code:
                self.inject_error(i, code)
        timeout = self.watchdog_timeout_s
        if timeout > 0.0:
            for i in range(3):
                last = self._last_feed[i]
                if last != last:  # NaN: the first tick is power-on, the watchdog starts full
                    self._last_feed[i] = now
                elif now - last > timeout:
                    self.axis_error[i] |= _WATCHDOG_TIMER_EXPIRED
                    if self.axis_state[i] == _CLOSED_LOOP:
                        self.axis_state[i] = _IDLE
                        self._apply(i)
        if self._encoder.due(now):
            self._feedback_now(now)
        if self.periodic_heartbeat:
            self._update_periodic_heartbeats()
        elif self._heartbeat.due(now):
            for i in range(3):
                buf = self._hb_msgs[i].data
                od.pack_heartbeat(buf, self.axis_error[i] & 0xFFFFFFFF, self.axis_state[i])
                self._emit(self._hb_msgs[i], now)

    def _update_periodic_heartbeats(self) -> None:
        """Start the periodic heartbeat tasks once; rewrite a task's frame when its axis state/error changed."""
        for i in range(3):
            content = (self.axis_error[i] & 0xFFFFFFFF, self.axis_state[i])
            if content == self._hb_sent[i]:
                continue
            self._hb_sent[i] = content
            msg = self._hb_msgs[i]
            od.pack_heartbeat(msg.data, content[0], content[1])
            if len(self._hb_tasks) <= i:
                task = self.bus.send_periodic(msg, 1.0 / self._hb_rate, store_task=True)
                assert isinstance(task, can.ModifiableCyclicTaskABC)
                self._hb_tasks.append(task)
                self.tx += 1
            else:
                self._hb_tasks[i].modify_data(msg)

    def _feedback_now(self, now: float) -> None:
        angles = self.plant.wheel_angles()
        speeds = self.plant.wheel_speeds()
        for i in range(3):
            self._send_encoder(i, now, angles, speeds)

    def _send_encoder(self, i: int, now: float, angles: Sequence[float], speeds: Sequence[float]) -> None:
        k = self._rev_per_rad[i]
        counts = angles[i] * k * self.cpr
        vel = speeds[i] * k
        if self.pos_noise_counts > 0.0:
            counts += self.pos_noise_counts * self._noise.next()  # the order of hil/noise.py
        if self.vel_noise_rev_s > 0.0:
            vel += self.vel_noise_rev_s * self._noise.next()
        od.pack_encoder_estimates(self._enc_msgs[i].data, round(counts) / self.cpr, vel)
        self._emit(self._enc_msgs[i], now)
