"""The robot side end to end on a kernel vcan0 (issues 8 and 10): ``omr plant`` plays the robot in its own
process, ``omr probe`` / ``omr run`` face it as they would face the drives. Marked ``vcan``: CI runs these
inside User-Mode Linux (a uniprocessor guest; config/vcan-*.yaml run at 100 Hz, what it sustains).

What the bus carries is read by a recorder of the test's own (a third socket on vcan0, kernel timestamps), so
the verdicts never depend on the processes under test having written their logs.

* README walk-through: the block of README.md "Try it without a robot", run as written (``sudo`` is the
  identity here: the guest runs as root; vcan0 exists already, so its set-up line may fail).
* ODrive and DJI: ``omr probe`` finds the three nodes; ``omr run`` brings them up, runs the paper's trajectory
  for 4 s within all constraints (the plant's true state, from its log) and stops cleanly: the last torque
  commands zero, the ODrive axes IDLE (their own heartbeats say so).
* A bring-up failure — a node missing, a node in error — is exit 1 naming the wheel and node.
* SIGHUP (ODrive, DJI) and SIGTERM (ODrive) during a run: zero torque on the bus within 2 periods of kill(2) (plus a
  stall the loop measured itself), results written, exit 1: the same outcome for both signals.
* Stage by stage (bring-up, first cycle, mid-run, writing results), fail or signal ``omr run`` and read the bus:
  zero torque then IDLE for every armed axis.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import numpy as np
import pytest
import stopcheck

from drivers import odrive as od
from firmware_py.config import load_config

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"odrive": ROOT / "config" / "vcan-odrive.yaml", "dji": ROOT / "config" / "vcan-dji.yaml"}
NODES = {"odrive": [0, 1, 2], "dji": [1, 2, 3]}
OMR = [sys.executable, "-m", "firmware_py"]
START_S = 90.0  # a process start under UML takes seconds (imports are 4–40× slower): generous bounds


class Recorder:
    """Every frame on vcan0, with kernel timestamps, from a socket of the test's own (a thread).

    ``omr run`` runs under SCHED_FIFO (the configs ask for it; the guest runs as root), so on the guest's one CPU
    this process may not run for a second or more: the socket's receive buffer is made large enough to hold
    that (32 MiB, SO_RCVBUFFORCE as root), and the kernel's drop counter (SO_RXQ_OVFL) is checked.
    """

    def __init__(self, channel: str = "vcan0") -> None:
        self.bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True)
        sock = self.bus.socket
        try:
            sock.setsockopt(socket.SOL_SOCKET, 33, 32 << 20)  # SO_RCVBUFFORCE (root)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
        self.msgs: list[can.Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.msgs.append(m)

    def mark(self) -> int:
        return len(self.msgs)

    def since(self, k: int) -> list[can.Message]:
        return list(self.msgs[k:])

    def wait_for(self, pred, timeout: float, start: int = 0) -> bool:
        """True once a frame from index ``start`` on satisfies ``pred`` (False after ``timeout`` s)."""
        end = time.monotonic() + timeout
        k = start
        while time.monotonic() < end:
            while k < len(self.msgs):
                if pred(self.msgs[k]):
                    return True
                k += 1
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


@pytest.fixture
def recorder() -> Iterator[Recorder]:
    rec = Recorder()
    try:
        yield rec
    finally:
        rec.close()


def _feedback_of(protocol: str):
    if protocol == "odrive":
        return lambda m: m.arbitration_id & 0x1F == od.GET_ENCODER_ESTIMATES
    return lambda m: 0x201 <= m.arbitration_id <= 0x208


@contextmanager
def plant(protocol: str, rec: Recorder, tmp: Path, faults: dict | None = None) -> Iterator[Path]:
    """``omr plant --clock realtime`` on vcan0 until the block ends; yields the path of its true-state log."""
    log = tmp / f"plant-{protocol}.npz"
    cmd = [*OMR, "plant", "--config", str(CONFIGS[protocol]), "--bus", "socketcan", "--channel", "vcan0",
           "--clock", "realtime", "--duration", "600", "--log", str(log), "--quiet"]
    if faults is not None:
        import yaml

        fpath = tmp / "faults.yaml"
        fpath.write_text(yaml.safe_dump(faults), encoding="utf-8")
        cmd += ["--faults", str(fpath)]
    k = rec.mark()
    err = tmp / f"plant-{protocol}.stderr"
    with err.open("wb") as fe:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=fe)
    try:
        # the drives are up when their frames come (heartbeats; a DJI's feedback)
        up = rec.wait_for(_feedback_of(protocol), START_S, start=k)
        if not up and faults is None:
            raise AssertionError(f"omr plant sent nothing within {START_S:g} s: {err.read_text()[-2000:]}")
        time.sleep(1.0)  # powered for a while before the controller: an ODrive's 0.5 s watchdog latches 0x800
        yield log
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.read_text()[-2000:]


def as_from_a_terminal() -> None:
    """In the child: the dispositions of a command started from a terminal (the runner may be in the background,
    where SIGINT is ignored; omr keeps an ignored signal ignored)."""
    for s_ in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s_, signal.SIG_DFL)


def omr(*args: str, timeout: float = 120.0, env: dict | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*OMR, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def _true_history(log: Path) -> np.ndarray:
    with np.load(log) as z:
        return z["history"]


def _odrive_states_after(msgs: list[can.Message], nodes: list[int]) -> dict[int, int]:
    """The axis state in each node's last heartbeat."""
    out = {}
    for m in msgs:
        if m.arbitration_id & 0x1F == od.HEARTBEAT and m.arbitration_id >> 5 in nodes and len(m.data) == 8:
            out[m.arbitration_id >> 5] = od.decode_heartbeat(m.data)[1]
    return out


# --------------------------------------------------------------------------------------------------
# README walk-through
# --------------------------------------------------------------------------------------------------


def test_readme_walkthrough_runs_as_written(tmp_path) -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = text.split("<!-- readme-vcan:start -->", 1)[1].split("<!-- readme-vcan:end -->", 1)[0]
    lines = [ln for ln in block.split("```sh", 1)[1].split("```", 1)[0].splitlines() if ln.strip()]
    assert any(".venv/bin/omr run" in ln for ln in lines) and any(".venv/bin/omr plant" in ln for ln in lines)
    # a fresh folder with the checkout's files (outputs land there, not in the checkout); each omr line must
    # succeed, the vcan set-up line may fail (vcan0 exists in this guest)
    work = tmp_path / "clone"
    work.mkdir()
    for name in ("Makefile", "pyproject.toml", "config", ".venv", "README.md"):
        (work / name).symlink_to(ROOT / name)
    script = ["set -u", 'sudo() { "$@"; }  # root in this guest']
    for ln in lines:
        cmd = ln.split("  #", 1)[0].rstrip()
        if cmd.startswith(".venv/bin/omr") and not cmd.endswith("&"):
            script.append(f'{cmd} || {{ echo "README LINE FAILED ($?): {cmd}"; exit 1; }}')
        else:
            script.append(cmd)
    (work / "walkthrough.sh").write_text("\n".join(script) + "\n", encoding="utf-8")
    r = subprocess.run(["bash", "walkthrough.sh"], cwd=work, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    for wheel in range(3):
        assert f"wheel {wheel} (node {wheel}): found" in out, out[-3000:]
    assert "WATCHDOG_TIMER_EXPIRED" in out, out[:3000]  # idle drives, watchdog on: what the bring-up has to clear
    m = json.loads((work / "out" / "run" / "blf-dsc" / "metrics.json").read_text())
    assert m["safety"]["stop_reason"] == "completed", m["safety"]
    assert re.search(r"omr run: t +\d", out), out[-3000:]  # the status line, once a second


# --------------------------------------------------------------------------------------------------
# plant, probe, run, clean stop
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_plant_probe_run_and_a_clean_stop(tmp_path, recorder: Recorder, protocol: str) -> None:
    cfg = load_config(CONFIGS[protocol])
    nodes = NODES[protocol]
    out = tmp_path / "out"
    with plant(protocol, recorder, tmp_path) as log:
        p = omr("probe", "--config", str(CONFIGS[protocol]), "--seconds", "1")
        assert p.returncode == 0, p.stdout + p.stderr
        assert json.loads(p.stdout.strip().splitlines()[-1])["found"] == nodes
        k = recorder.mark()
        r = omr("run", "--config", str(CONFIGS[protocol]), "--duration", "4", "--out", str(out))
        time.sleep(1.5)  # the drives' heartbeats after the run (10 Hz)
        msgs = recorder.since(k)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    m = json.loads((out / "blf-dsc" / "metrics.json").read_text())
    assert m["safety"]["stop_reason"] == "completed" and m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["max_abs_torque"]) <= 1.0 + 1e-9
    print(f"\n{protocol}: loop {m['loop']['rate_hz']:.0f} Hz (config {1 / cfg.sim.Ts:.0f} Hz), "
          f"{m['loop']['deadline_misses']} misses, step p99 {m['loop']['step_us']['p99']:.0f} µs")
    # the plant's true state (not the estimate) stayed inside every bound, and tracking got better
    hist = _true_history(log)
    moving = hist[hist[:, 0] > 0.0]
    assert len(moving) > 100
    c = cfg.constraints
    assert np.all(np.abs(moving[:, 1:4]) < np.asarray(c.kc1)) and np.all(np.abs(moving[:, 4:7]) < np.asarray(c.kc2))
    # the bus: driven, then zero torque and (ODrive) IDLE for every axis
    assert stopcheck.nonzero_torque_sent(msgs, protocol)
    assert stopcheck.left_safe(msgs, protocol, nodes) == dict.fromkeys(nodes, "ok")
    if protocol == "odrive":
        assert _odrive_states_after(msgs, nodes) == dict.fromkeys(nodes, int(od.AxisState.IDLE))


# --------------------------------------------------------------------------------------------------
# bring-up failures
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("protocol", "faults", "expect"), [
    ("odrive", {"wheel_dropout": {"wheel": 1, "start_s": 0.0}}, "wheel 1 (node 1): no heartbeat and no encoder"),
    ("dji", {"wheel_dropout": {"wheel": 2, "start_s": 0.0}}, "wheel 2 (node 3): no feedback frame 0x203"),
    ("odrive", {"driver_error": {"wheel": 2, "at_s": 0.0, "code": 0x100, "persistent": True}},
     "wheel 2 (node 2): axis error 0x100 (ENCODER_FAILED) is still reported after Clear_Errors"),
], ids=["odrive-missing", "dji-missing", "odrive-in-error"])
def test_a_bring_up_failure_is_exit_1_naming_wheel_and_node(tmp_path, recorder, protocol, faults, expect) -> None:
    with plant(protocol, recorder, tmp_path, faults=faults):
        k = recorder.mark()
        r = omr("run", "--config", str(CONFIGS[protocol]), "--duration", "5", "--out", str(tmp_path / "out"))
        msgs = recorder.since(k)
    assert r.returncode == 1, r.stdout + r.stderr
    assert expect in r.stderr and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "nothing was left armed" in r.stderr
    assert all(v == "ok" for v in stopcheck.left_safe(msgs, protocol, NODES[protocol]).values())
    if protocol == "odrive":  # the bring-up stopped before any closed-loop request
        assert not any(m.arbitration_id & 0x1F == od.SET_AXIS_STATE and od.decode_set_axis_state(m.data) == 8
                       for m in msgs if len(m.data) == 8)


# --------------------------------------------------------------------------------------------------
# signals during a realtime run
# --------------------------------------------------------------------------------------------------


def _torque_zero_time(msgs: list[can.Message], protocol: str) -> float:
    """Bus time of the first command after which every command is zero."""
    cmds = []
    for m in msgs:
        if len(m.data) != 8 or m.is_extended_id:
            continue
        if protocol == "odrive" and m.arbitration_id & 0x1F == od.SET_INPUT_TORQUE:
            cmds.append((m.timestamp, od.decode_input_torque(m.data) != 0.0))
        elif protocol == "dji" and m.arbitration_id == 0x200:
            cmds.append((m.timestamp, any(int.from_bytes(m.data[i:i + 2], "big") for i in range(0, 6, 2))))
    last = max(i for i, (_, nonzero) in enumerate(cmds) if nonzero)
    return cmds[last + 1][0]


@pytest.mark.parametrize(("protocol", "sig"), [("odrive", signal.SIGHUP), ("odrive", signal.SIGTERM),
                                               ("dji", signal.SIGHUP)], ids=["odrive-SIGHUP", "odrive-SIGTERM",
                                                                             "dji-SIGHUP"])
def test_a_signal_during_a_run_stops_it_at_once_with_results(tmp_path, recorder, protocol, sig) -> None:
    cfg = load_config(CONFIGS[protocol])
    out = tmp_path / "out"
    with plant(protocol, recorder, tmp_path):
        k = recorder.mark()
        err = tmp_path / "run.stderr"
        with err.open("w") as fe:
            proc = subprocess.Popen([*OMR, "run", "--config", str(CONFIGS[protocol]), "--duration", "60",
                                     "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=fe, text=True,
                                    preexec_fn=as_from_a_terminal)
        try:
            end = time.monotonic() + START_S
            while time.monotonic() < end and not re.search(r"omr run: t +[1-9]", err.read_text()):
                assert proc.poll() is None, err.read_text()
                time.sleep(0.1)
            t_sig = time.time()  # the kernel's frame timestamps are on this clock
            proc.send_signal(sig)
            t_sent = time.time()  # kill(2) has returned: the signal is pending in omr run
            stdout, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
        msgs = recorder.since(k)
    assert proc.returncode == 1, (stdout, err.read_text()[-3000:])
    m = json.loads((out / "blf-dsc" / "metrics.json").read_text())
    assert m["safety"]["stop_reason"] == "signal" and sig.name in m["safety"]["stop_detail"], m["safety"]
    assert (out / "blf-dsc" / "trace.csv").stat().st_size > 0 and (out / "blf-dsc" / "can.blf").is_file()
    # The promise is measured from the moment kill(2) returned, when the signal is pending in omr run. Reading
    # the clock and sending are two steps of this process, which on the guest's one CPU may wait tens of ms
    # between them behind the SCHED_FIFO processes (omr run, omr plant) and the recorder's thread (CI once saw
    # 48 ms): that gap is the test's own scheduling, reported and bounded loosely, not the runtime's latency.
    t_zero = _torque_zero_time(msgs, protocol)
    latency, sending = t_zero - t_sent, t_sent - t_sig
    stall = m["loop"]["jitter_us"]["max"] * 1e-6
    print(f"\n{protocol} {sig.name}: zero torque {latency * 1e3:.1f} ms after the signal was sent "
          f"(period {cfg.sim.Ts * 1e3:g} ms, worst stall {stall * 1e3:.1f} ms; sending it took {sending * 1e3:.1f} ms)")
    assert latency <= 2 * cfg.sim.Ts + stall + 5e-3, (latency, stall, sending)
    assert t_zero - t_sig <= 1.0, (t_zero - t_sig, sending)  # at once by any measure: 1 s of a 60 s run
    assert stopcheck.left_safe(msgs, protocol, NODES[protocol]) == dict.fromkeys(NODES[protocol], "ok")


# --------------------------------------------------------------------------------------------------
# stage by stage (issue 10), across processes
# --------------------------------------------------------------------------------------------------

#: the stages, grouped by plant: a run that drives the robot leaves it coasting (a real robot would too), so
#: each of those gets a fresh plant; the stages before it never apply a torque (the robot stands still)
STAGE_GROUPS = [["bring-up-raise", "bring-up-sigterm", "first-cycle-raise", "mid-run-raise"], ["mid-run-sighup"],
                ["results-raise"]]


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_stage_by_stage_every_armed_axis_is_stopped(tmp_path, recorder, protocol) -> None:
    """``omr run`` fails or is signalled at each stage in turn (tests/failpoints.py), against ``omr plant``."""
    verdicts = {}
    for group in STAGE_GROUPS:
        with plant(protocol, recorder, tmp_path):
            for stage in group:
                _stage(stage, protocol, recorder, tmp_path, verdicts)
    assert list(verdicts) == [s for g in STAGE_GROUPS for s in g]
    for stage, (rc, verdict, drove, err) in verdicts.items():
        assert rc == 1, (stage, rc, err)
        if stage.endswith("raise"):
            assert "InjectedError" in err, (stage, err)
        assert verdict == dict.fromkeys(NODES[protocol], "ok"), (stage, verdict, err)
        if stage.startswith(("mid-run", "results")):
            assert drove, (stage, err)  # the robot was being driven: the zeros at the end are the stop's


def _stage(stage: str, protocol: str, recorder: Recorder, tmp_path: Path, verdicts: dict) -> None:
    """Run ``omr run`` failing at ``stage``; note (exit code, bus verdict, whether it drove, its output)."""
    k = recorder.mark()
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "failpoints.py"), stage, "run", "--config",
                        str(CONFIGS[protocol]), "--duration", "2", "--out", str(tmp_path / stage), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180, preexec_fn=as_from_a_terminal)
    time.sleep(0.3)  # the last frames reach the recorder
    msgs = recorder.since(k)
    verdicts[stage] = (r.returncode, stopcheck.left_safe(msgs, protocol, NODES[protocol]),
                       stopcheck.nonzero_torque_sent(msgs, protocol), r.stdout[-600:] + r.stderr[-1500:])
