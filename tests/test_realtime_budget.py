"""Issue 9: what a skipped period does, whose stall it is, and the pieces of the faster path held to the old ones.

* A skipped period is a longer step for every integrator of the controller: with ``dt = 2·Ts`` the adaptive
  laws (eq. 29) and the auxiliary system (eq. 23) move twice as far (explicit Euler), and the differentiator
  (eq. 19) lands exactly where two periods of Ts would have taken it with α held.
* The supervisor counts feedback age in the loop's own running time: a gap of the loop (a stall of the machine
  or of the process) is credited, a drive that stays silent while the loop runs still trips within the
  timeout, and a gap longer than ``safety.max_loop_gap_s`` is itself a safe stop (``loop_stall``).
* The realtime loop hands the controller the elapsed period (bounded) and the supervisor its gap: shown with a
  realtime loop whose in-process plant stalls the whole cycle once for 30 ms (> the 20 ms feedback timeout).
* The allocation-free codec paths (DJI fields read as floats, int16 written without int objects) give the
  same values as ``struct`` for every input; the in-process bus delivers what python-can's virtual bus does.
"""

from __future__ import annotations

import math
import struct
import time

import can
import numpy as np
import pytest

from drivers import dji
from firmware_py.config import load_config
from firmware_py.controllers import make_controller
from firmware_py.estimator import quantisation_sigma, realtime_angle_sigma
from firmware_py.model import RobotParams
from firmware_py.safety import SafetyConfig, SafetySupervisor
from hil.inproc_bus import FrameLog, InProcessBus

TS = 1e-3
PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.1, r=0.1, L=0.5, c=0.01, k=1.0)  # CONTROL.md §5


# --------------------------------------------------------------------------------------------------
# The controller: dt
# --------------------------------------------------------------------------------------------------


def _state(c) -> tuple[np.ndarray, float, list[float], list[float], list[float]]:
    return c.net.W.copy(), c.rho, list(c.aux.lam), list(c.diff.zeta1), list(c.diff.zeta2)


def test_skipped_period_is_a_longer_step_for_every_integrator() -> None:
    cfg = load_config()
    x1, x2 = [0.31, 0.44, -0.39], [0.16, 0.14, 0.11]  # near the paper's x(0): saturated, λ moving
    a, b = make_controller("blf-dsc", cfg), make_controller("blf-dsc", cfg)
    for c in (a, b):  # same history: 50 periods of Ts
        for k in range(50):
            c.step(k * TS, x1, x2, TS)
    W0, rho0, lam0, z10, z20 = _state(a)
    a.step(0.05, x1, x2, TS)
    b.step(0.05, x1, x2, 2 * TS)
    Wa, rhoa, lama, _, _ = _state(a)
    Wb, rhob, lamb, z1b, z2b = _state(b)
    # eq. 29 and eq. 23 are explicit Euler steps: the increment is proportional to dt
    np.testing.assert_allclose(Wb - W0, 2.0 * (Wa - W0), rtol=1e-9, atol=1e-15)
    assert rhob - rho0 == pytest.approx(2.0 * (rhoa - rho0), rel=1e-9)
    assert abs(lama[0] - lam0[0]) > 1e-6  # saturation acts here, so λ moves
    np.testing.assert_allclose(np.subtract(lamb, lam0), 2.0 * np.subtract(lama, lam0), rtol=1e-9)
    # eq. 19: 2·Ts integrated in 20 sub-steps of Ts/10 with this step's α held = two calls of Ts (10 each)
    c = make_controller("blf-dsc", cfg)
    for k in range(50):
        c.step(k * TS, x1, x2, TS)
    alpha = a.alpha.tolist()  # this step's α (the logged signal)
    c.diff.zeta1[:], c.diff.zeta2[:] = z10, z20
    c.diff.update(alpha, TS)
    c.diff.update(alpha, TS)
    assert c.diff.zeta1 == z1b and c.diff.zeta2 == z2b  # the same floating-point sequence
    # and dt = None is the old step exactly (lockstep results are unchanged)
    d, e = make_controller("blf-dsc", cfg), make_controller("blf-dsc", cfg)
    for k in range(30):
        assert d.step(k * TS, x1, x2).tolist() == e.step(k * TS, x1, x2, TS).tolist()
    assert d.rho == e.rho and np.array_equal(d.net.W, e.net.W)


# --------------------------------------------------------------------------------------------------
# The supervisor: whose stall is it
# --------------------------------------------------------------------------------------------------


def _sup(**kw) -> SafetySupervisor:
    s = SafetySupervisor(SafetyConfig(**kw), (1.5, 2.0, 1.0), (0.3, 0.25, 0.15), (1.0,) * 3, (1.0,) * 3,
                         node_ids=(0, 1, 2))
    assert s.startup_check([True] * 3, [True] * 3) == []
    return s


def _check(s: SafetySupervisor, t: float, ages: list[float], gap: float = 0.0) -> bool:
    return s.check(t, ages, [0, 0, 0], False, "", [0.0] * 3, [0.0] * 3, gap)


def test_loop_gap_is_credited_not_blamed_on_the_drives() -> None:
    # 20 ms timeout. Cycles at 1 kHz with fresh feedback, then the loop is away 30 ms (the machine stalled:
    # no frames either); the next cycle sees ages of 31 ms, of which 30 are the loop's own → keeps running,
    # and the drives then have a full timeout of the loop's running time to answer.
    s = _sup(feedback_timeout_s=0.02)
    t = 0.0
    for _ in range(10):
        assert _check(s, t, [0.0] * 3)
        t += TS
    last = t - TS
    t += 0.030  # 30 periods skipped
    assert _check(s, t, [t - last] * 3, gap=0.030), s.stop_detail
    for _ in range(18):  # 18 more cycles, no feedback: present age 1 + 18 = 19 ms < 20 ms
        t += TS
        assert _check(s, t, [t - last] * 3), s.stop_detail
    while _check(s, t + TS, [t + TS - last] * 3):
        t += TS
    t += TS
    # stopped once the age the drive answers for (age − 30 ms) exceeded 20 ms: at 20 or 21 ms (rounding)
    assert s.stop_reason == "stale_feedback"
    assert 0.020 < t - last - 0.030 < 0.0215, t - last
    assert "30.0 ms of it the loop's own gaps" in s.stop_detail, s.stop_detail
    # the event: when that age crossed the timeout (t − present + 20 ms)
    assert s.event_time_s == pytest.approx(t - (t - last - 0.030) + 0.020, abs=1e-9)


def test_silent_drive_while_the_loop_runs_trips_at_the_timeout() -> None:
    s = _sup(feedback_timeout_s=0.02)
    t, last = 0.0, 0.0
    for k in range(100):
        fresh = k < 40
        if fresh:
            last = t
        ok = _check(s, t, [0.0, 0.0, t - last])
        if not ok:
            break
        t += TS
    # wheel 2's last feedback at 39 ms: stale once its age exceeds 20 ms, at 59 ms (20 ms + rounding) or 60 ms,
    # as without the credit rule (within timeout + 2 periods, tests/test_safety.py)
    assert s.stop_reason == "stale_feedback" and 0.059 - 1e-9 <= s.stop_time_s <= 0.060 + 1e-9
    assert "wheel 2 (node 2)" in s.stop_detail and "loop's own" not in s.stop_detail


def test_fresh_feedback_resets_the_credit() -> None:
    # a gap while feedback keeps coming is not carried over to a later silence
    s = _sup(feedback_timeout_s=0.02)
    assert _check(s, 0.0, [0.0] * 3)
    assert _check(s, 0.031, [0.0] * 3, gap=0.030)  # away 30 ms, but frames came (a loop-only stall)
    t, last = 0.031, 0.031
    for _ in range(19):
        t += TS
        assert _check(s, t, [t - last] * 3)
    while _check(s, t + TS, [t + TS - last] * 3):
        t += TS
    t += TS
    # the 30 ms gap was not kept as credit: stale at 20–21 ms after the last frame, not 50
    assert s.stop_reason == "stale_feedback" and 0.020 < t - last < 0.0215


def test_gap_longer_than_max_loop_gap_is_a_safe_stop() -> None:
    s = _sup(max_loop_gap_s=0.1)
    assert _check(s, 0.0, [0.0] * 3)
    assert _check(s, 0.0995, [0.0] * 3, gap=0.0985)
    assert s.max_loop_gap_s == pytest.approx(0.0985)
    assert not _check(s, 0.2015, [0.0] * 3, gap=0.101)
    assert s.stop_reason == "loop_stall" and "101.0 ms" in s.stop_detail
    assert s.summary()["max_loop_gap_ms"] == pytest.approx(101.0)


# --------------------------------------------------------------------------------------------------
# The realtime loop: the elapsed period to the controller, the gap to the supervisor
# --------------------------------------------------------------------------------------------------


def test_realtime_loop_after_a_30ms_stall_of_the_whole_cycle() -> None:
    # A realtime loop on the in-process bus with the plant run inline after each send (no thread): one cycle
    # sleeps 30 ms inside the plant's turn — the whole process stalls, frames included. The 20 ms feedback
    # timeout would have stopped the run; the loop's own gap is credited, the controller is given the period
    # that passed, and the run completes.
    from tests.test_alloc import build_loop

    loop, probe, closers = build_loop("odrive", "blf-dsc", with_log=False)
    loop.clock_mode = "realtime"
    dts: list[float] = []
    step = loop.ctrl.step

    def recording_step(t, x1, x2, dt=None):  # type: ignore[no-untyped-def]
        dts.append(dt)
        return step(t, x1, x2, dt)

    loop.ctrl.step = recording_step  # type: ignore[method-assign]
    calls = [0]

    def plant_with_a_stall() -> None:
        calls[0] += 1
        if calls[0] == 300:
            time.sleep(0.030)
        probe.plant_cycle()

    loop.after_send = plant_with_a_stall
    try:
        res = loop.run(0.6)
    finally:
        for c in closers:
            if c is not None:
                c.shutdown()
    assert loop.safety.stop_reason == "completed", loop.safety.stop_detail
    assert loop.safety.max_loop_gap_s >= 0.029
    assert res.timing["skipped_periods"] >= 29 and res.timing["max_gap_ms"] >= 29.0
    # the step after the stall stood for the ≥ 30 ms that passed (bounded by max_loop_gap_s + Ts = 101 ms)
    assert max(dts) >= 0.030 and max(dts) <= 0.101
    assert sorted(dts)[len(dts) // 2] == pytest.approx(TS)  # on time: Ts


# --------------------------------------------------------------------------------------------------
# The estimator's realtime angle σ
# --------------------------------------------------------------------------------------------------


def test_realtime_angle_sigma_hand_numbers() -> None:
    # paper bounds kc2 = [0.3, 0.25, 0.15]: ω_max = (√(0.3² + 0.25²) + 0.5 · 0.15) / 0.1 = 4.655 rad/s;
    # with 0.5 ms: 2.33e-3 rad; the M3508's quantisation (2π / (8192 · 19.2)) / √12 = 1.15e-5 rad adds nothing
    q = quantisation_sigma(8192, 3591.0 / 187.0)
    assert q == pytest.approx(1.153e-5, rel=1e-3)
    s = realtime_angle_sigma(PAPER, (0.3, 0.25, 0.15), q, 0.0005)
    assert s == pytest.approx(math.hypot(q, 4.65512 * 0.0005), rel=1e-5)
    assert realtime_angle_sigma(PAPER, (0.3, 0.25, 0.15), q, 0.0) == q


# --------------------------------------------------------------------------------------------------
# Codec: the allocation-free paths against struct
# --------------------------------------------------------------------------------------------------


def test_dji_feedback_fields_equal_struct_for_every_value() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5000):
        data = bytes(rng.integers(0, 256, 8, dtype=np.uint8))
        assert dji._feedback_fields(data) == tuple(float(v) for v in struct.unpack(">HhhBx", data))
    for v in (0, 1, 255, 256, 32767, 32768, 65535):  # the edges of both halves
        data = struct.pack(">HHHBx", v, v, v, v & 0xFF)
        assert dji._feedback_fields(data) == tuple(float(v) for v in struct.unpack(">HhhBx", data))


def test_dji_int16_write_equals_struct_for_every_value_and_rounds_like_round() -> None:
    buf = bytearray(8)
    for v in range(-32768, 32768):
        dji._put_i16_be(buf, 2, float(v))
        assert bytes(buf[2:4]) == struct.pack(">h", v)
    for x in (-2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 16383.5, -16383.5, 0.49999999999999994, 7.3, -7.7):
        assert dji._round(x) == round(x)


# --------------------------------------------------------------------------------------------------
# The in-process bus
# --------------------------------------------------------------------------------------------------


def test_inproc_bus_delivers_like_python_cans_virtual_bus() -> None:
    frames = [can.Message(arbitration_id=0x200 + i, is_extended_id=False, data=bytes([i] * 8), timestamp=i * 0.5)
              for i in range(5)] + [can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"")]
    got = {}
    for name, make in (("virtual", lambda ch: can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)),
                       ("inproc", lambda ch: InProcessBus(ch, preserve_timestamps=True))):
        a, b = make(f"t-{name}-x"), make(f"t-{name}-x")
        try:
            for m in frames:
                a.send(m)
            out = []
            while (m := b.recv(0.0)) is not None:
                out.append((m.arbitration_id, m.is_extended_id, bytes(m.data), m.dlc, m.timestamp, m.is_rx))
            assert a.recv(0.0) is None  # no own frames
            got[name] = out
        finally:
            a.shutdown()
            b.shutdown()
    assert got["inproc"] == got["virtual"] and len(got["inproc"]) == len(frames)


def test_inproc_bus_overrun_is_counted_and_the_sender_never_blocks() -> None:
    a, b = InProcessBus("t-overrun-x"), InProcessBus("t-overrun-x", pool_size=4)
    try:
        for i in range(10):
            a.send(can.Message(arbitration_id=i, is_extended_id=False, data=bytes(8)))  # b does not read
        assert b.overruns == 6 and b.pending == 4
        assert [b.recv(0.0).arbitration_id for _ in range(4)] == [0, 1, 2, 3]  # the oldest kept, in order
        assert b.recv(0.0) is None
        t0 = time.perf_counter()
        assert b.recv(0.02) is None and time.perf_counter() - t0 >= 0.019  # a timeout waits
    finally:
        a.shutdown()
        b.shutdown()


def test_frame_log_has_every_frame_in_send_order() -> None:
    class Keep(can.Listener):
        def __init__(self) -> None:
            self.msgs: list[can.Message] = []

        def on_message_received(self, msg: can.Message) -> None:
            self.msgs.append(msg)

    keep = Keep()
    a, b = InProcessBus("t-log-x", preserve_timestamps=True), InProcessBus("t-log-x", preserve_timestamps=True)
    log = FrameLog("t-log-x", keep, capacity=512)
    try:
        sent = []
        for k in range(300):  # both sides, timestamps not monotone (the log keeps send order)
            bus, ts = (a, 1.0 - k * 1e-3) if k % 2 else (b, k * 1e-3)
            m = can.Message(arbitration_id=k, is_extended_id=False, data=bytes([k % 256] * (k % 9)), timestamp=ts)
            bus.send(m)
            sent.append((k, ts, bytes(m.data)))
            b.recv(0.0), a.recv(0.0)
    finally:
        log.close()
        a.shutdown()
        b.shutdown()
    assert [(m.arbitration_id, m.timestamp, bytes(m.data)) for m in keep.msgs] == sent
    assert log.dropped == 0 and log.written == 300


@pytest.mark.slow
def test_whole_process_stalls_are_ridden_out(tmp_path) -> None:
    # `omr hil --config config/paper.yaml --clock realtime` (1 kHz, 20 ms feedback timeout, the plant a thread
    # of the same process) frozen twice for 60 ms with SIGSTOP/SIGCONT — the loop and the emulated drives
    # together, as when this VM stalls. Expected: the run completes (each stall is the loop's own gap, credited;
    # 60 ms < safety.max_loop_gap_s = 100 ms and < the emulated ODrive's 100 ms watchdog), every bound held,
    # and the estimate is right again after each stall (the plant applies the commands that came during a stall
    # from its end on, the loop fuses no reading older than 5 periods): velocity error below 20 mm/s.
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "run"
    err = tmp_path / "stderr.txt"
    with err.open("wb") as se:
        proc = subprocess.Popen([sys.executable, "-m", "firmware_py", "hil", "--config", "config/paper.yaml",
                                 "--clock", "realtime", "--duration", "6", "--no-figures", "--out", str(out)],
                                cwd=root, stdout=subprocess.DEVNULL, stderr=se)
    try:
        t_end = time.monotonic() + 60.0
        while b"loop starting" not in err.read_bytes():
            assert proc.poll() is None and time.monotonic() < t_end, err.read_text()
            time.sleep(0.05)
        for delay in (2.0, 1.5):
            time.sleep(delay)
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(0.060)
            os.kill(proc.pid, signal.SIGCONT)
        rc = proc.wait(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    m = json.loads((out / "blf-dsc" / "metrics.json").read_text())
    assert rc == 0 and m["safety"]["stop_reason"] == "completed", (m["safety"]["stop_detail"],
                                                                    m["loop"]["gaps_over_ms"])
    assert m["loop"]["max_gap_ms"] >= 55.0 and m["safety"]["max_loop_gap_ms"] >= 55.0  # the stalls happened
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["estimator"]["velocity_max_error"]) < 0.020, m["estimator"]


def test_frame_log_writer_thread_runs_at_normal_priority() -> None:
    # A ring three quarters full (a run longer than it was sized for) starts the log's writer thread from the
    # sending thread; a sender under SCHED_FIFO (the loop, the emulated drives) must not pass its priority on:
    # a writer at real-time priority took the CPU from the drives for a whole flush (seen: 20 ms of silence).
    import os
    import threading

    policy: dict[str, int] = {}

    def sender() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except PermissionError:
            policy["skip"] = 1
            return
        a, b = InProcessBus("t-prio-x", preserve_timestamps=True), InProcessBus("t-prio-x", pool_size=8)
        class Null(can.Listener):
            def on_message_received(self, msg: can.Message) -> None:
                pass

        log = FrameLog("t-prio-x", Null(), capacity=4096)
        try:
            m = can.Message(arbitration_id=1, is_extended_id=False, data=bytes(8))
            for _ in range(3100):  # past 3/4 of 4096
                a.send(m)
            assert log._thread is not None
            time.sleep(0.1)  # the writer sets its own policy as it starts
            policy["writer"] = os.sched_getscheduler(log._thread.native_id)
            policy["sender"] = os.sched_getscheduler(0)
        finally:
            log.close()
            a.shutdown()
            b.shutdown()

    th = threading.Thread(target=sender)
    th.start()
    th.join(10.0)
    if policy.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here")
    assert policy["sender"] == os.SCHED_FIFO and policy["writer"] == os.SCHED_OTHER, policy
