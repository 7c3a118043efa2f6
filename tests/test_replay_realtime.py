"""``omr replay`` of a realtime log applies the loop's own fusion rule (firmware_py/fusion.py).

The loop carries each fresh angle forward by its own age and fuses no reading older than five periods
(:func:`firmware_py.fusion.max_reading_age`); the replay calls the same function on the log's timestamps. Shown
three ways: the rule's boundaries, a replay of a realtime HIL log against the loop's own estimates (trace.csv),
and a log with one reading made stale (older than five periods, younger than the replay's former 50 ms
rule): the replay must treat it as the loop would — not fused, as if it had not arrived.
"""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
import pytest

from drivers import odrive as od
from drivers.canlog import read_can_log
from firmware_py.config import load_config
from firmware_py.fusion import carry_forward, max_reading_age
from hil.runner import HILOptions, run_hil
from tools.figures import read_table
from tools.replay import COLUMNS, replay_frames

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "hil-odrive-500hz.yaml"  # realtime, Ts = 2 ms: five periods = 10 ms
EST = ("est_x", "est_y", "est_theta", "est_vx", "est_vy", "est_omega")
COL = {c: j for j, c in enumerate(COLUMNS)}


def test_the_rule_fuses_readings_younger_than_five_periods() -> None:
    Ts = 0.002
    assert max_reading_age(Ts) == pytest.approx(0.010) and max_reading_age(1e-4) == 0.005  # at least 5 ms
    angle, speed = np.array([1.0, 2.0, 3.0]), np.array([2.0, -1.0, 0.5])
    t_now = 100.0
    stamp = np.array([t_now - 0.001, t_now - 0.0100001, t_now + 0.001])  # 1 ms old, just over 10 ms, in the future
    fresh = np.array([True, True, True])
    a_now, s_now, fuse = [0.0] * 3, [0.0] * 3, [False] * 3
    carry_forward(angle, speed, stamp, fresh, t_now, max_reading_age(Ts), a_now, s_now, fuse)
    assert a_now[0] == pytest.approx(1.0 + 2.0 * 0.001)  # carried forward by its age
    assert a_now[1:] == [2.0, 3.0] and s_now == [2.0, -1.0, 0.5]  # too old, or a clock step: as read
    assert [bool(f) for f in fuse] == [True, False, False]
    carry_forward(angle, speed, stamp, np.array([False, True, True]), t_now, 0.010, a_now, s_now, fuse)
    assert not fuse[0]  # not fresh: never fused


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    cfg = load_config(CONFIG)
    results = []
    for attempt in range(3):  # a stall of this shared VM may stop a realtime run (supervisor): one more try
        out = tmp_path_factory.mktemp(f"replay-rt{attempt}")
        m, rc = run_hil(cfg, HILOptions(protocol="odrive", bus="virtual", clock="realtime", duration=1.5, out=out,
                                        figures=False, log_format="blf"))
        results.append(m["safety"])
        if rc == 0:
            break
    assert rc == 0, results
    run = out / "blf-dsc"
    return cfg, list(read_can_log(run / "can.blf")), read_table(run / "trace.csv")


def _cycles_of_trace(table: np.ndarray, tr: dict) -> np.ndarray:
    """The replay row of each trace row, by the torques commanded (float32 in the log, 9 digits in the trace):
    the cycles matched one for one, whatever the clocks of the two did."""
    taus_t = np.stack([tr["tau1"], tr["tau2"], tr["tau3"]], axis=1)
    out = np.full(len(taus_t), -1)
    for k, tau in enumerate(taus_t):
        d = np.abs(table[:, 7:10] - tau).max(axis=1)
        j = int(d.argmin())
        out[k] = j if d[j] < 1e-6 else -1
    return out


def test_replay_of_a_realtime_log_gives_the_loops_estimates(realtime_run) -> None:
    cfg, frames, tr = realtime_run
    table = replay_frames(cfg, frames, "rt").table
    idx = _cycles_of_trace(table, tr)
    assert (idx >= 0).mean() > 0.95, idx  # the loop's cycles are the replay's
    sel = (idx >= 0) & (tr["t"] > 0.1)  # after the filters' start-up transient
    err = {c: float(np.abs(table[idx[sel], COL[c]] - tr[c][sel]).max()) for c in EST}
    # measured (loaded 2-core VM): 0.12 mm, 0.08 mrad; 0.59 mm/s, 0.39 mrad/s — the replay estimates at the
    # command frame's stamp, the loop at its clock read just before (tens of µs apart, more when the loop is
    # preempted in between: the bounds leave 10-15x for that). A wrong wheel/time mapping or protocol decoding
    # gives errors of the size of the state (0.1-0.6); the rule itself is pinned by the two other tests
    assert max(err["est_x"], err["est_y"], err["est_theta"]) < 2e-3, err
    assert max(err["est_vx"], err["est_vy"], err["est_omega"]) < 1e-2, err


def _stale_copy(frames: list[can.Message], k: int, age: float) -> list[can.Message]:
    out = list(frames)
    m = frames[k]
    out[k] = can.Message(timestamp=m.timestamp - age, arbitration_id=m.arbitration_id, data=bytes(m.data),
                         is_extended_id=m.is_extended_id, is_rx=m.is_rx)
    return out


def test_a_reading_older_than_five_periods_is_not_fused(realtime_run) -> None:
    cfg, frames, _ = realtime_run
    # wheel 0's encoder estimates (node 0, Get_Encoder_Estimates) in the middle of the run
    enc = [k for k, m in enumerate(frames) if m.arbitration_id == (0 << 5 | od.GET_ENCODER_ESTIMATES)]
    k = enc[len(enc) // 2]
    base = replay_frames(cfg, frames, "rt").table
    dropped = replay_frames(cfg, frames[:k] + frames[k + 1 :], "rt").table
    # 25 ms old: over five periods (10 ms), under the replay's former 50 ms: the loop would not fuse it
    stale = replay_frames(cfg, _stale_copy(frames, k, 0.025), "rt").table
    assert len(base) == len(dropped) == len(stale)
    e = [COL[c] for c in EST]
    assert np.array_equal(stale[:, e], dropped[:, e])  # not fused: as if it had not come
    assert not np.array_equal(base[:, e], dropped[:, e])  # (the reading matters when it is fused)
    # 5 ms old (under five periods): fused, carried forward by its age — close to the frame on time
    young = replay_frames(cfg, _stale_copy(frames, k, 0.005), "rt").table
    assert not np.array_equal(young[:, e], dropped[:, e])
