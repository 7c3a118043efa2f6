"""What the motor-driver emulators share: a bus, a plant, a clock given by the caller, a fault hook.

An emulator stands in for the robot's three motor drivers on the bus. It answers command frames as the
real driver would (:meth:`MotorDriverEmulator.handle`), sends the driver's cyclic frames when they are due
(:meth:`~MotorDriverEmulator.tick`) or at once (:meth:`~MotorDriverEmulator.feedback_now`, for a lockstep
clock), and sets the wheel torques on the plant. Integrating the plant is the caller's job. Time is always
passed in (``now`` [s]), so the same emulator runs against wall time or a simulated clock.

Registry: :data:`EMULATORS` maps a protocol name to its emulator, as :data:`drivers.protocol.PROTOCOLS`.
"""

from __future__ import annotations

import heapq
import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from typing import ClassVar, Protocol

import can

from drivers.wheel import WheelConfig
from firmware_py.config import Config


class Plant(Protocol):
    """What an emulator needs from the plant (wheel side: rad, rad/s, N·m)."""

    def wheel_angles(self) -> Sequence[float]: ...

    def wheel_speeds(self) -> Sequence[float]: ...

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None: ...


#: Fault hook: called with a copy of every outgoing frame (the hook may keep or modify it) and the time;
#: returns the frames to put on the bus as ``(send_time, frame)`` pairs. ``[]`` drops the frame,
#: ``[(now, frame)]`` passes it, a later ``send_time`` delays it (sent by the first ``tick``/``handle``/
#: ``feedback_now`` at or after that time), several pairs duplicate it, a changed frame corrupts it.
FrameHook = Callable[[can.Message, float], Iterable[tuple[float, can.Message]]]


def clone_message(msg: can.Message) -> can.Message:
    """An independent copy of ``msg`` (its own data buffer)."""
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=msg.dlc,
        data=bytearray(msg.data),
        is_fd=msg.is_fd,
        is_rx=msg.is_rx,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
        check=False,
    )


class MotorDriverEmulator(ABC):
    """Base of the motor-driver emulators.

    Parameters
    ----------
    bus : can.BusABC
        The emulator's own bus (the robot side's other end); not closed by the emulator.
    plant : Plant
        Receives the wheel torques, provides the wheel angles and speeds.
    wheels : sequence of WheelConfig
        The three drives, as configured on the robot side (node id, gear ratio, direction, torque constant).
    frame_hook : FrameHook or None
        Fault injection on outgoing frames; None sends them unchanged (and without copying).

    Attributes
    ----------
    wheel_torques : list of float
        The torques last set on the plant [N·m, wheel side].
    rx, tx, ignored, dropped : int
        Frames handled, sent, not for this emulator (or not emulated), and not sent (send failed).
    """

    #: Protocol name, as in :data:`EMULATORS`.
    name: ClassVar[str] = ""
    #: the drives send a status frame at a fixed rate that the bus's periodic tasks can carry
    #: (``periodic_heartbeat=True`` constructor option)
    periodic_status: ClassVar[bool] = False

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        wheels: Sequence[WheelConfig],
        *,
        frame_hook: FrameHook | None = None,
    ) -> None:
        wheels = tuple(wheels)
        if len(wheels) != 3:
            raise ValueError(f"{self.name} emulator: the plant has 3 wheels, got {len(wheels)} drive configs")
        ids = [w.node_id for w in wheels]
        if len(set(ids)) != 3:
            raise ValueError(f"{self.name} emulator: node ids must be distinct, got {ids}")
        self.bus = bus
        self.plant = plant
        self.wheels: tuple[WheelConfig, ...] = wheels
        self.frame_hook = frame_hook
        self.wheel_torques = [0.0, 0.0, 0.0]
        self.rx = 0
        self.tx = 0
        self.ignored = 0
        self.dropped = 0
        self._pending: list[tuple[float, int, can.Message]] = []
        self._seq = 0
        #: added to ``now`` in the timestamp of every frame sent: a realtime plant passes the drivers' clock as
        #: time since its start and sets this to that start on the bus timestamps' clock (time.time())
        self.stamp_offset = 0.0
        #: frames are never stamped earlier than this (a lockstep bring-up runs before t = 0 and stamps 0:
        #: CAN log formats keep times from the log's start, and a lockstep log's times are the loop's)
        self.stamp_floor = -math.inf

    # ---- public ----------------------------------------------------------------------------------

    def handle(self, msg: can.Message, now: float) -> bool:
        """Act on one received frame at time ``now``; False if it is not for these drivers."""
        self._flush(now)
        self.rx += 1
        if self._handle(msg, now):
            return True
        self.ignored += 1
        return False

    def tick(self, now: float) -> None:
        """Send the cyclic frames that are due at ``now`` and run the drivers' timeouts."""
        self._flush(now)
        self._tick(now)

    def feedback_now(self, now: float) -> None:
        """Send one motion-feedback frame per wheel immediately (lockstep clock)."""
        self._flush(now)
        self._feedback_now(now)

    def pump(self, now: float, max_frames: int = 10_000) -> int:
        """Handle every frame already queued on the bus (at time ``now``), then :meth:`tick`.

        Returns the number of frames read.
        """
        recv = self.bus.recv
        n = 0
        while n < max_frames:
            msg = recv(0.0)
            if msg is None:
                break
            self.handle(msg, now)
            n += 1
        self.tick(now)
        return n

    @classmethod
    def config_options(cls, cfg: Config, lockstep: bool) -> dict[str, object]:
        """Constructor options from the configuration's ``hil:`` (and ``estimator:``) sections.

        ``lockstep``: one feedback per cycle from :meth:`feedback_now`, no cyclic motion feedback.
        """
        return {}

    def status_text(self) -> str:
        """The drives' state in a few words, for a status line ("" if there is nothing to say)."""
        return ""

    @property
    def cyclic_motion(self) -> bool:
        """The drives send their motion feedback by themselves at a fixed rate (else: :meth:`feedback_now`)."""
        return False

    @abstractmethod
    def is_torque_command(self, msg: can.Message) -> bool:
        """True if ``msg`` is a torque (current) command to one of these drives, whatever its payload."""

    @property
    def pending(self) -> int:
        """Frames held back by the fault hook, not yet sent."""
        return len(self._pending)

    # ---- for subclasses --------------------------------------------------------------------------

    @abstractmethod
    def _handle(self, msg: can.Message, now: float) -> bool:
        """Protocol-specific part of :meth:`handle`."""

    @abstractmethod
    def _tick(self, now: float) -> None:
        """Protocol-specific part of :meth:`tick`."""

    @abstractmethod
    def _feedback_now(self, now: float) -> None:
        """Protocol-specific part of :meth:`feedback_now`."""

    def _set_wheel_torque(self, i: int, tau: float) -> None:
        """Set wheel ``i``'s torque [N·m]; the plant hears of it only when a torque changes."""
        t = self.wheel_torques
        if t[i] != tau:
            t[i] = tau
            self.plant.set_wheel_torques(t[0], t[1], t[2])

    def _emit(self, msg: can.Message, now: float) -> None:
        """Send ``msg`` (stamped ``now`` — when it was sampled — or :attr:`stamp_floor` if later) through the fault
        hook, if any; a frame the hook delays is stamped with the time it is sent (its arrival on the bus)."""
        msg.timestamp = (now if now >= self.stamp_floor else self.stamp_floor) + self.stamp_offset
        hook = self.frame_hook
        if hook is None:
            self._send(msg)
            return
        for when, out in hook(clone_message(msg), now):
            if when <= now:
                self._send(out)
            else:
                self._seq += 1
                heapq.heappush(self._pending, (when, self._seq, out))

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
            self.tx += 1
        except can.CanError:
            self.dropped += 1

    def _flush(self, now: float) -> None:
        pending = self._pending
        while pending and pending[0][0] <= now:
            when, _, msg = heapq.heappop(pending)
            msg.timestamp = (when if when >= self.stamp_floor else self.stamp_floor) + self.stamp_offset
            self._send(msg)


class CyclicSchedule:
    """A frame stream at a fixed rate: due at t0, t0 + T, …; after a stall it restarts from now."""

    __slots__ = ("next", "period")

    #: Tolerance on "due" [s], so that a caller's clock of k·T is not late by float rounding.
    EPS = 1e-9

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz >= 0.0:
            raise ValueError(f"a cyclic rate must be >= 0 Hz (0 = off), got {rate_hz!r}")
        self.period = 1.0 / rate_hz if rate_hz > 0.0 else 0.0
        self.next: float | None = None

    def due(self, now: float) -> bool:
        if self.period == 0.0:
            return False
        nxt = self.next
        if nxt is None or now + self.EPS >= nxt:
            nxt = now if nxt is None else nxt
            nxt += self.period
            if nxt + self.EPS <= now:  # more than one period late: do not burst, restart the schedule
                nxt = now + self.period
            self.next = nxt
            return True
        return False


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------

#: Protocol name -> (module, class) of its emulator.
EMULATORS: dict[str, tuple[str, str]] = {
    "odrive": ("hil.odrive_emulator", "ODriveEmulator"),
    "dji": ("hil.dji_emulator", "DJIEmulator"),
}


def emulator_class(name: str) -> type[MotorDriverEmulator]:
    """The emulator registered for protocol ``name`` (ValueError naming the choices if none)."""
    try:
        module_name, class_name = EMULATORS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"no motor-driver emulator for protocol {name!r}; choose one of: {', '.join(sorted(EMULATORS))}"
        ) from None
    cls = getattr(importlib.import_module(module_name), class_name)
    assert issubclass(cls, MotorDriverEmulator)
    return cls


def get_emulator(
    name: str, bus: can.BusABC, plant: Plant, wheels: Sequence[WheelConfig], **options: object
) -> MotorDriverEmulator:
    """A new emulator of protocol ``name`` (options: see each emulator class)."""
    return emulator_class(name)(bus, plant, wheels, **options)
