"""The HIL over the kernel's CAN: controller and plant in two processes on socketcan/vcan0.

Marked ``vcan``: skipped where vcan0 is absent; ``.ci/run`` runs them inside User-Mode Linux.
"""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from firmware_py.config import load_config
from hil.runner import HILOptions, run_hil

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law

pytestmark = pytest.mark.vcan


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_lockstep_hil_on_vcan_two_processes(tmp_path, protocol):
    cfg = load_config(PAPER_YAML)
    m, rc = run_hil(cfg, HILOptions(protocol=protocol, bus="socketcan", channel="vcan0", clock="lockstep",
                                    duration=3.0, out=tmp_path, figures=False))
    assert rc == 0 and m["safety"]["stop_reason"] == "completed", (m["safety"], m["loop"], m["can"])
    assert m["can"]["interface"] == "socketcan" and m["can"]["kernel_filters"] is True  # filters in the kernel
    assert m["steps"] == 3000
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0} and max(m["max_abs_torque"]) <= 1.0 + 1e-9
    assert m["can"]["rx"] >= 3 * 3000 and m["can"]["rejected"] == 0
    # the true state came back from the plant process (its log), and the estimate follows it
    assert max(m["estimator"]["velocity_rms_error"]) < 5e-3, m["estimator"]
    msgs = list(can.LogReader(str(tmp_path / "blf-dsc" / "can.blf")))
    assert len(msgs) >= m["can"]["tx"] + m["can"]["rx"] - 10


def test_plant_process_heartbeats_come_from_the_kernel_broadcast_manager(tmp_path):
    """``omr plant`` on vcan0, realtime: the ODrive heartbeats are BCM periodic tasks whose data follow the
    axis state (IDLE → CLOSED_LOOP after the start-up frames), at the configured 10 Hz."""
    import subprocess
    import sys
    import time

    from drivers.bus import open_bus
    from drivers.motor_group import MotorGroup
    from drivers.odrive import AxisState
    from drivers.protocol import get_protocol
    from firmware_py.drives import wheel_configs

    cfg = load_config(PAPER_YAML)
    cfg_file = tmp_path / "paper.yaml"
    # the plant at normal priority: under SCHED_FIFO (loop.sched_fifo, the default) it would take the CPU from
    # this test's reader in the uniprocessor UML guest, and the reader would see few of the heartbeats
    cfg_file.write_text((__import__("pathlib").Path(__file__).resolve().parents[1] / "config" / "paper.yaml")
                        .read_text() + "\nloop:\n  sched_fifo: false\n")
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "plant", "--config", str(cfg_file), "--bus",
                             "socketcan", "--channel", "vcan0", "--protocol", "odrive", "--clock", "realtime",
                             "--duration", "120"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        with open_bus("socketcan", "vcan0") as bus:
            group = MotorGroup(bus, get_protocol("odrive"), wheel_configs(cfg))
            end = time.monotonic() + 90.0  # the plant process imports slowly under UML
            while time.monotonic() < end and not group.ready():
                group.startup(timeout=1.0)
                group.send_torques((0.0, 0.0, 0.0))  # feed the drives' watchdog
            assert group.ready(), "the drives never reported closed loop in their heartbeats"
            assert list(group.feedback.axis_state) == [AxisState.CLOSED_LOOP_CONTROL] * 3
            # heartbeats keep coming at ~10 Hz from the kernel (count node 0's over 2 s; loose bounds)
            t_end, n = time.monotonic() + 2.0, 0
            while time.monotonic() < t_end:
                group.send_torques((0.0, 0.0, 0.0))
                msg = bus.recv(0.01)
                if msg is not None:
                    group.handle(msg)
                    if msg.arbitration_id == (0 << 5) | 0x001:
                        n += 1
            assert 5 <= n <= 60, n
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode(errors="replace")[-2000:]
