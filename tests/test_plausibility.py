"""Bus input: finite is not the same as plausible (issue 10).

Before: the ODrive decoder accepted pos/vel of ±3.4e38 (finite float32s), so a wheel speed of 2e39 rad/s reached
the estimator. Now every protocol rejects feedback beyond physical limits with REJECT_VALUE, counted by the
motor group and in metrics.json (``can.rejected``, ``can.rejected_by_reason``). The speed limit comes from the
config: ``motors.max_wheel_speed``, by default 10 × the fastest wheel speed the velocity bounds allow.
"""

from __future__ import annotations

import json
import math
import tracemalloc
from pathlib import Path

import can
import pytest

from drivers import dji
from drivers import odrive as od
from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_REASONS, REJECT_VALUE, get_protocol
from drivers.wheel import WheelConfig, WheelFeedback
from firmware_py.config import load_config, parse_config, wheel_speed_limit
from firmware_py.drives import wheel_configs
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_default_limit_is_ten_times_the_wheel_speed_at_the_velocity_bounds() -> None:
    cfg = load_config(None)  # kc2 = (0.3, 0.25, 0.15), L = 0.5 m, r = 0.1 m
    # (√(0.3² + 0.25²) + 0.5 · 0.15) / 0.1 = (0.3905 + 0.075) / 0.1 = 4.655 rad/s; × 10
    assert wheel_speed_limit(cfg) == pytest.approx(46.55, abs=5e-3)
    assert wheel_speed_limit(parse_config({"motors": {"max_wheel_speed": 30.0}})) == 30.0
    assert all(w.max_speed == wheel_speed_limit(cfg) for w in wheel_configs(cfg))


def _odrive(limit: float = 10.0, gear: float = 2.0) -> od.ODriveProtocol:
    p = get_protocol("odrive")
    p.configure([WheelConfig(n, gear_ratio=gear, max_speed=limit) for n in (0, 1, 2)])
    return p


def _encoder(node: int, pos: float, vel: float) -> can.Message:
    return can.Message(arbitration_id=od.arbitration_id(node, od.GET_ENCODER_ESTIMATES), is_extended_id=False,
                       data=od.encode_encoder_estimates(pos, vel), timestamp=1.0)


@pytest.mark.parametrize(("pos", "vel"), [(0.0, 3.4e38), (0.0, -3.4e38), (3.4e38, 0.0), (-2.0**25, 0.0),
                                          (0.0, float("nan")), (float("inf"), 0.0)])
def test_odrive_rejects_finite_but_impossible_values(pos: float, vel: float) -> None:
    p, fb = _odrive(), WheelFeedback(3)
    assert p.decode(_encoder(1, pos, vel), fb) == REJECT_VALUE
    assert fb.motion_count[1] == 0 and fb.motor_vel[1] == 0.0 and not fb.fresh[1]


def test_odrive_speed_limit_is_at_the_motor_through_the_gear() -> None:
    # wheel limit 10 rad/s, gear 2: motor limit 20 rad/s = 3.183 rev/s; the frame carries rev/s at the motor
    p, fb = _odrive(limit=10.0, gear=2.0), WheelFeedback(3)
    lim_rev_s = 20.0 / (2 * math.pi)
    assert p.decode(_encoder(0, 1.5, 0.999 * lim_rev_s), fb) == 0
    assert fb.motor_vel[0] == pytest.approx(0.999 * 20.0, rel=1e-6)
    assert p.decode(_encoder(0, 1.5, 1.001 * lim_rev_s), fb) == REJECT_VALUE
    assert p.decode(_encoder(0, od.POS_LIMIT_REV * 0.999, 0.0), fb) == 0


def _dji(limit: float = 46.55) -> dji.DJIProtocol:
    p = get_protocol("dji")
    p.configure([WheelConfig(i, gear_ratio=dji.M3508_GEAR_RATIO, torque_constant=0.0156, max_speed=limit)
                 for i in (1, 2, 3)])
    return p


def _dji_frame(esc: int, rpm: int, current: int = 0, angle: int = 100) -> can.Message:
    return can.Message(arbitration_id=dji.feedback_id(esc), is_extended_id=False,
                       data=dji.encode_feedback(angle, rpm, current, 30), timestamp=1.0)


def test_dji_rejects_speeds_and_currents_no_m3508_reports() -> None:
    p, fb = _dji(), WheelFeedback(3)
    # 46.55 rad/s at the wheel × 19.2 = 893.9 rad/s = 8536 rpm at the rotor (an M3508 runs ≈ 9000 rpm unloaded)
    assert p.decode(_dji_frame(1, 8500), fb) == 0
    assert p.decode(_dji_frame(1, 8600), fb) == REJECT_VALUE
    assert p.decode(_dji_frame(1, -32768), fb) == REJECT_VALUE
    assert p.decode(_dji_frame(2, 0, current=16384), fb) == 1
    assert p.decode(_dji_frame(2, 0, current=-16385), fb) == REJECT_VALUE  # beyond the ±16384 command scale
    assert p.decode(_dji_frame(3, 0, angle=8192), fb) == REJECT_VALUE  # (already before: one rotor turn)
    assert fb.motion_count.tolist() == [1, 1, 0]


def test_decode_allocates_nothing_it_keeps() -> None:
    # the hot path: precomputed limits, comparisons only (no exceptions, no new lists per frame)
    p, fb = _odrive(), WheelFeedback(3)
    frames = [_encoder(i % 3, 0.1 * i, 3.4e38 if i % 2 else 0.5) for i in range(200)]
    for m in frames[:10]:
        p.decode(m, fb)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for m in frames:
        p.decode(m, fb)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert after - before < 1024


def test_motor_group_counts_the_rejections(tmp_path: Path) -> None:
    tx = can.Bus(interface="virtual", channel="plaus-1", ignore_config=True)
    rx = can.Bus(interface="virtual", channel="plaus-1", ignore_config=True)
    try:
        group = MotorGroup(rx, get_protocol("odrive"), [WheelConfig(n, max_speed=50.0) for n in (0, 1, 2)])
        for n in (0, 1, 2):
            tx.send(_encoder(n, 0.0, 3.4e38))  # 2.1e39 rad/s, as in the issue
        tx.send(_encoder(0, 0.25, 1.0))
        group.collect(deadline=group._clock() + 0.2)
        assert group.rejected == 3 and group.reject_counts[-REJECT_VALUE] == 3
        assert group.feedback.speed.tolist() == [2 * math.pi, 0.0, 0.0]  # the plausible frame only
    finally:
        tx.shutdown()
        rx.shutdown()


def test_hil_metrics_count_rejected_values_by_reason(tmp_path: Path, capsys) -> None:
    # the malformed-frames scenario inserts NaN/±Inf floats among others: the same REJECT_VALUE path
    out = tmp_path / "o"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("sim:\n  horizon: 1.0\n")
    rc = main(["hil", "--config", str(cfg), "--faults", str(ROOT / "config/faults/malformed-frames.yaml"),
               "--out", str(out), "--no-figures"])
    capsys.readouterr()
    assert rc == 0
    m = json.loads((out / "blf-dsc" / "metrics.json").read_text())
    by_reason = m["can"]["rejected_by_reason"]
    assert by_reason.get(REJECT_REASONS[-REJECT_VALUE], 0) > 0
    assert sum(by_reason.values()) == m["can"]["rejected"]
