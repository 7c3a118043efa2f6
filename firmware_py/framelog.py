"""Frames recorded as they pass, written to a CAN log later: preallocated rings and their one writer.

The CAN log of a run must not cost the loop a second bus handle, a notifier thread or an allocation per frame.
A :class:`FrameRing` records a frame with a few array stores (no object made, no lock: one producing thread
per ring); a :class:`RingWriter` turns the rings' frames back into :class:`can.Message` objects for a
python-can log writer, in the order they were recorded (a sequence number shared by the writer's rings):

* at :meth:`RingWriter.close`, after the run — a ring sized for the run means no logging thread at all;
* from a background thread once a ring is three quarters full (a run longer than its ring was sized for), at
  normal priority on any CPU (a writer inheriting the loop's SCHED_FIFO would take the CPU for a whole flush).

Two users, one design: the robot's bus (:class:`firmware_py.buslog.BusLog`, one ring: every frame the loop
sends and reads on its own bus) and the HIL's in-process channel (:class:`hil.inproc_bus.FrameLog`, one ring
per sending bus). A frame that finds its ring full is counted in :attr:`RingWriter.dropped`; the producer never
blocks.
"""

from __future__ import annotations

import contextlib
import heapq
import os
import threading
import time
from collections.abc import Iterator

import can
import numpy as np

#: flag bits of a recorded frame (FLAG_TX: sent by the bus that recorded it; python-can's ``is_rx`` False)
FLAG_EXT, FLAG_RTR, FLAG_ERR, FLAG_FD, FLAG_BRS, FLAG_ESI, FLAG_TX = 1, 2, 4, 8, 16, 32, 64

__all__ = ["FrameRing", "RingWriter"]


class FrameRing:
    """The frames one producer recorded, in a preallocated ring.

    Indexed by (block, frame within the block) and counted in floats, so :meth:`record` makes no object.

    Parameters
    ----------
    capacity : int
        Frames the ring holds (rounded up to a multiple of 256; ≈ 35 bytes each).
    """

    def __init__(self, capacity: int) -> None:
        nb = max(1, -(-int(capacity) // 256))
        self.capacity = nb * 256
        self._ts = np.zeros((nb, 256))
        self._seq = np.zeros((nb, 256))
        self._id = np.zeros((nb, 256), dtype=np.int64)
        self._flags = np.zeros((nb, 256), dtype=np.uint8)
        self._dlc = np.zeros((nb, 256), dtype=np.uint8)
        self._len = np.zeros((nb, 256), dtype=np.uint8)
        self._data = np.zeros((nb, 256 * 8), dtype=np.uint8)
        self._blocks = [memoryview(self._data[b]) for b in range(nb)]
        self._starts = [8 * j for j in range(256)]
        self._ends = [8 * (j + 1) for j in range(256)]
        self._next = [*range(1, nb), 0]
        self._b = 0
        self._j = 0
        self.written = 0.0  # frames recorded (floats: exact to 2⁵³, no int objects)
        self.read = 0.0  # frames taken by the writer
        self.dropped = 0.0
        self._cap = float(self.capacity)
        self.half = 0.75 * self._cap  # (the writer thread starts at three quarters)

    def record(self, msg: can.Message, ts: float, seq: float, tx: bool = False) -> None:
        """Record ``msg`` stamped ``ts``, ``seq`` its place among the writer's frames (``tx``: sent here)."""
        if self.written - self.read >= self._cap:
            self.dropped += 1.0
            return
        b, j = self._b, self._j
        self._ts[b, j] = ts
        self._seq[b, j] = seq
        self._id[b, j] = msg.arbitration_id
        f = FLAG_TX if tx else 0
        if msg.is_extended_id:
            f |= FLAG_EXT
        if msg.is_remote_frame:
            f |= FLAG_RTR
        if msg.is_error_frame:
            f |= FLAG_ERR
        if msg.is_fd:
            f |= FLAG_FD
        self._flags[b, j] = f
        self._dlc[b, j] = msg.dlc
        data = msg.data
        n = len(data)
        if n == 8:
            self._blocks[b][self._starts[j] : self._ends[j]] = data
        elif 0 < n < 8:
            a = self._starts[j]
            self._blocks[b][a : a + n] = data
        self._len[b, j] = n if n < 8 else 8
        j += 1
        if j == 256:
            j = 0
            self._b = self._next[b]
        self._j = j
        self.written += 1.0  # last: a concurrent reader sees only complete frames

    def take(self) -> Iterator[tuple[float, float, int, int, int, bytes]]:
        """The frames recorded since the last take, oldest first (writer side; allocates as it goes)."""
        end, start = int(self.written), int(self.read)
        for k in range(start, end):
            pos = k % self.capacity
            b, j = divmod(pos, 256)
            ln = int(self._len[b, j])
            yield (float(self._seq[b, j]), float(self._ts[b, j]), int(self._id[b, j]), int(self._flags[b, j]),
                   int(self._dlc[b, j]), bytes(self._data[b, 8 * j : 8 * j + ln]))
            self.read = float(k + 1)


class RingWriter:
    """Writes the frames of its rings to ``listener`` (a python-can log writer) in recording order.

    Parameters
    ----------
    listener : can.Listener
        Receives every frame (a new :class:`can.Message` each) in order; stopped by :meth:`close`.
    capacity : int
        Size of each ring :meth:`ring` makes, in frames.
    """

    def __init__(self, listener: can.Listener, capacity: int = 1 << 18) -> None:
        if capacity < 2:
            raise ValueError(f"capacity must be ≥ 2, got {capacity}")
        self.listener = listener
        self.capacity = int(capacity)
        self.written = 0
        self._rings: list[FrameRing] = []
        self._seq = 0.0
        self._flush_lock = threading.Lock()
        self._closed = False
        self._thread: threading.Thread | None = None

    def ring(self) -> FrameRing:
        """A new ring of this writer (one per producing thread)."""
        r = FrameRing(self.capacity)
        self._rings.append(r)
        return r

    def next_seq(self) -> float:
        """The next frame's place in the log (producers of one writer take turns under the GIL)."""
        self._seq += 1.0
        return self._seq

    @property
    def dropped(self) -> int:
        """Frames not logged because a ring was full."""
        return int(sum(r.dropped for r in self._rings))

    def half_full(self) -> None:
        """A ring is three quarters full: write from a background thread from now on (the producer calls it)."""
        if self._thread is None and not self._closed:
            self._thread = threading.Thread(target=self._drain, name="can-log", daemon=True)
            self._thread.start()

    def flush(self) -> int:
        """Write every frame recorded so far to the listener, in recording order; returns how many."""
        with self._flush_lock:
            n = 0
            # each ring is in its producer's order; merged by the shared sequence number (then time), streamed
            for _seq, ts, arb, flags, dlc, data in heapq.merge(*(r.take() for r in self._rings)):
                self.listener.on_message_received(can.Message(
                    timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & FLAG_EXT),
                    is_remote_frame=bool(flags & FLAG_RTR), is_error_frame=bool(flags & FLAG_ERR),
                    is_fd=bool(flags & FLAG_FD), is_rx=not flags & FLAG_TX, dlc=dlc, data=data, check=False))
                n += 1
            self.written += n
            return n

    def _drain(self) -> None:
        # started from the loop's or the plant's thread, it would inherit their SCHED_FIFO and CPU: a writer at
        # real-time priority would take the CPU from the loop (or the emulated drives) for as long as a flush lasts
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setaffinity(0, range(os.cpu_count() or 1))
        while not self._closed:
            self.flush()
            time.sleep(0.25)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Write what is left, stop the listener (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.flush()
        self.listener.stop()
