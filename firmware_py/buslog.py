"""The CAN log of a run from the run's one bus: no second handle, no notifier thread, nothing allocated per frame.

A second bus on the same channel to listen to it fails on adapters that allow one handle (PCAN, slcan, serial,
most USB adapters on Windows) and costs a thread beside the loop. Instead :class:`BusLog` wraps the bus the
runtime uses (:class:`LoggedBus`, a python-can bus): a frame sent is recorded where it is sent, a frame received
where the loop reads it — into a preallocated :class:`~firmware_py.framelog.FrameRing`, written to the log
(:class:`firmware_py.results.CanLog`: the format by suffix, streamed under the partial name, renamed when
complete) by the :class:`~firmware_py.framelog.RingWriter` after the run, or by its background thread once the
ring is three quarters full (a run longer than the ring was sized for).

The log is what the runtime saw, in the order it saw it: its own frames (Tx) and every frame it read (Rx). A
frame the bus filtered out (the protocol's kernel filters) or that was still queued when the run ended is not
in it. One thread uses the bus (the loop's: bring-up, cycles and stop sequence run on it).
"""

from __future__ import annotations

import time
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.canlog import open_can_log
from firmware_py.framelog import FrameRing, RingWriter
from firmware_py.results import CanLog

__all__ = ["BusLog", "LoggedBus"]


class LoggedBus(can.BusABC):
    """``bus`` with every frame sent and received recorded into ``ring`` (the bus is not closed here).

    Parameters
    ----------
    bus : can.BusABC
        The open bus of the run.
    writer : RingWriter
        Numbers the frames; started in the background when the ring fills.
    stamp_sent : bool
        Sent frames keep their own ``timestamp`` (a lockstep run stamps the simulated time); otherwise they are
        stamped with the wall clock at send (``time.time()``: the clock of python-can's receive timestamps).
    """

    def __init__(self, bus: can.BusABC, writer: RingWriter, *, stamp_sent: bool = False) -> None:
        self.wrapped = bus
        self._writer = writer
        self.ring: FrameRing = writer.ring()
        self._stamp_sent = bool(stamp_sent)
        self._send = bus.send  # bound once (binding per call would allocate)
        self._recv = bus.recv
        self._time = time.time
        self.channel_info = getattr(bus, "channel_info", "")
        super().__init__(channel=getattr(bus, "channel", None))

    # the protocol's filters go to the wrapped bus (kernel/hardware filters where it has them)
    def set_filters(self, filters: Any = None) -> None:
        if hasattr(self, "wrapped"):
            self.wrapped.set_filters(filters)
        self._filters = None  # (this wrapper filters nothing itself: the wrapped bus's recv did)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus, then record the frame (a send that raises put nothing on the bus)."""
        self._send(msg, timeout)
        ts = msg.timestamp if self._stamp_sent else self._time()
        w = self._writer
        ring = self.ring
        ring.record(msg, ts, w.next_seq(), True)
        if ring.written - ring.read > ring.half:
            w.half_full()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The wrapped bus's next frame, recorded as it is read (its receive timestamp)."""
        msg = self._recv(timeout)
        if msg is not None:
            w = self._writer
            ring = self.ring
            ring.record(msg, msg.timestamp, w.next_seq(), False)
            if ring.written - ring.read > ring.half:
                w.half_full()
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True  # (recv is overridden; kept for BusABC's contract)

    @property
    def state(self) -> can.BusState:
        return self.wrapped.state

    def fileno(self) -> int:
        return self.wrapped.fileno()

    def flush_tx_buffer(self) -> None:
        self.wrapped.flush_tx_buffer()

    def shutdown(self) -> None:
        """This wrapper only (the wrapped bus belongs to whoever opened it)."""
        super().shutdown()


class BusLog:
    """The CAN log of a run into ``path``, from ``bus`` itself: use :attr:`bus` for the run (a context manager).

    Parameters
    ----------
    bus : can.BusABC
        The run's open bus; :attr:`bus` is it wrapped (:class:`LoggedBus`). Not closed here.
    path : Path
        The log file; its suffix picks the format. Written as its partial name until :meth:`stop`.
    capacity : int
        Frames the ring holds before the background writer starts at three quarters
        (:func:`firmware_py.resources.frame_log_capacity` of the frames a run sends and reads).
    stamp_sent : bool
        As :class:`LoggedBus`.
    """

    def __init__(self, bus: can.BusABC, path: Path, capacity: int, *, stamp_sent: bool = False) -> None:
        self.path = Path(path)
        self.log = CanLog(self.path, open_can_log)
        self.writer = RingWriter(self.log, capacity)
        self.bus = LoggedBus(bus, self.writer, stamp_sent=stamp_sent)
        self._stopped = False
        self._error: str | None = None

    @property
    def error(self) -> str | None:
        """Why the log is incomplete (None: complete, at :attr:`path`, once stopped)."""
        return self._error if self._stopped else self.log.error

    def stop(self) -> str | None:
        """Write the recorded frames, close and rename the log; returns :attr:`error`. Idempotent.

        The bus stays usable (frames after this are not logged)."""
        if self._stopped:
            return self._error
        self._stopped = True
        try:
            self.writer.close()
            self._error = self.log.close()
            if self._error is None and self.writer.dropped:
                self._error = f"{self.path}: {self.writer.dropped} frames did not fit the log's ring"
        finally:
            self.bus.shutdown()
        return self._error

    def __enter__(self) -> BusLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
