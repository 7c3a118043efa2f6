"""The HIL over the kernel's CAN: controller and plant in two processes on socketcan/vcan0.

Marked ``vcan``: skipped where vcan0 is absent; ``.ci/run`` runs them inside User-Mode Linux.
"""

from __future__ import annotations

import can
import pytest

from firmware_py.config import load_config
from hil.runner import HILOptions, run_hil

pytestmark = pytest.mark.vcan


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_lockstep_hil_on_vcan_two_processes(tmp_path, protocol):
    cfg = load_config()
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
