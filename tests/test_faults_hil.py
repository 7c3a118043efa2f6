"""Issue #4 must-shows: the fault scenarios of config/faults/ in a lockstep HIL on the python-can virtual bus.

Every run: the paper config (config/paper.yaml: sim.Ts = 1 ms, safety.feedback_timeout_s = 20 ms,
safety.stop_cycles = 5, tau_max = tau_min = 1 N·m, kc1/kc2 as in CONTROL.md §5), the BLF-DSC, ODrive
CANSimple unless said otherwise, 8 s of simulated time; the time-triggered faults start at t = 5 s as the
scenario files have them (read from the files, not repeated here). A no-fault run of the same length is the
baseline for "degrades only a little" and for the frame counts.

Lockstep is deterministic (seeded faults, the plant interleaved with the loop), so the comparisons with the
baseline are exact where nothing in the fault can change them, and loose (stated) where it does.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drivers import odrive as od
from firmware_py.config import load_config
from hil.faults import load_faults
from hil.runner import HILOptions, run_hil

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law

ROOT = Path(__file__).resolve().parents[1]
FAULTS = ROOT / "config" / "faults"
DURATION = 8.0  # s of simulated time per run (issue #4: keep runs short; faults at 5 s)

COMPLETES = [
    ("feedback-loss-20", "odrive"),
    ("latency-2ms", "odrive"),
    ("malformed-frames", "odrive"),
    ("plant-uncertainty", "odrive"),
    ("malformed-frames", "dji"),
]
SAFE_STOPS = ["bus-silence", "wheel-dropout", "driver-error"]
#: (stop_reason, words stop_detail must contain): the scenario files' "Expected outcome" comments
STOP_DETAIL = {
    "bus-silence": ("stale_feedback", ("wheel 0 (node 0)",)),  # the first wheel in order
    "wheel-dropout": ("stale_feedback", ("wheel 2 (node 2)",)),
    "driver-error": ("driver_error", ("wheel 1 (node 1)", "0x40")),
}


@pytest.fixture(scope="module")
def cfg():
    return load_config(PAPER_YAML)


class _Runs:
    """Each (scenario, protocol) run once per module, on first use."""

    def __init__(self, cfg, tmp_path_factory) -> None:
        self.cfg = cfg
        self.tmp = tmp_path_factory
        self.cache: dict[tuple[str, str], tuple[dict[str, Any], int, Path]] = {}

    def get(self, scenario: str | None, protocol: str = "odrive") -> tuple[dict[str, Any], int, Path]:
        key = (scenario or "none", protocol)
        if key not in self.cache:
            out = self.tmp.mktemp(f"{key[0]}-{protocol}")
            faults = FAULTS / f"{scenario}.yaml" if scenario else None
            m, rc = run_hil(self.cfg, HILOptions(protocol=protocol, bus="virtual", clock="lockstep",
                                                 duration=DURATION, faults=faults, out=out, figures=False))
            self.cache[key] = (m, rc, out / "blf-dsc")
        return self.cache[key]


@pytest.fixture(scope="module")
def runs(cfg, tmp_path_factory) -> _Runs:
    return _Runs(cfg, tmp_path_factory)


def fault_time(scenario: str) -> float:
    """The scenario file's own fault time (silence.start_s / wheel_dropout.start_s / driver_error.at_s)."""
    f = load_faults(FAULTS / f"{scenario}.yaml")
    for t in (f.silence.start_s, f.wheel_dropout.start_s, f.driver_error.at_s):
        if t is not None:
            return t
    raise AssertionError(f"{scenario}: no time-triggered fault")


def odrive_commands(folder: Path, nodes=(0, 1, 2)) -> list[tuple[int, float, int, int, float | int]]:
    """The controller's ODrive commands in the CAN log, in log (= bus) order: (index, timestamp, node, cmd, value).

    Only the configured nodes (paper config: 0, 1, 2): malformed-frames puts garbage with other nodes' command
    ids on the bus (its unknown-id kind), which is not the controller's.
    """
    out = []
    for k, msg in enumerate(can.LogReader(str(folder / "can.blf"))):
        node, cmd = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
        if msg.is_error_frame or msg.is_remote_frame or len(msg.data) != 8 or node not in nodes:
            continue
        if cmd == od.SET_INPUT_TORQUE:
            out.append((k, msg.timestamp, node, cmd, od.decode_input_torque(msg.data)))
        elif cmd == od.SET_AXIS_STATE:
            out.append((k, msg.timestamp, node, cmd, od.decode_set_axis_state(msg.data)))
    return out


def assert_constraints_and_limits(cfg, m: dict[str, Any]) -> None:
    # |x1| < kc1, |x2| < kc2 at every step (CONTROL.md §2), |τ| ≤ tau_max = 1 N·m (config/paper.yaml)
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}, m["violation_time_s"]
    assert max(m["max_state_ratio"]["x1"]) < 1.0 and max(m["max_state_ratio"]["x2"]) < 1.0, m["max_state_ratio"]
    assert max(m["max_abs_torque"]) <= max(cfg.constraints.tau_max) + 1e-9, m["max_abs_torque"]
    assert len(m["final_rms_error"]) == 3 and all(math.isfinite(e) for e in m["final_rms_error"])


# --------------------------------------------------------------------------------------------------
# scenarios that must complete
# --------------------------------------------------------------------------------------------------


def test_baseline_completes(cfg, runs) -> None:
    m, rc, _ = runs.get(None)
    assert rc == 0 and m["safety"]["stop_reason"] == "completed", m["safety"]
    assert m["steps"] == round(DURATION / cfg.sim.Ts) and m["can"]["rejected"] == 0 and m["can"]["dropped"] == 0
    assert_constraints_and_limits(cfg, m)


@pytest.mark.parametrize(("scenario", "protocol"), COMPLETES, ids=[f"{s}-{p}" for s, p in COMPLETES])
def test_scenario_completes_within_constraints(cfg, runs, scenario: str, protocol: str) -> None:
    assert load_faults(FAULTS / f"{scenario}.yaml").expected.outcome == "completes"
    m, rc, folder = runs.get(scenario, protocol)
    assert rc == 0, m["safety"]
    assert m["safety"]["stop_reason"] == "completed" and m["safety"]["state"] == "stopped", m["safety"]
    assert m["steps"] == round(DURATION / cfg.sim.Ts)  # the loop ran the whole horizon, no crash, no early stop
    assert m["duration_s"] == pytest.approx(DURATION)
    assert_constraints_and_limits(cfg, m)
    # tracking degrades only a little: final rms error (last 20 % of the run) ≤ 1.25 × the no-fault run's,
    # per axis (observed within 0.2 % of it; 8 s is still in the transient from the paper's initial error)
    base = runs.get(None, "odrive")[0] if protocol == "odrive" else None
    if base is not None:
        for e, b in zip(m["final_rms_error"], base["final_rms_error"], strict=True):
            assert e <= 1.25 * b, (scenario, m["final_rms_error"], base["final_rms_error"])
    if protocol == "odrive":
        # and every torque command on the bus within ±tau_max (gear ratio 1 in the paper config)
        nodes = cfg.motors.drives().node_ids
        tau = np.array([v for _, _, _, cmd, v in odrive_commands(folder, nodes) if cmd == od.SET_INPUT_TORQUE])
        # the log is complete: one Set_Input_Torque per axis per cycle at least (a dead log writer gives fewer)
        assert len(tau) >= 3 * m["steps"], len(tau)
        assert np.all(np.abs(tau) <= max(cfg.constraints.tau_max) + 1e-6), np.abs(tau).max()


def test_feedback_loss_loses_a_fifth_of_the_feedback(cfg, runs) -> None:
    m, _, _ = runs.get("feedback-loss-20")
    base, _, _ = runs.get(None)
    p = load_faults(FAULTS / "feedback-loss-20.yaml").loss.probability  # 0.2
    # feedback frames: 3 per cycle (hil.encoder_rate_hz = 1 kHz = the control rate); heartbeats untouched
    lost = (base["can"]["rx"] - m["can"]["rx"]) / (3 * m["steps"])
    # binomial σ over 24 000 frames ≈ 0.0026: ±0.02 is ~8σ, yet catches "nothing lost" and "all lost"
    assert abs(lost - p) < 0.02, lost


def test_latency_is_really_applied(cfg, runs) -> None:
    m, _, _ = runs.get("latency-2ms")
    base, _, _ = runs.get(None)
    # 2 ms late feedback at up to ~0.2 m/s: the estimate lags the true pose by ~v·2 ms ≈ 4e-4 m; without the
    # fault the pose error is quantisation only (~2e-5). Observed 6–15 × the baseline per axis; require 3 ×.
    for e, b in zip(m["estimator"]["pose_rms_error"], base["estimator"]["pose_rms_error"], strict=True):
        assert e > 3.0 * b, (m["estimator"], base["estimator"])
    # no frame is lost, only the ones still in flight at the end (2 cycles × 3 wheels, + heartbeats)
    assert 0 <= base["can"]["rx"] - m["can"]["rx"] <= 12


def test_plant_uncertainty_changes_the_true_motion(cfg, runs) -> None:
    _, _, folder = runs.get("plant-uncertainty")
    _, _, base_folder = runs.get(None)
    cols = (folder / "trace.csv").open().readline().strip().split(",")
    a = np.loadtxt(folder / "trace.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(base_folder / "trace.csv", delimiter=",", skiprows=1)
    j = [cols.index(c) for c in ("vx", "vy", "omega")]
    assert a.shape == b.shape
    # friction × 5 and mass × 1.2 from t = 0: the true velocities differ from the nominal plant's run
    # (observed up to 4e-3 m/s); a scenario that did nothing would give 0
    assert np.abs(a[:, j] - b[:, j]).max() > 1e-3


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_malformed_frames_are_rejected_counted_and_harmless(cfg, runs, protocol: str) -> None:
    m, _, _ = runs.get("malformed-frames", protocol)
    rate = load_faults(FAULTS / "malformed-frames.yaml").malformed.rate  # 0.05, mode insert
    rejected, rx = m["can"]["rejected"], m["can"]["rx"]
    assert rejected > 0
    real = rx - rejected  # the real frames still arrive (mode: insert)
    # a malformed companion after ~5 % of the drives' frames (binomial σ ≈ 34 of ~24 000: ±20 % is ~7σ)
    assert rejected == pytest.approx(rate * real, rel=0.2), (rejected, real)
    if protocol == "odrive":
        base, _, _ = runs.get(None)
        # every garbage frame rejected, no real one: the accepted frames are exactly the no-fault run's ...
        assert real == base["can"]["rx"]
        # ... and so is everything computed from them (the rejected frames change nothing)
        assert m["final_rms_error"] == pytest.approx(base["final_rms_error"], rel=1e-9)
        assert m["estimator"]["velocity_rms_error"] == pytest.approx(base["estimator"]["velocity_rms_error"],
                                                                     rel=1e-9)
    else:
        # DJI: 3 feedback frames per cycle (C620 at 1 kHz), steps + stop cycles (+1 start-up cycle)
        assert abs(real - 3 * m["steps"]) <= 3 * (cfg.safety.stop_cycles + 2), (real, m["steps"])


# --------------------------------------------------------------------------------------------------
# scenarios that must end in a safe stop
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", SAFE_STOPS)
def test_safe_stop_reason_latency_and_constraints(cfg, runs, scenario: str) -> None:
    expected = load_faults(FAULTS / f"{scenario}.yaml").expected
    reason, words = STOP_DETAIL[scenario]
    assert expected.outcome == "safe_stop" and expected.stop_reason == reason  # the file agrees with this test
    m, rc, _ = runs.get(scenario)
    s = m["safety"]
    assert rc == 1, s  # a safety stop is a failed run (SYSTEM.md exit codes; hil.runner)
    assert s["stop_reason"] == reason and s["state"] == "stopped", s
    for w in words:
        assert w in s["stop_detail"], s["stop_detail"]
    t_fault = fault_time(scenario)  # 5.0 s in all three files
    Ts, timeout = cfg.sim.Ts, cfg.safety.feedback_timeout_s  # 1 ms, 20 ms
    latency = s["stop_time_s"] - t_fault
    # issue #4: stop within feedback_timeout_s + 2 control periods of the fault (22 ms)
    assert latency <= timeout + 2 * Ts + 1e-9, s
    if reason == "stale_feedback":
        # and not before the timeout can have run out: the last feedback came at most one period before the
        # fault, so the stop is ≥ fault + timeout − Ts (observed: exactly that, 19 ms); −2 Ts for rounding
        assert latency >= timeout - 2 * Ts, s
        # the supervisor's own latency, measured from last feedback + timeout: ≤ 2 periods (bus-silence.yaml)
        assert 0.0 <= s["stop_latency_ms"] <= 2 * Ts * 1e3 + 1e-6, s
    else:
        assert latency >= 0.0, s  # not before the error exists
    # the run went on normally until the fault: about t_fault / Ts cycles
    assert m["steps"] >= round(t_fault / Ts)
    assert_constraints_and_limits(cfg, m)


@pytest.mark.parametrize("scenario", SAFE_STOPS)
def test_safe_stop_sends_only_zero_torque_then_idle(cfg, runs, scenario: str) -> None:
    m, _, folder = runs.get(scenario)
    t_stop = m["safety"]["stop_time_s"]
    Ts = cfg.sim.Ts
    nodes = list(cfg.motors.drives().node_ids)  # 0, 1, 2
    cmds = odrive_commands(folder, nodes)
    torques = [c for c in cmds if c[3] == od.SET_INPUT_TORQUE]
    # lockstep: the log's timestamps are simulated time; the first frame stamped at the stop cycle starts the
    # stop. Frames after it are taken in log order (the final stop frames of MotorGroup.stop carry no simulated
    # time, see test_lockstep_log_timestamps_are_simulated_time)
    first = next(k for k, ts, _, _, _ in torques if ts >= t_stop - 1e-6)
    before = [v for k, ts, _, _, v in torques if k < first and ts >= t_stop - 10 * Ts]
    after = [(ts, node, v) for k, ts, node, _, v in torques if k >= first]
    assert len(torques) >= 3 * m["steps"]  # the log is complete (one torque per axis per cycle at least)
    assert any(abs(v) > 1e-3 for v in before)  # the robot was being driven right up to the stop
    assert after and all(v == 0.0 for _, _, v in after), [a for a in after if a[2] != 0.0][:5]
    for n in nodes:
        # zero torque for stop_cycles cycles after the stopping cycle (safety.stop_cycles = 5), every axis
        zeros = [ts for ts, node, v in after if node == n and t_stop - 1e-6 <= ts <= t_stop + 10 * Ts]
        assert len(zeros) >= cfg.safety.stop_cycles, (n, zeros)
        last_torque = [c for c in torques if c[2] == n][-1]
        assert last_torque[4] == 0.0
        states = [c for c in cmds if c[2] == n and c[3] == od.SET_AXIS_STATE]
        # ... and at the very end the axis is put to IDLE (1), after its last torque command
        assert states and states[-1][4] == od.AxisState.IDLE and states[-1][0] > last_torque[0], states[-3:]


def test_lockstep_log_timestamps_are_simulated_time(runs) -> None:
    _, _, folder = runs.get("bus-silence")
    ts = np.array([msg.timestamp for msg in can.LogReader(str(folder / "can.blf"))])
    assert np.all(np.diff(ts) >= 0.0), np.flatnonzero(np.diff(ts) < 0.0)[:5]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_can_log_is_complete_whatever_the_virtual_channel_name(cfg, tmp_path) -> None:
    m, rc = run_hil(cfg, HILOptions(bus="virtual", channel="omr-test-99999", clock="lockstep", duration=0.3,
                                    out=tmp_path, figures=False))
    assert rc == 0
    tau = [c for c in odrive_commands(tmp_path / "blf-dsc") if c[3] == od.SET_INPUT_TORQUE]
    assert len(tau) >= 3 * m["steps"]
