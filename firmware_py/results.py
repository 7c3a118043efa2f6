"""Results on disk, complete or clearly absent: atomic files, a checked and locked output folder, full disks.

Every output of a run (metrics.json, trace.csv, bounds.json, figures, the CAN log, the plant's log) is written
under a *partial* name in its own folder and renamed into place once complete (``os.replace``, atomic on
POSIX). A kill therefore leaves the complete files and, at worst, a file named ``*.partial.*`` — never a
truncated ``trace.csv`` that looks like a finished one. The CAN log is streamed during the run: it is
written as ``can.partial.blf`` and renamed when the logger has been closed cleanly.

Before a run starts, :class:`OutputFolder` checks the ``--out`` folder (a folder, writable, room for the
results that the run will write) and locks it (``flock`` on ``.omr.lock``) so that two runs cannot mix their
results in one folder. A failure is an :class:`OutputError`: exit 2 when found before the run (bad
``--out``), exit 1 when the run's results could not be written (e.g. ENOSPC: the message names the file).

Here because ``omr run`` on the robot writes results too: nothing in this module depends on ``hil/`` or
``tools/``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import can

__all__ = [
    "LOCK_NAME",
    "PARTIAL_TAG",
    "CanLog",
    "OutputError",
    "OutputFolder",
    "atomic_open",
    "clear_outputs",
    "partial_path",
    "write_atomic",
]

#: the tag of a file still being written (``trace.csv`` → ``trace.partial.csv``)
PARTIAL_TAG = "partial"
#: the lock file of an output folder (kept: removing a lock file races with the next run opening it)
LOCK_NAME = ".omr.lock"
#: what a run folder's earlier results look like (removed before a new run writes its own, see clear_outputs)
RUN_OUTPUTS = ("metrics.json", "trace.csv", "bounds.json", "*.png", "can.*", "plant_log.npz", "config.yaml",
               "plant.stderr", "run.mcap")
#: free space kept beyond the estimate of a run's results [bytes]
SPACE_MARGIN = 1 << 20


class OutputError(Exception):
    """An output folder or file that cannot be used or written; the message names it and says what to do.

    ``exit_code``: 2 when found before the run (a bad ``--out``), 1 when a run's results could not be written.
    """

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def partial_path(path: str | os.PathLike[str]) -> Path:
    """The name ``path`` is written under until complete: ``can.blf`` → ``can.partial.blf`` (the suffix is kept
    so that writers choosing a format by suffix still do; ``can.asc.gz`` → ``can.partial.asc.gz``)."""
    p = Path(path)
    stem, dot, rest = p.name.partition(".")
    return p.with_name(f"{stem}.{PARTIAL_TAG}.{rest}" if dot else f"{p.name}.{PARTIAL_TAG}")


def is_partial(path: Path) -> bool:
    return f".{PARTIAL_TAG}." in path.name or path.name.endswith(f".{PARTIAL_TAG}")


def os_error_message(path: Path, e: OSError) -> str:
    """What went wrong writing ``path``, and what to do about it."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return (f"{path}: no space left on the device (errno {errno.errorcode.get(e.errno, e.errno)}); the file was "
                "not written — free some space or choose another --out")
    if e.errno == errno.EROFS:
        return f"{path}: read-only file system; choose another --out"
    if e.errno in (errno.EACCES, errno.EPERM):
        return f"{path}: permission denied; choose a folder you can write to with --out"
    return f"{path}: cannot write ({e.strerror or e})"


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", **kw: Any) -> Iterator[IO[Any]]:
    """``open`` for writing a result: the data goes to the partial name and is renamed to ``path`` when the
    block ends without an exception (after fsync: a delayed-allocation file system reports ENOSPC only then).
    On any failure the partial file is removed; an OSError becomes an :class:`OutputError` naming ``path``."""
    assert "w" in mode or "x" in mode, mode
    if "b" not in mode:
        kw.setdefault("encoding", "utf-8")
    with _into_place(Path(path)) as tmp, open(tmp, mode, **kw) as fh:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())


def write_atomic(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> Path:
    """Call ``write(partial_path)`` (a writer that takes a file name: matplotlib, numpy), then rename the
    result to ``path``; as :func:`atomic_open` on failure. Returns ``path``."""
    target = Path(path)
    with _into_place(target) as tmp:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
    return target


@contextlib.contextmanager
def _into_place(target: Path) -> Iterator[Path]:
    """The partial name of ``target``, renamed to it when the block ends without an exception; on any failure
    the partial file is removed and an OSError becomes an :class:`OutputError` naming ``target``."""
    tmp = partial_path(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise OutputError(os_error_message(target, e)) from None
        raise


def clear_outputs(folder: Path, patterns: Iterable[str] = RUN_OUTPUTS, keep: Iterable[Path] = ()) -> list[Path]:
    """Remove an earlier run's results from ``folder`` (files matching ``patterns``, partial files of a killed
    run included) before a new run writes its own: the folder then never mixes two runs' files. ``keep``:
    files of this run already there (its streamed CAN log)."""
    kept = {Path(k).resolve() for k in keep}
    removed = []
    if not folder.is_dir():
        return removed
    for pattern in patterns:
        for p in folder.glob(pattern):
            if p.is_file() and p.resolve() not in kept:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
                    removed.append(p)
    return removed


def _free_bytes(folder: Path) -> int:
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def _mb(n: float) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**20 else f"{n / 1024:.0f} KiB"


class OutputFolder:
    """The ``--out`` folder of a run: checked before the run starts and locked while it runs.

    ``with OutputFolder(path, need_bytes=...):`` creates the folder, checks that it is a folder, writable and
    has ``need_bytes`` (the results' estimate) plus :data:`SPACE_MARGIN` free, then holds an exclusive
    ``flock`` on ``path/.omr.lock`` until the block ends. Every failure is an :class:`OutputError` with exit
    code 2, raised before anything is computed. Partial files of an earlier, killed run are removed.

    Parameters
    ----------
    path : path
        The folder.
    need_bytes : int
        Bytes the run's results will take (estimate; 0: no space check beyond writing the lock).
    option : str
        How the user named the folder, for messages (``--out``).
    """

    def __init__(self, path: str | os.PathLike[str], need_bytes: int = 0, option: str = "--out") -> None:
        self.path = Path(path)
        self.need_bytes = int(need_bytes)
        self.option = option
        self._fd: int | None = None

    def _error(self, what: str) -> OutputError:
        return OutputError(f"{self.option} {self.path}: {what}", exit_code=2)

    def __enter__(self) -> OutputFolder:
        p = self.path
        if p.exists() and not p.is_dir():
            raise self._error("is a file, not a folder; choose a folder name")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise self._error("a part of this path is a file, not a folder") from None
        except NotADirectoryError:
            raise self._error("a part of this path is a file, not a folder") from None
        except OSError as e:
            raise self._error(f"cannot create the folder ({e.strerror or e})") from None
        lock = p / LOCK_NAME
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            why = "read-only file system" if e.errno == errno.EROFS else (e.strerror or str(e))
            raise self._error(f"not writable ({why}); choose a folder you can write to") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise self._error(f"another omr run is writing its results here{holder}; wait for it to finish or "
                              "choose another folder") from None
        except OSError:  # a file system without flock (some network mounts): the run goes on unlocked
            pass
        self._fd = fd
        try:
            self._write_holder()
            free = _free_bytes(p)
            need = self.need_bytes + SPACE_MARGIN
            if self.need_bytes and free < need:
                raise self._error(f"the results need about {_mb(need)} and only {_mb(free)} is free there; free "
                                  "some space or choose another folder")
            for sub in [p, *(d for d in p.iterdir() if d.is_dir())]:
                for f in sub.iterdir():
                    if f.is_file() and is_partial(f):
                        with contextlib.suppress(OSError):
                            f.unlink()
        except BaseException:
            self.release()
            raise
        return self

    def _write_holder(self) -> None:
        assert self._fd is not None
        info = f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode()
        try:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, info, 0)
            os.fsync(self._fd)
        except OSError as e:
            if e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise self._error("the disk is full (no space for even a lock file); free some space or choose "
                                  "another folder") from None
            raise self._error(f"not writable ({e.strerror or e})") from None

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode(errors="replace").strip()
    except OSError:
        return ""
    return f" ({text})" if text else ""


class CanLog(can.Listener):
    """The streamed CAN log of a run, written under the partial name; :meth:`close` renames it into place, or —
    if writing failed — removes it (full disk) or leaves it under the partial name, and keeps the reason in
    :attr:`error`.

    ``open_writer(path)`` makes the format's writer (default: python-can's ``can.Logger``, format by suffix;
    the HIL passes :func:`drivers.canlog.open_can_log`, which also clears the frames' channel names). A failing
    write (ENOSPC) never raises into python-can's Notifier thread: the first error is kept, later frames are
    dropped, the run goes on.
    """

    def __init__(self, path: str | os.PathLike[str],
                 open_writer: Callable[[Path], can.Listener] | None = None) -> None:
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.error: str | None = None
        self.frames = 0
        self._closed = False
        self._full = False  # the error was a full disk
        try:
            self.writer = (open_writer or (lambda p: can.Logger(str(p))))(self.partial)
        except OSError as e:
            raise OutputError(os_error_message(self.path, e)) from None

    def on_message_received(self, msg: can.Message) -> None:
        if self.error is not None:
            return
        try:
            self.writer.on_message_received(msg)
            self.frames += 1
        except Exception as e:
            self._fail(e)

    def on_error(self, exc: Exception) -> None:
        """python-can's Notifier reports receive errors here (the log stops; the run does not)."""
        if self.error is None:
            self.error = f"{self.path}: the CAN log stopped ({type(exc).__name__}: {exc})"

    def _fail(self, e: BaseException) -> None:
        if self.error is None:
            self.error = (os_error_message(self.path, e) if isinstance(e, OSError)
                          else f"{self.path}: the CAN log stopped ({type(e).__name__}: {e})")
            self._full = isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)

    def stop(self) -> None:
        """Flush and close the writer (the Notifier calls it on stop); never raises."""
        if self._closed:
            return
        self._closed = True
        try:
            self.writer.stop()
        except Exception as e:
            self._fail(e)

    def close(self) -> str | None:
        """Stop, then rename the log into place; returns the error (None: complete, at :attr:`path`)."""
        self.stop()
        if self.error is None:
            try:
                with open(self.partial, "rb+") as fh:
                    os.fsync(fh.fileno())
                os.replace(self.partial, self.path)
            except OSError as e:
                self._fail(e)
        if self.error is not None and self._full:
            with contextlib.suppress(OSError):
                self.partial.unlink()  # a truncated log helps nobody and its space is what the results need
        return self.error
