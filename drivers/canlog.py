"""The CAN log of a run: every frame of the bus, written by python-can's writers from a bus of its own.

A second bus on the same channel (a second socket on ``can0``/``vcan0``; another end of a virtual channel)
hears every frame both sides send; :class:`CanLog` feeds it to ``can.Logger`` (the format from the file's
suffix: ``.blf``, ``.asc``…) through a :class:`can.Notifier` thread, off the control loop's thread.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.bus import open_bus


class OneBusLog(can.Listener):
    """The CAN log of the one bus of a run: frames go to python-can's writer with ``channel`` cleared.

    python-can's BLF/ASC writers turn a channel *name*'s trailing digits into the channel number
    (``omr-hil-99999`` → 99999), which overflows BLF's u16 field and kills the listener thread; the log of a
    single bus needs no channel number, the writer's default (1) is used.
    """

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = None  # this listener's own copy of the frame (each bus receives its own)
        self.writer.on_message_received(msg)

    def stop(self) -> None:
        """Nothing: the Notifier calls this when it stops; :meth:`close` closes the writer (after the frames the
        Notifier's thread had not read yet are written)."""

    def close(self) -> None:
        self.writer.stop()


class CanLog:
    """Log every frame on ``interface``/``channel`` to ``path`` while open (a context manager).

    Parameters
    ----------
    interface, channel : str
        The bus to listen to (as :func:`drivers.bus.open_bus`).
    path : Path
        The log file; its suffix picks the format (python-can's ``can.Logger``).
    **bus_kw
        Passed to :func:`drivers.bus.open_bus` (e.g. ``preserve_timestamps`` on a lockstep virtual bus).
    """

    def __init__(self, interface: str, channel: str, path: Path, **bus_kw: Any) -> None:
        self.path = Path(path)
        self._bus = open_bus(interface, channel, **bus_kw)
        try:
            self._writer = OneBusLog(can.Logger(str(self.path)))
            self._notifier = can.Notifier(self._bus, [self._writer], timeout=0.05)
        except BaseException:
            self._bus.shutdown()
            raise
        self._stopped = False

    def stop(self) -> None:
        """Write what is still queued, then flush and close the log (idempotent: called on the normal path and
        again on every exit path). Every frame sent on the bus before this call is in the log: a send on a
        virtual bus or a kernel socket queues the frame on every other end before it returns."""
        if self._stopped:
            return
        self._stopped = True
        try:
            self._notifier.stop()
            for _ in range(1_000_000):  # the frames the Notifier's thread had not read yet
                msg = self._bus.recv(0.0)
                if msg is None:
                    break
                self._writer.on_message_received(msg)
            self._writer.close()
        finally:
            self._bus.shutdown()

    def __enter__(self) -> CanLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
