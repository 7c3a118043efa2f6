"""The CAN log of a run: every frame of the bus, recorded by a bus of its own, complete or clearly absent.

A second bus on the same channel (a second socket on ``can0``/``vcan0``; another end of a virtual channel)
hears every frame both sides send. :class:`BusLog` feeds it through a :class:`can.Notifier` thread (off the
control loop's thread) to :class:`firmware_py.results.CanLog` (streamed under the partial name, renamed when
complete) with the writer of :func:`drivers.canlog.open_can_log` (format by the file's suffix).
:meth:`BusLog.stop` writes the frames the Notifier's thread had not read yet: every frame sent before it is in
the log (a send on a virtual bus or a kernel socket queues the frame on every other end before it returns).
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.bus import open_bus
from drivers.canlog import open_can_log
from firmware_py.results import CanLog


class _Forward(can.Listener):
    """Hands frames to the log; the Notifier's ``stop()`` does not close it (:meth:`BusLog.stop` does, after the
    frames still queued)."""

    def __init__(self, log: CanLog) -> None:
        self.log = log

    def on_message_received(self, msg: can.Message) -> None:
        self.log.on_message_received(msg)

    def on_error(self, exc: Exception) -> None:
        self.log.on_error(exc)

    def stop(self) -> None:
        pass


class BusLog:
    """Log every frame on ``interface``/``channel`` to ``path`` while open (a context manager).

    Parameters
    ----------
    interface, channel, bitrate : str, str, int or None
        The bus to listen to (as :func:`drivers.bus.open_bus`).
    path : Path
        The log file; its suffix picks the format. Written as its partial name until :meth:`stop`.
    **bus_kw
        Passed to :func:`drivers.bus.open_bus` (e.g. ``preserve_timestamps`` on a lockstep virtual bus).
    """

    def __init__(self, interface: str, channel: str, path: Path, bitrate: int | None = None, **bus_kw: Any) -> None:
        self.path = Path(path)
        self._bus = open_bus(interface, channel, bitrate, **bus_kw)
        try:
            self.log = CanLog(self.path, open_can_log)
            self._notifier = can.Notifier(self._bus, [_Forward(self.log)], timeout=0.05)
        except BaseException:
            self._bus.shutdown()
            raise
        self._stopped = False
        self._error: str | None = None

    @property
    def error(self) -> str | None:
        """Why the log is incomplete (None: complete, at :attr:`path`, once stopped)."""
        return self._error if self._stopped else self.log.error

    def stop(self) -> str | None:
        """Write what is still queued, close and rename the log; returns :attr:`error`. Idempotent."""
        if self._stopped:
            return self._error
        self._stopped = True
        try:
            self._notifier.stop()
            for _ in range(1_000_000):  # the frames the Notifier's thread had not read yet
                msg = self._bus.recv(0.0)
                if msg is None:
                    break
                self.log.on_message_received(msg)
            self._error = self.log.close()
        finally:
            self._bus.shutdown()
        return self._error

    def __enter__(self) -> BusLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
