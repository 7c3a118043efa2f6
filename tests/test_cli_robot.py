"""``omr run``, ``omr probe``, ``omr spin`` through the CLI, against a realtime plant on a virtual bus.

The plant (``hil.plant_sim.PlantSimulator`` on the wall clock, in a thread: the drives are powered before the
command starts, as on a robot) answers on a python-can virtual channel named in the config's ``bus:``
section, so the commands run exactly as on the robot, with ``bus.interface: virtual`` instead of socketcan.
Config: config/hil-odrive-500hz.yaml (500 Hz, 0.25 s feedback timeout and 0.5 s drive watchdog: loose enough
for this shared VM's stalls). The same commands on a kernel vcan0 against ``omr plant`` in its own process:
tests/test_vcan_robot.py.
"""

from __future__ import annotations

import json
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest
import stopcheck
import yaml

from drivers.bus import open_bus
from firmware_py.config import load_config
from firmware_py.metrics import read_trace
from hil.plant_sim import PlantSimulator
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "config" / "hil-odrive-500hz.yaml"
NODES = {"odrive": [0, 1, 2], "dji": [1, 2, 3]}


def _config(tmp_path: Path, protocol: str, **sections: dict) -> tuple[Path, str]:
    channel = f"robot-{uuid.uuid4().hex[:8]}-v"
    data = yaml.safe_load(BASE.read_text(encoding="utf-8"))
    data["bus"] = {"interface": "virtual", "channel": channel}
    data["motors"] = {"protocol": protocol}
    data["sim"]["horizon"] = 10.0
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    path = tmp_path / f"robot-{protocol}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path, channel


@contextmanager
def _plant(path: Path, channel: str, node_ids: list[int] | None = None, error_on: int | None = None
           ) -> Iterator[PlantSimulator]:
    """The robot's stand-in, powered up: a realtime plant thread on ``channel`` (optionally with other node ids,
    or a persistent ENCODER_FAILED on one wheel)."""
    cfg = load_config(path)
    if node_ids is not None:
        section = replace(cfg.motors.drives(), node_ids=tuple(node_ids))
        cfg = replace(cfg, motors=replace(cfg.motors, **{cfg.motors.protocol: section}))
    with open_bus("virtual", channel) as bus:
        plant = PlantSimulator(cfg, bus, cfg.motors.protocol)
        plant.record = True
        if error_on is not None:
            plant.emulator.inject_error(error_on, 0x100, persistent=True)
        with running(plant):
            yield plant


@contextmanager
def running(plant: PlantSimulator) -> Iterator[PlantSimulator]:
    """The plant on the wall clock in a thread of its own (as the drives, powered before the controller)."""
    stop = threading.Event()
    th = threading.Thread(target=plant.run_realtime, args=(stop, 120.0), daemon=True)
    th.start()
    try:
        yield plant
    finally:
        stop.set()
        th.join(5.0)


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_probe_finds_the_three_drives(tmp_path, capsys, protocol: str) -> None:
    path, channel = _config(tmp_path, protocol)
    with _plant(path, channel):
        rc = main(["probe", "--config", str(path), "--seconds", "0.5"])
    out = capsys.readouterr().out
    assert rc == 0, out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["found"] == NODES[protocol] and summary["missing"] == [] and summary["unexpected"] == []
    for wheel, n in enumerate(NODES[protocol]):
        assert f"wheel {wheel} (node {n}): found" in out
    if protocol == "odrive":
        assert "heartbeat" in out and "IDLE" in out  # nothing armed them: probe sends nothing
    else:
        assert "feedback" in out and "rpm" in out


def test_probe_names_a_missing_node_and_a_stranger(tmp_path, capsys) -> None:
    path, channel = _config(tmp_path, "odrive")
    with _plant(path, channel, node_ids=[0, 1, 5]):
        rc = main(["probe", "--config", str(path), "--seconds", "0.5"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "wheel 2 (node 2): MISSING" in out and "node 5: not in the config" in out


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_run_brings_up_runs_and_stops_cleanly(tmp_path, capsys, protocol: str) -> None:
    path, channel = _config(tmp_path, protocol)
    out = tmp_path / "out"
    with _plant(path, channel) as plant:
        rc = main(["run", "--config", str(path), "--duration", "2", "--out", str(out)])
        axes_after = list(getattr(plant.emulator, "axis_state", []))
    cap = capsys.readouterr()
    folder = out / "blf-dsc"
    m = json.loads((folder / "metrics.json").read_text())
    assert rc == 0, (m["safety"], cap.err[-2000:])
    assert m["safety"]["stop_reason"] == "completed" and m["state_source"] == "estimate"
    assert m["bring_up"]["steps"][0] == "presence"
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0} and max(m["max_abs_torque"]) <= 1.0 + 1e-9
    # one status line per second while running, from the monitor thread (2 s run + bring-up)
    status = [ln for ln in cap.err.splitlines() if ln.startswith("omr run: t ")]
    assert len(status) >= 1 and "cycles/s" in status[-1] and "safety running" in status[0], cap.err
    cols, data = read_trace(folder / "trace.csv")
    assert len(data) == -(-m["steps"] // 5) and m["steps"] > 100  # every 5th cycle run (sim.trace_every = 5)
    assert cols[:16] == ["t", "x", "y", "theta", "vx", "vy", "omega", "x_d", "y_d", "theta_d",
                         "tau1", "tau2", "tau3", "v1", "v2", "v3"]
    assert not any(c.startswith("Ftrue") for c in cols)  # a robot's trace has no simulator's true F
    msgs = list(can.LogReader(str(folder / "can.blf")))
    assert stopcheck.left_safe(msgs, protocol, NODES[protocol]) == dict.fromkeys(NODES[protocol], "ok")
    assert stopcheck.nonzero_torque_sent(msgs, protocol)
    if protocol == "odrive":
        assert axes_after == [1, 1, 1]  # the drives themselves are IDLE again


def test_run_bring_up_failure_is_exit_1_naming_wheel_and_node(tmp_path, capsys) -> None:
    path, channel = _config(tmp_path, "odrive", safety={"startup_timeout_s": 0.5})
    with _plant(path, channel, error_on=1):
        rc = main(["run", "--config", str(path), "--duration", "2", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "wheel 1 (node 1): axis error 0x100 (ENCODER_FAILED) is still reported after Clear_Errors" in err
    assert "Traceback" not in err


def test_spin_turns_one_wheel_inside_the_limits(tmp_path, capsys) -> None:
    # the robot at rest (the paper's initial velocity would turn every wheel): a torque on wheel 1 alone turns
    # wheel 1 fastest, the same way round (M_w[1,1] = b1 + b2 L > |M_w[0,1]| = |b2 L − b1/2|, estimator.py)
    path, channel = _config(tmp_path, "odrive", initial={"x1": [0.0, 0.0, 0.0], "x2": [0.0, 0.0, 0.0]},
                            reference={"sinusoid": {"amplitude": [0.5, 0.5, 0.3], "frequency": [0.1, 0.1, 0.1]}})
    out = tmp_path / "spin"
    with _plant(path, channel) as plant:
        rc = main(["spin", "--config", str(path), "--wheel", "1", "--torque", "0.05", "--seconds", "1",
                   "--out", str(out), "--quiet"])
        speeds = plant.body.wheel_speeds()
    assert rc == 0, capsys.readouterr().err[-2000:]
    cols, data = read_trace(out / "spin" / "trace.csv")
    tau = data[:, [cols.index(c) for c in ("tau1", "tau2", "tau3")]]
    running = tau[:-10]  # the last rows may be the stop's zero torque
    assert np.all(running[:, 0] == 0.0) and np.all(running[:, 2] == 0.0)
    assert np.allclose(running[5:, 1], 0.05)
    assert speeds[1] > 0.01 and speeds[1] > abs(speeds[0]) and speeds[1] > abs(speeds[2]), speeds


def test_spin_refuses_a_torque_beyond_the_config(tmp_path, capsys) -> None:
    path, _ = _config(tmp_path, "odrive")
    rc = main(["spin", "--config", str(path), "--wheel", "0", "--torque", "3", "--seconds", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "outside wheel 0's limits -1 ≤ τ ≤ 1 N·m" in err and "Traceback" not in err
    assert main(["spin", "--config", str(path), "--wheel", "3", "--torque", "0.1", "--seconds", "1"]) == 2
    assert main(["spin", "--config", str(path), "--wheel", "0", "--torque", "0.1", "--seconds", "600"]) == 2
