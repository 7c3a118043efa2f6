"""Status while running, printed by a thread of its own, never by the control loop.

* :class:`StatusLine` — calls a text function every ``period_s`` and writes the line: ``lines`` mode prints
  one line per period (``omr run``: readable in a terminal and in the journal), ``tty`` mode rewrites one
  line in place (progress of ``omr hil``, ``omr sim``, ``omr plant``; only on a terminal), ``off`` prints
  nothing. :func:`progress_mode` picks ``tty`` or ``off`` (no terminal, or ``--quiet``).
* :class:`LoopStatus` — the text of a running :class:`~firmware_py.loop.ControlLoop`: loop time, cycle rate,
  deadline misses, max |z|/kb and the torque peak over the last period, the supervisor's state. It reads the
  loop's telemetry ring and counters from the monitor thread (a row being written may be read half-updated:
  fine for a status line); the loop itself does nothing for it.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

import numpy as np

MODES = ("lines", "tty", "off")


def progress_mode(stream: IO[str] | None = None, quiet: bool = False) -> str:
    """``tty`` when ``stream`` (default stderr) is a terminal and not ``quiet``, else ``off``."""
    stream = sys.stderr if stream is None else stream
    try:
        tty = stream.isatty()
    except (AttributeError, ValueError):
        tty = False
    return "tty" if tty and not quiet else "off"


class StatusLine:
    """A status line refreshed every ``period_s`` by a daemon thread (a context manager).

    Parameters
    ----------
    text : callable () -> str
        The line (called from the monitor thread; keep it cheap: it takes the GIL from the loop).
    mode : str
        ``lines``, ``tty`` or ``off`` (see the module docstring).
    stream : text stream
        Default: stderr.
    period_s : float
        Refresh period [s].
    prefix : str
        Put before every line (``"omr run: "``).
    """

    def __init__(self, text: Callable[[], str], mode: str = "lines", stream: IO[str] | None = None,
                 period_s: float = 1.0, prefix: str = "") -> None:
        assert mode in MODES, mode
        self.text = text
        self.mode = mode
        self.stream = sys.stderr if stream is None else stream
        self.period_s = float(period_s)
        self.prefix = prefix
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._shown = False

    def start(self) -> StatusLine:
        self._stop.clear()
        if self.mode != "off" and self._thread is None:
            self._thread = threading.Thread(target=self._run, name="status", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop refreshing; a ``tty`` line is cleared (the command prints its summary after)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0 * self.period_s + 1.0)
            self._thread = None
        if self.mode == "tty" and self._shown:
            self._write("\r\x1b[K")
            self._shown = False

    def __enter__(self) -> StatusLine:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                line = self.prefix + self.text()
            except Exception as e:  # a status line never takes a run down
                line = f"{self.prefix}(status unavailable: {type(e).__name__}: {e})"
            if self.mode == "lines":
                self._write(line + "\n")
            else:
                self._write("\r\x1b[K" + line)
                self._shown = True

    def _write(self, s: str) -> None:
        try:
            self.stream.write(s)
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stream (a dropped SSH session): stay silent
            self.mode = "off"


class Progress:
    """Progress of a long computation, written by it (one attribute store now and then), read by a StatusLine.

    Attributes
    ----------
    done, total : float
        Work done and to do (steps, simulated seconds…).
    label : str
        What is being done (``"sim blf-dsc (1/3)"``).
    """

    __slots__ = ("done", "label", "t0", "total")

    def __init__(self, total: float = 0.0, label: str = "") -> None:
        self.done = 0.0
        self.total = float(total)
        self.label = label
        self.t0 = time.monotonic()

    def start(self, total: float, label: str) -> None:
        self.done, self.total, self.label, self.t0 = 0.0, float(total), label, time.monotonic()

    def __call__(self) -> str:
        frac = min(1.0, self.done / self.total) if self.total > 0 else 0.0
        bar = "#" * round(20 * frac)
        elapsed = time.monotonic() - self.t0
        eta = f", ~{elapsed * (1 - frac) / frac:.0f} s left" if frac > 0.02 else ""
        return f"{self.label} [{bar:<20}] {100 * frac:3.0f} %{eta}"


class LoopStatus:
    """The status text of a running control loop (see the module docstring).

    Parameters
    ----------
    loop : ControlLoop
        The loop (its ``telemetry`` ring and ``stats``).
    safety : SafetySupervisor
        Its ``state`` (and ``stop_reason`` once stopping).
    kb1, kb2 : sequences of 3 floats
        The barriers the ratios |z1|/kb1, |z2|/kb2 are taken against (``dsc.kb1``, ``dsc.kb2``).
    duration : float, optional
        Planned run length [s], shown as ``t / duration``.
    """

    def __init__(self, loop: Any, safety: Any, kb1: Any, kb2: Any, duration: float | None = None) -> None:
        from firmware_py.controllers import SIGNALS
        from firmware_py.loop import TELEMETRY_COLUMNS

        self.loop, self.safety, self.duration = loop, safety, duration
        c = {name: i for i, name in enumerate(TELEMETRY_COLUMNS)}
        sig0 = c["sig0"]
        z1, z2 = SIGNALS["z1"][0] + sig0, SIGNALS["z2"][0] + sig0
        self._cols = [c["t"], *range(z1, z1 + 3), *range(z2, z2 + 3), c["tau1"], c["tau2"], c["tau3"]]
        self._inv_kb = 1.0 / np.concatenate([np.asarray(kb1, float), np.asarray(kb2, float)])
        self._count = loop.telemetry.count
        self._wall = time.monotonic()

    def __call__(self) -> str:
        ring = self.loop.telemetry
        rows = ring.since(self._count, self._cols)
        count, now = ring.count, time.monotonic()
        rate = (count - self._count) / max(now - self._wall, 1e-9)
        self._count, self._wall = count, now
        stats = self.loop.stats
        misses = stats.deadline_misses if stats is not None else 0
        parts = []
        if len(rows):
            t = rows[-1, 0]
            parts.append(f"t {t:7.2f}" + (f"/{self.duration:g} s" if self.duration else " s"))
        else:
            parts.append("t      -")
        parts.append(f"{rate:6.0f} cycles/s")
        parts.append(f"{misses} misses")
        if len(rows):
            ratio = float(np.max(np.abs(rows[:, 1:7]) * self._inv_kb))
            peak = float(np.max(np.abs(rows[:, 7:10])))
            parts.append(f"max |z|/kb {ratio:4.2f}")
            parts.append(f"|τ| peak {peak:5.3f} N·m")
        state = self.safety.state
        reason = self.safety.stop_reason
        parts.append(f"safety {state}" + (f" ({reason})" if reason and reason != "completed" else ""))
        return " | ".join(parts)
