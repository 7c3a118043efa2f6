"""An in-process CAN bus for HIL: python-can's interface, preallocated frames, no copies per receiver.

python-can's ``virtual`` bus deep-copies every frame for every receiver (``copy.deepcopy`` per ``send``),
and a third bus for the CAN log made a third copy and woke a notifier thread on every frame. This bus is
the same idea — every bus opened on one channel name receives what the others send — built for a 1 kHz
loop:

* each bus has a pool of preallocated :class:`can.Message` slots; ``send`` copies the frame's fields into a
  free slot of every other bus on the channel (a copy of 8 bytes and a few attributes, nothing allocated);
* ``recv`` hands out the slot itself: **the message is valid until the next** ``recv`` **on the same bus**
  (then the slot goes back to the pool). Everything in this project decodes a frame at once; code that
  keeps frames must copy them (:func:`hil.emulator.clone_message`);
* a full pool (a receiver that stopped reading) drops the frame for that receiver only and counts it
  (:attr:`InProcessBus.overruns`), as a CAN controller's receive FIFO would: the sender never blocks or
  raises (python-can's virtual bus with a bounded queue makes the sender raise);
* a channel may carry a :class:`FrameLog`: every frame sent is recorded in a preallocated ring, and written
  to a python-can log writer after the run, or from a background thread once the ring is half full.

The deques used are atomic under the GIL, so a plant thread and the loop's thread may send and receive on
their own buses concurrently. ``recv`` with a timeout polls (0.1 ms sleeps): the loop itself never waits.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can

from firmware_py.framelog import FrameRing, RingWriter

_lock = threading.Lock()
_channels: dict[str, _Channel] = {}


class _Channel:
    __slots__ = ("buses", "log", "name")

    def __init__(self, name: str) -> None:
        self.name = name
        self.buses: tuple[InProcessBus, ...] = ()  # replaced (not mutated) on join/leave: senders iterate a snapshot
        self.log: FrameLog | None = None


def _channel(name: str) -> _Channel:
    with _lock:
        ch = _channels.get(name)
        if ch is None:
            ch = _channels[name] = _Channel(name)
        return ch


class InProcessBus(can.BusABC):
    """python-can bus connecting every bus opened on the same channel name in this process.

    Parameters
    ----------
    channel : str
        Channel name; buses on the same name hear each other.
    receive_own_messages : bool
        Also receive the frames this bus sends.
    preserve_timestamps : bool
        Keep the sender's ``timestamp`` (a lockstep HIL stamps simulated time); otherwise stamp ``time.time()``
        at send, as python-can's virtual bus does.
    pool_size : int
        Preallocated receive slots (frames received but not yet read, at most).
    """

    def __init__(
        self,
        channel: str = "omni-dsc",
        *,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        pool_size: int = 2048,
        **kwargs: Any,
    ) -> None:
        if pool_size < 2:
            raise ValueError(f"pool_size must be ≥ 2, got {pool_size}")
        self._ch = _channel(str(channel))
        self._name = str(channel)
        self.channel_info = f"in-process bus {channel!r}"
        self._own = bool(receive_own_messages)
        self._preserve = bool(preserve_timestamps)
        self._pool: deque[can.Message] = deque(
            can.Message(data=bytearray(8), is_extended_id=False, check=False) for _ in range(pool_size)
        )
        self._rx: deque[can.Message] = deque()
        self._held: can.Message | None = None
        self._overruns = 0.0
        self._time = time.time
        super().__init__(channel=channel, **kwargs)
        self._closed = False
        self._log_ring: FrameRing | None = None
        with _lock:
            self._ch.buses = (*self._ch.buses, self)
            if self._ch.log is not None:
                self._log_ring = self._ch.log.ring()

    # ---- python-can interface ------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the channel: copied into a slot of every other bus (and the log), at once."""
        if self._closed:
            raise can.CanOperationError("the in-process bus is shut down")
        ts = msg.timestamp if self._preserve else self._time()
        buses = self._ch.buses
        n = len(buses)
        i = 0
        while i < n:  # (while: no iterator object per frame)
            b = buses[i]
            i += 1
            if b is not self or self._own:
                b._deliver(msg, ts, self._name)
        ring = self._log_ring
        if ring is not None:
            log = self._ch.log
            if log is not None:
                ring.record(msg, ts, log.next_seq())
                if ring.written - ring.read > ring.half:
                    log.half_full()

    def _deliver(self, msg: can.Message, ts: float, channel: str) -> None:
        pool = self._pool
        if not pool:
            self._overruns += 1.0
            return
        slot = pool.popleft()
        slot.timestamp = ts
        slot.arbitration_id = msg.arbitration_id
        slot.is_extended_id = msg.is_extended_id
        slot.is_remote_frame = msg.is_remote_frame
        slot.is_error_frame = msg.is_error_frame
        slot.is_fd = msg.is_fd
        slot.bitrate_switch = msg.bitrate_switch
        slot.error_state_indicator = msg.error_state_indicator
        slot.dlc = msg.dlc
        slot.channel = channel
        slot.is_rx = True
        slot.data[:] = msg.data  # in place for equal lengths (every frame of this project is 8 bytes or 0)
        self._rx.append(slot)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None after ``timeout`` [s] (None: wait for ever; 0: do not wait).

        The returned message is this bus's slot: valid until the next ``recv`` on this bus.
        """
        held = self._held
        if held is not None:
            self._held = None
            self._pool.append(held)
        rx = self._rx
        filtered = self._filters is not None
        if rx:
            msg = rx.popleft()
            if not filtered or self._matches_filters(msg):
                self._held = msg
                return msg
            self._pool.append(msg)
        if timeout is not None and timeout <= 0.0:
            if filtered:
                return self._next_matching()
            return None
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            msg = self._next_matching() if filtered else (rx.popleft() if rx else None)
            if msg is not None:
                self._held = msg
                return msg
            if end is not None:
                left = end - time.perf_counter()
                if left <= 0.0:
                    return None
                time.sleep(min(left, 1e-4))
            else:
                time.sleep(1e-4)

    def _next_matching(self) -> can.Message | None:
        rx = self._rx
        while rx:
            msg = rx.popleft()
            if self._matches_filters(msg):
                self._held = msg
                return msg
            self._pool.append(msg)
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True  # (recv is overridden; kept for BusABC's contract)

    def shutdown(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._closed = True
        with _lock:
            ch = self._ch
            ch.buses = tuple(b for b in ch.buses if b is not self)
            if not ch.buses and ch.log is None:
                _channels.pop(ch.name, None)
        super().shutdown()

    # ---- extras --------------------------------------------------------------------------------------

    @property
    def overruns(self) -> int:
        """Frames this bus missed because its pool was full (it did not read for too long)."""
        return int(self._overruns)

    @property
    def pending(self) -> int:
        """Frames received and not yet read."""
        return len(self._rx)


class FrameLog(RingWriter):
    """Every frame sent on one in-process channel, recorded as it is sent, written out later.

    Each bus on the channel records what it sends into a preallocated ring of its own
    (:class:`firmware_py.framelog.FrameRing`: a few array stores, nothing allocated, no lock: one sending thread
    per bus). Frames reach ``listener`` (a python-can log writer) in send order from :meth:`flush`: at
    :meth:`close`, and — once a ring is three quarters full (a long run) — from a background thread started
    then, at normal priority (:class:`firmware_py.framelog.RingWriter`, the robot's bus log's writer too). A ring
    sized for the run (:func:`firmware_py.resources.frame_log_capacity`) means no logging thread at all: the log
    is written after the loop has ended. A frame that finds its ring full is counted in :attr:`dropped`; the
    sender never blocks.

    Parameters
    ----------
    channel : str
        The in-process channel whose frames are logged.
    listener : can.Listener
        Receives every frame (a new :class:`can.Message` each) in send order; stopped by :meth:`close`.
    capacity : int
        Ring size per sending bus, in frames (≈ 35 bytes each).
    """

    def __init__(self, channel: str, listener: can.Listener, capacity: int = 1 << 18) -> None:
        super().__init__(listener, capacity)
        self._ch = _channel(str(channel))
        with _lock:
            if self._ch.log is not None:
                raise RuntimeError(f"channel {channel!r} already has a frame log")
            self._ch.log = self
            for bus in self._ch.buses:
                bus._log_ring = self.ring()

    def close(self) -> None:
        """Detach from the channel, write what is left, stop the listener (idempotent)."""
        if self.closed:
            return
        with _lock:
            if self._ch.log is self:
                self._ch.log = None
                for bus in self._ch.buses:
                    bus._log_ring = None
            if not self._ch.buses:
                _channels.pop(self._ch.name, None)
        super().close()


# --------------------------------------------------------------------------------------------------
# For hil/runner.py: the in-process buses and the CAN log of a run
# --------------------------------------------------------------------------------------------------


def open_virtual(transport: str, channel: str, **kw: Any) -> can.BusABC:
    """A bus of an in-process HIL run: ``inproc`` (this module) or ``python-can`` (its virtual bus)."""
    if transport == "inproc":
        return InProcessBus(channel, **kw)
    from drivers.bus import open_bus

    return open_bus("virtual", channel, **kw)
