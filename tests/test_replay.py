"""``omr replay``: a CAN log written by ``omr hil`` decodes offline into the loop's own estimates.

The replay uses the robot's MotorGroup (protocol decode, wheel conversion) and estimator; on a lockstep HIL log
it must reproduce the estimates the loop computed during the run (trace.csv's est_* columns) to the trace's
print precision, and the torques the loop commanded to float32 (ODrive) or one current step (DJI).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_UNKNOWN_ID, get_protocol
from firmware_py.config import load_config
from firmware_py.drives import wheel_configs
from hil.runner import HILOptions, run_hil
from tools.figures import read_table
from tools.replay import COLUMNS, FIGURES, replay

DURATION = 2.0  # s of the paper scenario: 2000 cycles at Ts = 1 ms


@pytest.fixture(scope="module", params=[("odrive", "blf"), ("dji", "log")])
def hil_log(request, tmp_path_factory):
    protocol, fmt = request.param
    cfg = load_config()
    cfg = replace(cfg, motors=replace(cfg.motors, protocol=protocol))
    out = tmp_path_factory.mktemp(f"replay-{protocol}")
    m, rc = run_hil(cfg, HILOptions(protocol=protocol, bus="virtual", clock="lockstep", duration=DURATION, out=out,
                                    figures=False, log_format=fmt))
    assert rc == 0, m["safety"]
    return cfg, out / "blf-dsc", fmt, m


def test_replay_reproduces_the_loops_estimates(hil_log, tmp_path: Path) -> None:
    cfg, run, fmt, m = hil_log
    res = replay(cfg, run / f"can.{fmt}", tmp_path, figures=False)
    tr = read_table(run / "trace.csv")
    rp = res.table
    # one row per loop cycle: the run's steps plus the safe stop's zero-torque cycles
    assert len(rp) == m["steps"] + cfg.safety.stop_cycles == 2000 + 5
    assert rp[0, 0] == 0.0 and rp[-1, 0] == pytest.approx((len(rp) - 1) * cfg.sim.Ts)
    idx = np.searchsorted(rp[:, 0], tr["t"] - 1e-9)
    assert np.abs(rp[idx, 0] - tr["t"]).max() < 1e-9
    col = {c: j for j, c in enumerate(COLUMNS)}
    # ODrive: the trace's print precision (9-10 significant digits); DJI: the replay's torques are the int16
    # currents the ESCs received (0.37 mN·m steps) where the loop fed its unrounded command to the filters'
    # prediction, a few 1e-8 m/s on 2 s here
    est_tol = 1e-8 if cfg.motors.protocol == "odrive" else 1e-6
    for c in ("est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega"):
        err = np.abs(rp[idx, col[c]] - tr[c]).max()
        assert err < est_tol, (c, err)
    # DJI commands are int16 currents: 20 A / 16384 per step × 0.3/19.2 N·m/A × 19.2 = 0.37 mN·m at the wheel,
    # rounded toward zero since c529852 (never more than asked): up to one step below the command
    tol = 1e-6 if cfg.motors.protocol == "odrive" else 20 / 16384 * 0.3 + 1e-9
    for j in range(3):
        err = np.abs(rp[idx, col[f"tau{j + 1}"]] - tr[f"tau{j + 1}"]).max()
        assert err <= tol, (j, err)
    s = res.summary
    assert s["cycles"] == len(rp) and s["frames"]["feedback"] >= 3 * 2000
    # the paper's ±1 N·m, as sent: DJI rounds the current to the nearest step, up to half a step (0.18 mN·m) over
    assert max(s["max_abs_torque"]) <= 1.0 + tol


def test_omr_replay_writes_the_trace_summary_and_figures(hil_log, tmp_path: Path) -> None:
    cfg, run, fmt, _ = hil_log
    if cfg.motors.protocol != "odrive":
        pytest.skip("one CLI run is enough")
    r = subprocess.run([sys.executable, "-m", "firmware_py", "replay", str(run / f"can.{fmt}"), "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2005 control cycles" in r.stdout
    header = (tmp_path / "replay.csv").open().readline().strip().split(",")
    assert tuple(header) == COLUMNS
    assert json.loads((tmp_path / "replay.json").read_text())["protocol"] == "odrive"
    for name in FIGURES:
        assert (tmp_path / name).stat().st_size > 10_000


def test_replay_with_the_wrong_protocol_says_to_check_the_config(hil_log, tmp_path: Path) -> None:
    cfg, run, fmt, _ = hil_log
    if cfg.motors.protocol != "odrive":
        pytest.skip("the ODrive log read as DJI is the case")
    dji = tmp_path / "dji.yaml"
    dji.write_text("motors:\n  protocol: dji\n")
    r = subprocess.run([sys.executable, "-m", "firmware_py", "replay", str(run / f"can.{fmt}"), "--config", str(dji),
                        "--out", str(tmp_path / "o"), "--no-figures"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "nothing to replay for motors.protocol = dji" in r.stderr and "check --config" in r.stderr


def test_replay_of_a_missing_log_is_exit_2(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "firmware_py", "replay", str(tmp_path / "none.blf")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no such CAN log file" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_decode_command_inverts_send_torques(protocol: str) -> None:
    """The group's command decoding is the inverse of its encoding through the same wheel configs."""
    import uuid

    from drivers.bus import open_bus

    cfg = load_config()
    cfg = replace(cfg, motors=replace(cfg.motors, protocol=protocol))
    tau = np.array([0.25, -0.5, 0.75])  # wheel N·m
    ch = f"t-{uuid.uuid4().hex[:8]}-v"
    with open_bus("virtual", ch) as tx, open_bus("virtual", ch) as rx:
        g_tx = MotorGroup(tx, get_protocol(protocol), wheel_configs(cfg), kernel_filters=False)
        g_rx = MotorGroup(rx, get_protocol(protocol), wheel_configs(cfg), kernel_filters=False)
        g_tx.send_torques(tau)
        out = np.zeros(3)
        n = 0
        while (msg := rx.recv(0.5)) is not None:
            mask = g_rx.handle_command(msg, out)
            assert mask > 0
            n |= mask
            if n == 0b111:
                break
    assert n == 0b111  # every wheel's command decoded (ODrive: one frame each; DJI: one frame for all three)
    # ODrive: float32; DJI: int16 current, 0.37 mN·m per step at the wheel, rounded toward zero (see above)
    np.testing.assert_allclose(out, tau, atol=1e-7 if protocol == "odrive" else 20 / 16384 * 0.3 + 1e-9)
    # a frame that is not one of the protocol's torque commands is rejected, nothing written
    p = get_protocol(protocol)
    p.configure(wheel_configs(cfg))
    buf = [9.0] * 3
    assert p.decode_command(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=bytes(8)), buf) \
        == REJECT_UNKNOWN_ID
    assert buf == [9.0] * 3
