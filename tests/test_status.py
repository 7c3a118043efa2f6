"""Status lines (firmware_py/status.py): modes, and the numbers a loop's status reports."""

from __future__ import annotations

import io
import time
from types import SimpleNamespace

import numpy as np

from firmware_py.controllers import SIGNALS
from firmware_py.loop import TELEMETRY_COLUMNS
from firmware_py.status import LoopStatus, Progress, StatusLine, progress_mode
from firmware_py.telemetry import TelemetryRing


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_mode_is_tty_only_on_a_terminal_and_not_quiet() -> None:
    assert progress_mode(Tty()) == "tty"
    assert progress_mode(Tty(), quiet=True) == "off"
    assert progress_mode(io.StringIO()) == "off"  # a pipe, a file, the journal: quiet


def test_lines_mode_prints_one_line_per_period_and_tty_mode_rewrites_one() -> None:
    n = {"k": 0}

    def text() -> str:
        n["k"] += 1
        return f"tick {n['k']}"

    lines = io.StringIO()
    with StatusLine(text, mode="lines", stream=lines, period_s=0.02, prefix="omr run: "):
        time.sleep(0.15)
    got = lines.getvalue().splitlines()
    assert 3 <= len(got) <= 9 and got[0] == "omr run: tick 1", got  # 0.15 s / 0.02 s, loose for a busy VM
    tty = Tty()
    with StatusLine(text, mode="tty", stream=tty, period_s=0.02):
        time.sleep(0.1)
    s = tty.getvalue()
    assert "\n" not in s and s.count("\r\x1b[K") >= 3 and s.endswith("\r\x1b[K")  # cleared at the end
    off = io.StringIO()
    with StatusLine(text, mode="off", stream=off, period_s=0.01):
        time.sleep(0.05)
    assert off.getvalue() == ""


def test_a_failing_text_never_stops_the_line() -> None:
    out = io.StringIO()
    with StatusLine(lambda: 1 / 0, mode="lines", stream=out, period_s=0.01):  # type: ignore[arg-type, return-value]
        time.sleep(0.05)
    assert "status unavailable: ZeroDivisionError" in out.getvalue()


def test_loop_status_reports_rate_misses_ratio_peak_and_state() -> None:
    ring = TelemetryRing(TELEMETRY_COLUMNS, 1000)
    loop = SimpleNamespace(telemetry=ring, stats=SimpleNamespace(deadline_misses=3))
    safety = SimpleNamespace(state="running", stop_reason=None)
    kb1, kb2 = (0.5, 0.5, 0.5), (0.1, 0.1, 0.1)
    status = LoopStatus(loop, safety, kb1, kb2, duration=10.0)
    c = {name: i for i, name in enumerate(TELEMETRY_COLUMNS)}
    z1, z2 = c["sig0"] + SIGNALS["z1"][0], c["sig0"] + SIGNALS["z2"][0]
    row = np.zeros(len(TELEMETRY_COLUMNS))
    for k in range(200):
        row[:] = 0.0
        row[c["t"]] = k * 1e-3
        row[z1 + 1] = 0.2 if k == 50 else 0.01  # |z1_y|/kb1 = 0.4 once
        row[z2 + 2] = -0.07 if k == 120 else 0.0  # |z2_θ|/kb2 = 0.7 once: the max
        row[c["tau2"]] = -0.8 if k == 10 else 0.1  # torque peak 0.8
        ring.push_row(row)
    line = status()
    assert "t    0.20/10 s" in line and "3 misses" in line, line
    assert "max |z|/kb 0.70" in line and "|τ| peak 0.800 N·m" in line and line.endswith("safety running"), line
    safety.state, safety.stop_reason = "stopping", "stale_feedback"
    assert status().endswith("safety stopping (stale_feedback)")  # nothing new: no rows, still the state
    assert "max |z|/kb" not in status()


def test_progress_text() -> None:
    p = Progress(100, "sim pd (3/3)")
    p.done = 50
    assert p().startswith("sim pd (3/3) [##########          ]  50 %")
