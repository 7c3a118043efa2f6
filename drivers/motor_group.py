"""Three wheel drives on one bus: send three torques, collect three feedbacks per cycle.

The group knows the wheels' gear ratios and directions and nothing of the protocol but its interface
(:class:`~drivers.protocol.MotorProtocol`): it never branches on the protocol's name.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from types import TracebackType

import can
import numpy as np
from can.bus import BusABC

from drivers import compiled
from drivers.protocol import REJECT_REASONS, MotorProtocol
from drivers.wheel import WheelConfig, WheelFeedback


def bus_filters_in_kernel(bus: can.BusABC) -> bool:
    """True if ``bus.set_filters`` reaches the kernel or hardware (python-can otherwise filters in software).

    A bus that wraps another (``bus.wrapped``: the run's CAN log, firmware_py/buslog.py) filters as that one."""
    bus = getattr(bus, "wrapped", bus)
    return type(bus)._apply_filters is not BusABC._apply_filters


class MotorGroup:
    """The robot's wheel drives as one device.

    Parameters
    ----------
    bus : can.BusABC
        An open bus (the group does not close it).
    protocol : MotorProtocol
        Not yet configured; the group configures it with ``wheels``.
    wheels : sequence of WheelConfig
        One per wheel, in wheel order.
    clock : callable
        Monotonic seconds; ``collect`` deadlines and ``feedback.rx_time`` are on this clock.
    kernel_filters : bool or None
        Install the protocol's feedback-id filters with ``bus.set_filters``. ``None``: only where the bus
        filters in the kernel/hardware (socketcan), so that on other buses foreign frames still reach the
        decoder and are counted as rejected instead of vanishing in python-can's software filter.
    send_timeout : float
        Passed to ``bus.send`` in the cycle [s]; a frame that cannot be queued in time is counted as dropped.
    max_drain : int
        Once every wheel is fresh, ``collect`` reads at most this many further frames already queued (enough
        for the backlog of a stall of ~0.1 s at 4 frames/ms: older frames must not be left for the next cycle).
    pure_python : bool
        Run the cycle in Python even where the compiled one is built (tests compare the two).

    Attributes
    ----------
    feedback : WheelFeedback
        Latest measurements (preallocated; read ``feedback.angle``, ``feedback.speed``, …).
    tx, rx, rejected, dropped : int
        Frames sent, received, rejected by the decoder, and not sent (send failed).
    command_frames : int
        Torque-command frames sent since the group was made (the cycle's and any the bring-up sends itself;
        never reset): a lockstep plant in another process counts the same frames to know when a cycle is complete.
    reject_counts : list of int
        Rejected frames per reason, indexed by ``-code`` (see :data:`drivers.protocol.REJECT_REASONS`).

    The cycle (:meth:`send_torques`, :meth:`collect`, :meth:`handle`) allocates nothing of its own: no iterator
    objects, no numpy scalars, counters kept as floats (what the bus itself allocates is the bus's: python-can's
    socketcan ``recv`` makes a new Message per frame).

    Where ``drivers/_codec.c`` was built and the protocol provides its tables (``compiled_codec()``), the cycle
    runs compiled (:attr:`compiled` True): the same decode, conversion and encoding, bit for bit, with the
    python-can bus called as here. The Python below is the reference and the fallback.
    """

    def __init__(
        self,
        bus: can.BusABC,
        protocol: MotorProtocol,
        wheels: Sequence[WheelConfig],
        *,
        clock: Callable[[], float] = time.monotonic,
        kernel_filters: bool | None = None,
        send_timeout: float = 0.0,
        max_drain: int = 512,
        pure_python: bool = False,
    ) -> None:
        protocol.configure(wheels)
        self.bus = bus
        self.protocol = protocol
        self.wheels: tuple[WheelConfig, ...] = protocol.wheels
        n = len(self.wheels)
        self.feedback = WheelFeedback(n)
        self._clock = clock
        self._send_timeout = send_timeout
        self._max_drain = max_drain
        self._torque_scale = [w.torque_scale for w in self.wheels]
        self._speed_scale = [w.speed_scale for w in self.wheels]
        self._inv_torque_scale = [1.0 / s for s in self._torque_scale]
        self._tau_motor = [0.0] * n
        self._seen_count = [0.0] * n
        self._seen = [False] * n
        self._n = n
        self._recv = bus.recv  # bound once (binding it per call would allocate)
        self._send = bus.send
        #: when set, every frame sent gets this timestamp (a lockstep HIL stamps its simulated time)
        self.tx_timestamp: float | None = None
        # counters as floats: an int above 256 is a new object each time it changes
        self._tx = self._rx = self._rejected = self._dropped = 0.0
        self._reject_counts = [0.0] * len(REJECT_REASONS)
        self._command_frames = 0.0  # (not reset by reset_counters)
        self._scratch = [0.0] * n  # decode_command's output when send_reliably classifies a frame
        if kernel_filters is None:
            kernel_filters = bus_filters_in_kernel(bus)
        self.kernel_filters = bool(kernel_filters)
        if self.kernel_filters:
            bus.set_filters(protocol.can_filters())
        cc = None if pure_python else compiled.c
        codec = protocol.compiled_codec() if cc is not None else None
        #: the compiled cycle (drivers/_codec.c), or None; it counts the frames of the cycle, the group the others
        self._core = (cc.GroupCore(codec, self.feedback, self._speed_scale, self._torque_scale, self._seen_count,
                                   clock, self._reject_counts, can.CanError)
                      if cc is not None and codec is not None else None)
        self._on_reject: Callable[[can.Message, int], None] | None = None

    # ---- context manager: always stop ------------------------------------------------------------

    def __enter__(self) -> MotorGroup:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ---- counters ---------------------------------------------------------------------------------

    @property
    def compiled(self) -> bool:
        """The cycle runs compiled (drivers/_codec.c)."""
        return self._core is not None

    @property
    def on_reject(self) -> Callable[[can.Message, int], None] | None:
        """When set, called with every rejected frame and its code (the bring-up notes unconfigured node ids)."""
        return self._on_reject

    @on_reject.setter
    def on_reject(self, fn: Callable[[can.Message, int], None] | None) -> None:
        self._on_reject = fn
        if self._core is not None:
            self._core.on_reject = fn

    @property
    def tx(self) -> int:
        return int(self._tx + (self._core.tx if self._core is not None else 0.0))

    @property
    def rx(self) -> int:
        return int(self._rx + (self._core.rx if self._core is not None else 0.0))

    @property
    def command_frames(self) -> int:
        return int(self._command_frames)

    @property
    def rejected(self) -> int:
        return int(self._rejected + (self._core.rejected if self._core is not None else 0.0))

    @property
    def dropped(self) -> int:
        return int(self._dropped + (self._core.dropped if self._core is not None else 0.0))

    @property
    def reject_counts(self) -> list[int]:
        return [int(c) for c in self._reject_counts]

    # ---- convenience views -----------------------------------------------------------------------

    @property
    def n_wheels(self) -> int:
        return len(self.wheels)

    @property
    def angle(self) -> np.ndarray:
        """Wheel angles [rad] (the feedback array itself)."""
        return self.feedback.angle

    @property
    def speed(self) -> np.ndarray:
        """Wheel speeds [rad/s] (the feedback array itself)."""
        return self.feedback.speed

    # ---- the cycle -------------------------------------------------------------------------------

    def send_torques(self, tau_wheel: Sequence[float]) -> int:
        """Command wheel torques [N·m]; returns the number of frames sent (failures counted as dropped)."""
        core = self._core
        if core is not None:
            sent: int = core.send(tau_wheel, self._send, self._send_timeout, self.tx_timestamp)
            self._command_frames += sent
            return sent
        tm = self._tau_motor
        inv = self._inv_torque_scale
        n = self._n
        i = 0
        while i < n:  # (while loops: no iterator objects in the cycle)
            tm[i] = tau_wheel[i] * inv[i]
            i += 1
        send = self._send
        timeout = self._send_timeout
        sent = 0
        ts = self.tx_timestamp
        msgs = self.protocol.torque_messages(tm)
        m = len(msgs)
        i = 0
        while i < m:
            msg = msgs[i]
            i += 1
            if ts is not None:
                msg.timestamp = ts
            try:
                send(msg, timeout)
                sent += 1
            except can.CanError:
                self._dropped += 1.0
        self._tx += sent
        self._command_frames += sent
        return sent

    def handle(self, msg: can.Message) -> int:
        """Decode one received frame; returns the wheel index or a negative reject code."""
        core = self._core
        if core is not None:
            return core.handle(msg)  # type: ignore[no-any-return]
        self._rx += 1.0
        fb = self.feedback
        i = self.protocol.decode(msg, fb)
        if i < 0:
            self._rejected += 1.0
            self._reject_counts[-i] += 1.0
            if self._on_reject is not None:
                self._on_reject(msg, i)
            return i
        count = fb.motion_count.item(i)  # (.item: a Python float, not a numpy scalar object)
        if count != self._seen_count[i]:  # a motion frame (not a status frame): convert to the wheel side
            self._seen_count[i] = count
            s = self._speed_scale[i]
            fb.angle[i] = fb.motor_pos.item(i) * s
            fb.speed[i] = fb.motor_vel.item(i) * s
            fb.torque[i] = fb.motor_torque.item(i) * self._torque_scale[i]
            fb.rx_time[i] = self._clock()
        return i

    def handle_command(self, msg: can.Message, tau_wheel: np.ndarray) -> int:
        """Decode a torque command frame (offline, e.g. a CAN log) into wheel torques [N·m], in place.

        The inverse of :meth:`send_torques` through the same wheel configs; wheels the frame does not carry keep
        their value. Returns the bit mask of the wheels written (bit i: wheel i), or a negative reject code.
        """
        tm = self._tau_motor
        n = self.protocol.decode_command(msg, tm)
        if n > 0:
            for i in range(len(tm)):
                tau_wheel[i] = tm[i] * self._torque_scale[i]
        return n

    def poll(self, timeout: float | None) -> int | None:
        """Read and decode at most one frame; None if none arrived within ``timeout`` [s]."""
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        return self.handle(msg)

    def collect(self, deadline: float) -> bool:
        """Read frames until every wheel has fresh motion feedback or ``clock() >= deadline``.

        Clears ``feedback.fresh`` first. Once all wheels are fresh, frames already queued are read too (up
        to ``max_drain``) so that the latest values win and no backlog builds up.

        Returns
        -------
        bool
            True if every wheel got fresh feedback.
        """
        core = self._core
        if core is not None:
            return core.collect(self._recv, deadline, self._max_drain)  # type: ignore[no-any-return]
        fb = self.feedback
        fb.fresh.fill(False)
        seen = self._seen
        n = self._n
        i = 0
        while i < n:
            seen[i] = False
            i += 1
        missing = n
        recv = self._recv
        clock = self._clock
        drained = 0
        while True:
            if missing:
                timeout = deadline - clock()
                if timeout < 0.0:
                    timeout = 0.0
            else:
                if drained >= self._max_drain:
                    break
                drained += 1
                timeout = 0.0
            msg = recv(timeout)
            if msg is None:
                if not missing or timeout == 0.0:
                    break
                continue
            i = self.handle(msg)
            if i >= 0 and not seen[i] and fb.fresh[i]:
                seen[i] = True
                missing -= 1
        return missing == 0

    # ---- set-up and shutdown ---------------------------------------------------------------------

    def ready(self) -> bool:
        """Every drive reports that it applies torque commands (ODrive: closed loop, no error)."""
        fb = self.feedback
        ready = self.protocol.wheel_ready
        return all(ready(fb, i) for i in range(self.n_wheels))

    def startup(self, timeout: float | None = None) -> bool:
        """Send the protocol's start-up frames; with ``timeout`` [s], then read feedback until :meth:`ready`.

        Returns :meth:`ready` (without ``timeout``: as known from frames read so far).
        """
        for msg in self.protocol.startup_messages():
            self.send_reliably(msg)
        if timeout is not None:
            end = self._clock() + timeout
            while not self.ready():
                left = end - self._clock()
                if left <= 0.0:
                    break
                self.poll(min(left, 0.01))
        return self.ready()

    def stop(self) -> None:
        """Zero the torques and disable the drives (protocol's stop frames); safe to call repeatedly."""
        for msg in self.protocol.stop_messages():
            self.send_reliably(msg)

    def reset_counters(self) -> None:
        self._tx = self._rx = self._rejected = self._dropped = 0.0
        if self._core is not None:
            self._core.tx = self._core.rx = self._core.rejected = self._core.dropped = 0.0
        for i in range(len(self._reject_counts)):
            self._reject_counts[i] = 0.0

    def send_reliably(self, msg: can.Message, timeout: float = 0.1) -> bool:
        """Send outside the cycle, retrying a full transmit queue for up to ``timeout`` [s]."""
        if self.tx_timestamp is not None:
            msg.timestamp = self.tx_timestamp
        end = self._clock() + timeout
        while True:
            try:
                self.bus.send(msg, 0.01)
                self._tx += 1.0
                if self.protocol.decode_command(msg, self._scratch) > 0:  # e.g. a bring-up step's zero torque
                    self._command_frames += 1.0
                return True
            except can.CanError:
                if self._clock() >= end:
                    self._dropped += 1.0
                    return False
                time.sleep(0.001)
