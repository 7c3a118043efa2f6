"""Realtime HIL: wall-clock loop against the plant, cross-process (socketcand) and in-process (virtual).

This shared 2-core VM stalls whole processes for 5–60 ms about twice a second (a bare SCHED_FIFO 1 kHz loop
shows it: hypervisor steal). So these tests assert what must hold whatever the timing does — the torque
limit, orderly outputs, timing statistics present — and a completed run where the issue asks for one
(cross-process socketcand), allowing one retry when a stall made the supervisor stop the first attempt.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import can
import pytest

from firmware_py.config import load_config
from hil.runner import HILOptions, run_hil

ROOT = Path(__file__).resolve().parents[1]
ODRIVE_500 = ROOT / "config" / "hil-odrive-500hz.yaml"
DJI_1K = ROOT / "config" / "hil-dji-1khz.yaml"
KNOWN_STOPS = {"completed", "stale_feedback", "barrier", "state_limit", "driver_error", "non_finite"}


def _check_common(m: dict, folder: Path, rate: float) -> None:
    assert max(m["max_abs_torque"]) <= 1.0 + 1e-9  # the clamp holds whatever the timing
    assert m["safety"]["stop_reason"] in KNOWN_STOPS, m["safety"]
    lp = m["loop"]
    assert lp["clock"] == "realtime"
    # absolute deadlines never run faster than the grid; slower is what a stall of this VM does (not asserted)
    assert 0.0 < lp["rate_hz"] < 1.1 * rate, lp
    assert {"p50", "p99", "max"} <= set(lp["jitter_us"]) and {"p50", "p99"} <= set(lp["step_us"])
    assert set(lp["phase_us"]) == {"collect", "estimate", "control", "send"}
    assert (folder / "trace.csv").is_file() and (folder / "metrics.json").is_file()
    n = sum(1 for _ in can.LogReader(str(folder / "can.blf")))
    assert n >= m["can"]["tx"]


@pytest.mark.slow
def test_cross_process_socketcand_realtime_run_completes(tmp_path):
    cfg = load_config(ODRIVE_500)
    # three processes (controller, hub, plant) on 2 shared cores: a 0.25 s feedback timeout rides through the
    # VM's stalls; the supervisor's own timeout tests are elsewhere (tests/test_safety.py, test_faults_hil.py)
    cfg = replace(cfg, safety=replace(cfg.safety, feedback_timeout_s=0.25))
    results = []
    for attempt in range(3):
        out = tmp_path / f"try{attempt}"
        m, rc = run_hil(cfg, HILOptions(bus="socketcand", clock="realtime", duration=4.0, out=out, figures=False))
        _check_common(m, out / "blf-dsc", 500.0)
        assert m["can"]["interface"] == "socketcand"
        results.append((rc, m["safety"]))
        if rc == 0:
            break
    rc, safety = results[-1]
    assert rc == 0 and safety["stop_reason"] == "completed", results
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert m["can"]["rx"] > 3 * 1600  # three encoder frames per cycle came across the hub
    assert m["steps"] >= 0.8 * 2000  # 4 s at 500 Hz, less the periods skipped after stalls


@pytest.mark.slow
@pytest.mark.parametrize(("config", "rate"), [(DJI_1K, 1000.0), (ODRIVE_500, 500.0)])
def test_realtime_virtual_bus_reports_timing(tmp_path, config, rate):
    cfg = load_config(config)
    m, rc = run_hil(cfg, HILOptions(bus="virtual", clock="realtime", duration=2.0, out=tmp_path, figures=False))
    _check_common(m, tmp_path / "blf-dsc", rate)
    assert rc == (0 if m["safety"]["stop_reason"] == "completed" else 1)
    assert m["loop"]["deadline_misses"] <= m["steps"]
