"""SIGTERM and SIGHUP during a realtime HIL run (issues 4, 8, 10): an orderly stop, fast, with outputs and a
zero-torque end; SIGHUP (a dropped SSH session) ends exactly as SIGTERM does.

``python -m firmware_py hil --clock realtime --duration 30 --no-figures`` on the python-can virtual bus with
the plant in the same process, SIGTERM once the loop runs. Expected (SYSTEM.md, firmware_py.safety,
hil.runner):

* the process exits within 1 s of the signal (safety_problems: "a stop on SIGINT/SIGTERM must finish within
  1 s"; measured here ≈ 0.25 s);
* exit code 1 — hil.runner returns 0 only for stop_reason "completed"; an interrupted run is not a success;
* metrics.json is written, safety.stop_reason == "signal";
* the CAN log ends with zero torque on every axis (safety.stop_cycles cycles of it), then IDLE per axis;
* zero torque is on the bus within 2 control periods of the signal (issue 8), give or take a stall of the
  process that the loop measured itself (its worst wake lateness, ``loop.jitter_us.max``).

Config: config/hil-odrive-500hz.yaml. With the default paper config (1 kHz, 20 ms feedback timeout) the
in-process realtime run trips the supervisor by itself (stale_feedback after a 38 ms stall, 2.3 s into the
run) on this shared VM, which stalls processes for 5–60 ms (and more while another test run shares the two
cores); the 500 Hz config has a 100 ms timeout. The signal is sent as soon as the loop is known to run
(~1 s into it) to keep the exposure short. If the supervisor still stops the run by itself first (seen under
load: stale_feedback after a 122 ms stall, the emulated ODrive's 100 ms CAN watchdog 0x800, a state_limit
predicted from a velocity jump after a stall), one retry with the same config made more tolerant of stalls
(feedback timeout and drive watchdog 0.5 s, no look-ahead) — what is tested is the signal path, not stall
tolerance.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
import yaml

from drivers import odrive as od
from firmware_py.config import load_config
from firmware_py.results import partial_path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "hil-odrive-500hz.yaml"
#: the exit after SIGTERM must take at most this long [s] (the 1 s of safety_problems)
EXIT_BOUND_S = 1.0
#: at least this long after the process start before the signal [s] (imports + start-up take ~1.1 s)
MIN_RUN_S = 1.5
#: the retry's changes to CONFIG (see the module docstring)
TOLERANT = {"safety": {"feedback_timeout_s": 0.5, "lookahead_s": 0.0}, "hil": {"watchdog_timeout_s": 0.5}}


def _tolerant_config(path: Path) -> Path:
    data = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    for section, values in TOLERANT.items():
        data.setdefault(section, {}).update(values)
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    load_config(path)  # valid
    return path


def as_from_a_terminal() -> None:
    """In the child: the dispositions of a command started from a terminal (the runner may be in the background,
    where SIGINT is ignored; omr keeps an ignored signal ignored)."""
    for s_ in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s_, signal.SIG_DFL)


def _start(out: Path, config: Path) -> tuple[subprocess.Popen[bytes], Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    stdout, stderr = out / "stdout.txt", out / "stderr.txt"
    cmd = [sys.executable, "-m", "firmware_py", "hil", "--config", str(config), "--bus", "virtual",
           "--clock", "realtime", "--duration", "30", "--out", str(out), "--no-figures"]
    with stdout.open("wb") as so, stderr.open("wb") as se:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=so, stderr=se, preexec_fn=as_from_a_terminal)
    return proc, stdout, stderr


def _wait_running(proc: subprocess.Popen[bytes], log: Path, stderr: Path, t0: float, limit_s: float = 25.0) -> bool:
    """True once the loop is running and MIN_RUN_S have passed: the runner's "loop starting" line is on stderr
    (printed after the signal handlers are installed, right before the loop), or — when the CAN log is streamed
    during the run (a log bus) — the BLF log has its first compressed block on disk."""
    while time.monotonic() - t0 < limit_s:
        if proc.poll() is not None:
            return False
        if time.monotonic() - t0 >= MIN_RUN_S:
            if "loop starting" in stderr.read_text(errors="replace"):
                time.sleep(0.5)  # into the loop
                return True
            if log.is_file() and log.stat().st_size > 0:
                return True
        time.sleep(0.05)
    return False


def _attempt(out: Path, config: Path, sig: int = signal.SIGTERM) -> dict:
    proc, stdout, stderr = _start(out, config)
    t0 = time.monotonic()
    folder = out / "blf-dsc"
    try:
        # the log is streamed under its partial name and renamed when closed (firmware_py.results); an in-process
        # run writes it at the end, so the runner's "loop starting" line tells too
        running = _wait_running(proc, partial_path(folder / "can.blf"), stderr, t0)
        if not running:
            if proc.poll() is None:
                raise AssertionError(f"the HIL did not start within 25 s: {stderr.read_text()[-2000:]}")
            return {"signalled": False, "rc": proc.returncode, "folder": folder, "stderr": stderr.read_text()}
        t_sig = time.monotonic()
        t_sig_wall = time.time()  # the virtual bus stamps frames with time.time() when they are sent
        proc.send_signal(sig)
        t_sent_wall = time.time()  # kill(2) has returned: the latency is measured from here (tests/test_vcan_robot.py)
        proc.wait(timeout=30.0)
        exit_s = time.monotonic() - t_sig
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return {"signalled": True, "rc": proc.returncode, "exit_s": exit_s, "folder": folder,
            "run_s": t_sig - t0, "t_sig_wall": t_sig_wall, "t_sent_wall": t_sent_wall, "stdout": stdout.read_text(),
            "stderr": stderr.read_text()}


def _tripped_by_itself(r: dict) -> bool:
    """The supervisor stopped the run on its own (VM stall) before the signal could."""
    p = r["folder"] / "metrics.json"
    if not p.is_file():
        return False
    reason = json.loads(p.read_text())["safety"]["stop_reason"]
    return reason not in ("signal", None)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_signal_stops_a_realtime_run_in_order(tmp_path, sig: signal.Signals) -> None:
    configs = [CONFIG, _tolerant_config(tmp_path / "tolerant.yaml")]
    tries = []
    for attempt, config in enumerate(configs):
        r = _attempt(tmp_path / f"try{attempt}", config, sig)
        cfg = load_config(config)
        tries.append({k: r.get(k) for k in ("signalled", "rc", "exit_s")} | {"config": config.name})
        p = r["folder"] / "metrics.json"
        if p.is_file():
            tries[-1]["stop_reason"] = json.loads(p.read_text())["safety"]["stop_reason"]
        if r["signalled"] and not _tripped_by_itself(r):
            break
        if not _tripped_by_itself(r):
            pytest.fail(f"the run ended before the signal without a safety stop: {r}")
    else:
        pytest.fail(f"the realtime run stopped by itself (safety) twice before SIGTERM: {tries}")
    print(f"\n{sig.name} → exit in {r['exit_s'] * 1e3:.0f} ms ({r['run_s']:.1f} s after the start; tries {tries})")

    assert "Traceback" not in r["stderr"], r["stderr"][-2000:]
    assert r["exit_s"] <= EXIT_BOUND_S, f"exit {r['exit_s']:.3f} s after SIGTERM"
    assert r["rc"] == 1, (r["rc"], r["stderr"][-2000:])  # interrupted run: not 0 (hil.runner), not -15 (killed)

    folder = r["folder"]
    m = json.loads((folder / "metrics.json").read_text())
    s = m["safety"]
    assert s["stop_reason"] == "signal" and s["state"] == "stopped", s
    assert sig.name in s["stop_detail"], s
    Ts = cfg.sim.Ts  # 2 ms
    # the loop ran until the signal, not the 30 s: a few seconds at 500 Hz (periods lost to stalls are skipped)
    assert 0 < m["steps"] < round(30.0 / Ts) and m["steps"] * Ts <= r["run_s"] + 0.5, m["steps"]
    assert max(m["max_abs_torque"]) <= max(cfg.constraints.tau_max) + 1e-9

    # CAN log: per axis, the torque commands end with a run of zeros (stop_cycles cycles + MotorGroup.stop's),
    # after driving (some non-zero torque earlier), then Set_Axis_State IDLE (1) after the last torque command
    nodes = cfg.motors.drives().node_ids
    torque: dict[int, list[tuple[int, float]]] = {n: [] for n in nodes}
    states: dict[int, list[tuple[int, int]]] = {n: [] for n in nodes}
    msgs = list(can.LogReader(str(folder / "can.blf")))
    # zero torque on the bus within 2 periods of the signal: the first torque frame after which every torque
    # frame is zero, against the signal's wall time (the bus's clock); a stall the loop measured is added
    tq = [(msg.timestamp, od.decode_input_torque(msg.data)) for msg in msgs
          if msg.arbitration_id & 0x1F == od.SET_INPUT_TORQUE and len(msg.data) == 8]
    last_nonzero = max(i for i, (_, v) in enumerate(tq) if v != 0.0)
    t_zero = tq[last_nonzero + 1][0]
    stall = m["loop"]["jitter_us"]["max"] * 1e-6
    latency, sending = t_zero - r["t_sent_wall"], r["t_sent_wall"] - r["t_sig_wall"]
    print(f"zero torque {latency * 1e3:.1f} ms after {sig.name} was sent (period {Ts * 1e3:g} ms, "
          f"worst stall {stall * 1e3:.1f} ms; sending it took {sending * 1e3:.1f} ms)")
    assert latency <= 2 * Ts + stall + 1e-3, (latency, Ts, stall, sending)
    assert t_zero - r["t_sig_wall"] <= 1.0, (t_zero - r["t_sig_wall"], sending)
    for k, msg in enumerate(msgs):
        node, cmd = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
        if node not in torque or len(msg.data) != 8:
            continue
        if cmd == od.SET_INPUT_TORQUE:
            torque[node].append((k, od.decode_input_torque(msg.data)))
        elif cmd == od.SET_AXIS_STATE:
            states[node].append((k, od.decode_set_axis_state(msg.data)))
    for n in nodes:
        vals = [v for _, v in torque[n]]
        assert len(vals) >= m["steps"], (n, len(vals))  # the log is complete
        assert vals[-1] == 0.0, (n, vals[-10:])
        trailing = len(vals) - max((i + 1 for i, v in enumerate(vals) if v != 0.0), default=0)
        assert trailing >= cfg.safety.stop_cycles + 1, (n, trailing, vals[-10:])
        assert any(abs(v) > 1e-3 for v in vals), n
        assert states[n] and states[n][-1][1] == od.AxisState.IDLE, (n, states[n][-3:])
        assert states[n][-1][0] > torque[n][-1][0], n
