"""The CAN log of a HIL run, by where the plant runs: nothing of it beside the loop while it runs.

* the in-process bus (``hil.virtual_bus: inproc``): :class:`~hil.inproc_bus.FrameLog` — every sender records its
  frames in a preallocated ring, written to the log when the run ends (no third bus, no notifier thread);
* python-can's virtual bus: :class:`firmware_py.buslog.BusLog`, as the robot: the loop's own bus records every
  frame it sends and reads (no third bus, no notifier thread);
* across processes (socketcand, socketcan): the plant's process writes it (``omr plant --can-log``), so the
  loop's process has no logging thread; here only whether it is there once the plant has ended.

Each is a context manager whose ``stop()`` returns why the log is incomplete (None: complete), like BusLog.
Every log is written under its partial name and renamed when complete (:class:`firmware_py.results.CanLog`).
"""

from __future__ import annotations

import abc
from pathlib import Path
from types import TracebackType
from typing import Any

import can

from drivers.canlog import open_can_log
from firmware_py.config import Config
from firmware_py.resources import frame_log_capacity
from firmware_py.results import CanLog
from hil.inproc_bus import FrameLog


class _Stoppable(abc.ABC):
    """A HIL CAN log: ``stop()`` ends it and says why it is incomplete (None: complete); a context manager."""

    @abc.abstractmethod
    def stop(self) -> str | None:
        """End the log (idempotent); why it is incomplete, or None."""

    def __enter__(self) -> _Stoppable:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


class InProcessLog(_Stoppable):
    """The in-process channel's frame log into ``path`` (see the module docstring)."""

    def __init__(self, channel: str, path: Path, capacity: int) -> None:
        self.log = CanLog(path, open_can_log)
        self.frames = FrameLog(channel, self.log, capacity)
        self._error: str | None = None
        self._stopped = False

    def stop(self) -> str | None:
        """Write the recorded frames, close and rename the log; returns why it is incomplete. Idempotent."""
        if not self._stopped:
            self._stopped = True
            self.frames.close()
            self._error = self.log.close()
            if self._error is None and self.frames.dropped:
                self._error = f"{self.log.path}: {self.frames.dropped} frames did not fit the log's ring"
        return self._error


class PlantProcessLog(_Stoppable):
    """The log the plant's process writes: complete if it is there once that process has ended."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def stop(self) -> str | None:
        if self.path.is_file():
            return None
        return f"{self.path}: the plant process wrote no CAN log (see plant.stderr)"


def open_hil_log(cfg: Config, channel: str, path: Path, in_process: bool, bus_kw: dict[str, Any],
                 cycles: int, robot_bus: can.BusABC | None = None) -> Any:
    """The CAN log of a HIL run (a context manager with ``stop() -> error or None``).

    On python-can's virtual bus it is the robot's own log (:class:`firmware_py.buslog.BusLog`): the runtime must
    then run on its ``bus`` attribute, ``robot_bus`` wrapped."""
    if not in_process:
        return PlantProcessLog(path)
    if cfg.hil.virtual_bus == "inproc":
        return InProcessLog(channel, path, frame_log_capacity(cycles))
    from firmware_py.buslog import BusLog

    assert robot_bus is not None
    return BusLog(robot_bus, path, frame_log_capacity(2 * cycles),
                  stamp_sent=bool(bus_kw.get("preserve_timestamps")))
