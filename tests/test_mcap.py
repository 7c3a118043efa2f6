"""``--mcap``: a run's trace and its CAN frames in one MCAP file, read back with the mcap package's reader."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.canlog import read_can_log
from tools.figures import read_table

pytest.importorskip("mcap")

from tools.mcapfile import frames_of, read_mcap


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("mcap")
    r = subprocess.run([sys.executable, "-m", "firmware_py", "hil", "--duration", "1", "--out", str(out),
                        "--no-figures", "--mcap"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return out / "blf-dsc"


def test_the_mcap_holds_every_frame_and_every_trace_row(run: Path) -> None:
    topics = read_mcap(run / "run.mcap")
    assert set(topics) == {"/can", "/omr/trace"}
    logged = list(read_can_log(run / "can.blf"))
    frames = frames_of(topics["/can"])
    assert len(frames) == len(logged) > 3 * 1000  # 1 s at 1 kHz, three torque commands per cycle and feedback
    # the same frames: ids, payloads and timestamps (to the ns of the MCAP log time)
    key = [(round(f.timestamp, 6), f.arbitration_id, bytes(f.data)) for f in frames]
    assert sorted(key) == sorted((round(f.timestamp, 6), f.arbitration_id, bytes(f.data)) for f in logged)
    assert sorted((f.arbitration_id, bytes(f.data)) for f in frames) == sorted(
        (f.arbitration_id, bytes(f.data)) for f in logged)
    tr = read_table(run / "trace.csv")
    rows = [d for _, d in topics["/omr/trace"]]
    assert len(rows) == len(tr["t"]) == 100  # 1000 steps, every 10th in the trace (sim.trace_every)
    for c in ("t", "x", "est_vx", "tau1", "theta_d"):
        np.testing.assert_allclose([r[c] for r in rows], tr[c], rtol=0, atol=1e-12)


def test_trace_rows_and_torque_frames_line_up_in_time(run: Path) -> None:
    """At a row's log time the ODrive Set_Input_Torque frame of axis 0 (id 0x00E) carries that row's tau1."""
    topics = read_mcap(run / "run.mcap")
    cmd = {ns: struct.unpack_from("<f", bytes(d["data"]))[0] for ns, d in topics["/can"] if d["id"] == 0x00E}
    checked = 0
    for ns, row in topics["/omr/trace"][1:-2]:
        assert ns in cmd, (ns, row["t"])
        assert cmd[ns] == pytest.approx(row["tau1"], abs=1e-6)  # float32 on the wire
        checked += 1
    assert checked >= 95


def test_omr_replay_mcap(run: Path, tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "firmware_py", "replay", str(run / "can.blf"), "--out", str(tmp_path),
                        "--no-figures", "--mcap"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    topics = read_mcap(tmp_path / "replay.mcap")
    assert len(topics["/omr/replay"]) == 1000 + 5  # every cycle of 1 s at 1 kHz and the 5 stop cycles
    assert len(topics["/can"]) == len(list(read_can_log(run / "can.blf")))
