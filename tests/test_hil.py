"""Lockstep HIL of the paper scenario over the full CAN path (issue 3's must-shows), both protocols."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from firmware_py.config import load_config
from hil.runner import HILOptions, run_hil
from hil.sim import simulate

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law

ROOT = Path(__file__).resolve().parents[1]
PUBLIC_DBC = ROOT.parent / "shared" / "data" / "odrive-cansimple.dbc"


@pytest.fixture(scope="module")
def cfg():
    return load_config(PAPER_YAML)


@pytest.fixture(scope="module")
def sim_blf(cfg):
    return simulate(cfg, "blf-dsc").metrics


@pytest.fixture(scope="module", params=["odrive", "dji"])
def hil_run(request, cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"hil-{request.param}")
    m, rc = run_hil(cfg, HILOptions(protocol=request.param, bus="virtual", clock="lockstep", out=out,
                                    figures=False))
    return request.param, m, rc, out / "blf-dsc"


@pytest.mark.slow
def test_lockstep_hil_keeps_constraints_and_tracks_like_the_sim(hil_run, sim_blf):
    protocol, m, rc, _ = hil_run
    assert rc == 0 and m["safety"]["stop_reason"] == "completed", m["safety"]
    assert m["steps"] == 50_000 and m["duration_s"] == pytest.approx(50.0)
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["max_state_ratio"]["x1"]) < 1.0 and max(m["max_state_ratio"]["x2"]) < 1.0
    assert max(m["max_abs_torque"]) <= 1.0 + 1e-9
    # quantisation and estimation are the only differences: final error within 2× of omr sim's, per axis
    for h, s in zip(m["final_rms_error"], sim_blf["final_rms_error"], strict=True):
        assert h <= 2.0 * s, (protocol, m["final_rms_error"], sim_blf["final_rms_error"])


@pytest.mark.slow
def test_hil_metrics_have_loop_can_estimator_and_safety(hil_run):
    protocol, m, _, folder = hil_run
    for key in ("rate_hz", "deadline_misses", "jitter_us", "step_us"):
        assert key in m["loop"]
    from firmware_py import kernels

    assert m["loop"]["kernels"] == kernels.name()  # which arithmetic ran: "c" (compiled) or "python"
    assert set(m["loop"]["jitter_us"]) >= {"p50", "p99", "max"} and set(m["loop"]["step_us"]) >= {"p50", "p99"}
    per_cycle_rx = 3  # one motion feedback per wheel per cycle (plus ODrive heartbeats)
    assert m["can"]["rx"] >= per_cycle_rx * 50_000 and m["can"]["rejected"] == 0 and m["can"]["dropped"] == 0
    tx_per_cycle = 3 if protocol == "odrive" else 1
    assert m["can"]["tx"] >= tx_per_cycle * 50_000
    # bus load: ODrive 6 frames/ms ≈ 81 %, DJI 4 frames/ms ≈ 54 % of 1 Mbit/s at worst-case stuffing
    assert 0.4 < m["can"]["bus_load"] < 0.9
    # the estimator's velocity error against the true plant, bounded on the scenario
    assert max(m["estimator"]["velocity_rms_error"]) < 3e-3, m["estimator"]
    assert max(m["estimator"]["pose_rms_error"]) < 5e-3, m["estimator"]
    cols = (folder / "trace.csv").open().readline().strip().split(",")
    assert cols[:16] == ["t", "x", "y", "theta", "vx", "vy", "omega", "x_d", "y_d", "theta_d",
                         "tau1", "tau2", "tau3", "v1", "v2", "v3"]
    assert {"est_vx", "est_vy", "est_omega"} <= set(cols)


@pytest.mark.slow
def test_can_log_reads_back_and_decodes_with_the_public_dbc(hil_run):
    protocol, m, _, folder = hil_run
    msgs = list(can.LogReader(str(folder / "can.blf")))
    assert len(msgs) >= m["can"]["tx"] + m["can"]["rx"] - 10  # the listener saw every frame of the run
    if protocol != "odrive":
        # DJI: 0x200 commands within the C620 range, feedback from ESC 1..3
        ids = {msg.arbitration_id for msg in msgs}
        assert {0x200, 0x201, 0x202, 0x203} <= ids
        return
    if not PUBLIC_DBC.is_file():
        pytest.skip(f"public ODrive DBC not found at {PUBLIC_DBC}")
    db = cantools.database.load_file(str(PUBLIC_DBC))
    torques, feedback_axes = [], set()
    for msg in msgs:
        node, cmd = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
        if cmd == 0x00E:
            sig = db.decode_message(msg.arbitration_id, msg.data)
            torques.append(sig["Input_Torque"])
        elif cmd == 0x009:
            db.decode_message(msg.arbitration_id, msg.data)
            feedback_axes.add(node)
    torques = np.array(torques)
    assert len(torques) >= 3 * 50_000
    assert np.all(np.abs(torques) <= 1.0 + 1e-6)  # every torque command within limits (gear ratio 1)
    assert feedback_axes == {0, 1, 2}
