"""CAN log files: written and read by python-can, the format chosen by the file's suffix.

python-can owns the formats: :data:`LOG_FORMATS` is every suffix that ``can.Logger`` writes *and*
``can.LogReader`` reads back (``blf``, ``asc``, ``log`` = candump -L, ``mf4``, ``trc``, ``csv``, ``db``), so a log
of a run can always be replayed (``omr replay``) and converted (``python -m can.logconvert``). ``mf4`` needs
asammdf (``pip install 'omni-dsc[mf4]'``); :func:`check_format` says so before a run starts.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path

import can
from can.io.logger import MESSAGE_WRITERS
from can.io.player import MESSAGE_READERS

#: suffix (without the dot) → python package the format needs beyond python-can, and how to install it
_NEEDS = {"mf4": ("asammdf", "pip install 'omni-dsc[mf4]' (python-can's mf4 extra: asammdf)")}

#: every format python-can both writes and reads, by suffix (no dot), python-can's own table the one owner
LOG_FORMATS: tuple[str, ...] = tuple(sorted(s[1:] for s in MESSAGE_WRITERS if s in MESSAGE_READERS))


class CanLogError(ValueError):
    """A CAN log cannot be written or read in the requested format; the message says what to do."""


def _suffix(path: str | Path) -> str:
    return Path(path).suffix.lower().lstrip(".")


def check_format(fmt: str) -> None:
    """Raise CanLogError if ``fmt`` (a suffix, no dot) is not a log format or its library is missing."""
    if fmt not in LOG_FORMATS:
        raise CanLogError(f"unknown CAN log format {fmt!r}: use one of {', '.join(LOG_FORMATS)} (python-can's)")
    need = _NEEDS.get(fmt)
    if need is not None and importlib.util.find_spec(need[0]) is None:
        raise CanLogError(f"CAN log format {fmt} needs the {need[0]} package: {need[1]}")


class _OneBusLog(can.Listener):
    """The CAN log of the one bus of a run: frames go to python-can's writer with ``channel`` cleared.

    python-can's BLF/ASC writers turn a channel *name*'s trailing digits into the channel number
    (``omr-hil-99999`` → 99999), which overflows BLF's u16 field and kills the listener thread; the log of a
    single bus needs no channel number, the writer's default is used.
    """

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer

    def on_message_received(self, msg: can.Message) -> None:
        msg.channel = None  # this listener's own copy of the frame (each bus receives its own)
        self.writer.on_message_received(msg)

    def stop(self) -> None:
        self.writer.stop()


def open_can_log(path: str | Path) -> can.Listener:
    """A listener writing every frame it receives to ``path`` (format by suffix); ``stop()`` closes the file.

    Raises
    ------
    CanLogError
        Unknown suffix, or the format's library is not installed.
    """
    check_format(_suffix(path))
    return _OneBusLog(can.Logger(str(path)))


def read_can_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a CAN log in file order (python-can's LogReader; format by suffix).

    Raises
    ------
    CanLogError
        The file does not exist, its suffix names no format python-can reads, or the format's library is missing.
    """
    p = Path(path)
    if not p.is_file():
        raise CanLogError(f"{p}: no such CAN log file")
    fmt = _suffix(p)
    if f".{fmt}" not in MESSAGE_READERS:
        readable = ", ".join(sorted(s[1:] for s in MESSAGE_READERS))
        raise CanLogError(f"{p}: python-can reads no .{fmt} logs (readable: {readable})")
    need = _NEEDS.get(fmt)
    if need is not None and importlib.util.find_spec(need[0]) is None:
        raise CanLogError(f"{p}: reading .{fmt} needs the {need[0]} package: {need[1]}")
    return _frames(p, fmt)


def _frames(p: Path, fmt: str) -> Iterator[can.Message]:
    try:
        with can.LogReader(str(p)) as reader:
            yield from reader
    except (ValueError, OSError, EOFError, IndexError) as e:  # a truncated or foreign file
        raise CanLogError(f"{p}: cannot read it as a .{fmt} CAN log ({type(e).__name__}: {e})") from e
