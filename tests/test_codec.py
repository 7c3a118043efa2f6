"""The compiled motor-group cycle (drivers/_codec.c) against the Python one it stands in for, bit for bit.

Two motor groups with the same wheels, one running the Python cycle (``pure_python=True``: MotorGroup.handle /
collect / send_torques with the protocols' decode and torque_messages), one the compiled cycle, are fed the same
random frame sequences: valid feedback with wrapping angles and gaps (the DJI speed-aided unwrap), values out of
range, NaN and infinities, wrong DLCs, frame types, unconfigured node ids, foreign ids; ODrive heartbeats. After
every frame the return code, every feedback array (their bytes), the protocol's unwrapping state, the counters,
the reject counts and the ``on_reject`` calls are the same. The torque frames sent for random torques (NaN,
infinities, float32 and command-step boundaries, subnormals) are the same bytes and timestamps, a send failing
with CanError is counted as dropped by both, any other exception propagates from both.

Where the module was not built (no C compiler at install), these tests skip — unless OMR_REQUIRE_KERNELS=1
(``.ci/run`` sets it), where a missing build is a failure.
"""

from __future__ import annotations

import math
import os
import random
import struct
import subprocess
import sys
from collections import deque
from collections.abc import Callable
from typing import Any

import can
import numpy as np
import pytest

from drivers import compiled, dji
from drivers import odrive as od
from drivers.motor_group import MotorGroup
from drivers.protocol import MotorProtocol, get_protocol
from drivers.wheel import WheelConfig

needs_codec = pytest.mark.skipif(
    compiled.c is None and os.environ.get("OMR_REQUIRE_KERNELS", "") in ("", "0"),
    reason="drivers._codec was not built (no C compiler at install?), or OMR_PURE_PYTHON is set",
)

FB_FIELDS = ("motor_pos", "motor_vel", "motor_torque", "temperature", "angle", "speed", "torque", "stamp",
             "rx_time", "fresh", "motion_count", "axis_state", "axis_error", "status_stamp", "status_count")
#: gear 19.2 (M3508), a reversed wheel, a direct drive; max_speed 40 rad/s at the wheel ≈ 7334 rpm at an M3508 rotor
WHEEL_ARGS = ((19.2, 1), (19.2, -1), (1.0, 1))


class FakeBus:
    """recv from a queue (its timeouts recorded), send recorded as (id, bytes, timestamp); chosen sends fail."""

    def __init__(self) -> None:
        self.queue: deque[can.Message] = deque()
        self.timeouts: list[float] = []
        self.sent: list[tuple[int, bytes, float]] = []
        self.fail: Callable[[int], BaseException | None] = lambda k: None
        self.sends = 0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.timeouts.append(timeout)  # type: ignore[arg-type]
        return self.queue.popleft() if self.queue else None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        k = self.sends
        self.sends += 1
        exc = self.fail(k)
        if exc is not None:
            raise exc
        self.sent.append((msg.arbitration_id, bytes(msg.data), msg.timestamp))


def _clock() -> Callable[[], float]:
    state = [0.0]

    def clock() -> float:
        state[0] += 1e-4
        return state[0]

    return clock


def _wheels(protocol: str) -> list[WheelConfig]:
    ids = (1, 2, 3) if protocol == "dji" else (0, 1, 2)
    kt = 0.3 / dji.M3508_GEAR_RATIO if protocol == "dji" else None
    return [WheelConfig(n, g, d, kt, max_speed=40.0) for n, (g, d) in zip(ids, WHEEL_ARGS, strict=True)]


def _pair(protocol: str, **popts: Any) -> tuple[MotorGroup, MotorGroup]:
    groups = []
    for pure in (True, False):
        p = get_protocol(protocol, **popts)
        g = MotorGroup(FakeBus(), p, _wheels(protocol), clock=_clock(), kernel_filters=False,  # type: ignore[arg-type]
                       max_drain=3, pure_python=pure)
        g.rejects = []  # type: ignore[attr-defined]
        g.on_reject = lambda msg, code, g=g: g.rejects.append((msg.arbitration_id, code))  # type: ignore[attr-defined]
        groups.append(g)
    py, cc = groups
    assert not py.compiled and cc.compiled
    return py, cc


def _bits(xs: list[float]) -> bytes:
    return struct.pack(f"{len(xs)}d", *xs)


def _state(g: MotorGroup) -> dict[str, Any]:
    fb = g.feedback
    s: dict[str, Any] = {f: getattr(fb, f).tobytes() for f in FB_FIELDS}
    s.update(rx=g.rx, tx=g.tx, rejected=g.rejected, dropped=g.dropped, reasons=g.reject_counts,
             rejects=list(g.rejects), seen=_bits(g._seen_count))  # type: ignore[attr-defined]
    p = g.protocol
    for name in ("_count", "_prev_raw", "_prev_rpm", "_prev_t"):
        if hasattr(p, name):
            s[name] = _bits(getattr(p, name))
    bus = g.bus
    s["sent"] = list(bus.sent)  # type: ignore[attr-defined]
    s["timeouts"] = _bits(bus.timeouts)  # type: ignore[attr-defined]
    return s


def _assert_same(py: MotorGroup, cc: MotorGroup, where: str) -> None:
    a, b = _state(py), _state(cc)
    diff = [k for k in a if a[k] != b[k]]
    assert not diff, f"{where}: {diff} differ: python {[a[k] for k in diff]} compiled {[b[k] for k in diff]}"


def _msg(arb: int, data: bytes, t: float, **kw: Any) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=kw.pop("is_extended_id", False), data=data, timestamp=t,
                       check=False, **kw)


def _dji_frames(rng: random.Random, n: int) -> list[can.Message]:
    raw = [rng.randrange(8192) for _ in range(3)]
    t = 100.0
    out = []
    for _ in range(n):
        t += rng.choice((0.001, 0.001, 0.001, 0.002, 0.05, 0.3, 0.45, 0.6, 0.0, -0.001))
        i = rng.randrange(3)
        raw[i] = (raw[i] + rng.choice((1, -1)) * rng.choice((0, 3, 40, 900, 4095, 4096, 4097, 7000))) % 8192
        rpm = rng.choice((rng.randint(-7000, 7000), rng.randint(-9000, 9000), 0, 32767, -32768))
        cur = rng.choice((rng.randint(-16384, 16384), 16384, -16384, 16385, -32768))
        a = raw[i] if rng.random() > 0.03 else rng.choice((8192, 65535))
        data = struct.pack(">HhhBx", a, rpm, cur, rng.randrange(256))
        arb = dji.feedback_id(i + 1)
        r = rng.random()
        kw: dict[str, Any] = {}
        if r < 0.04:
            arb = dji.feedback_id(rng.choice((4, 5, 8)))  # an ESC id not configured
        elif r < 0.07:
            arb = rng.choice((0x200, 0x1FF, 0x100, 0x7FF, 0x209))
        elif r < 0.09:
            data = data[: rng.choice((0, 6, 7))]
        elif r < 0.10:
            kw = {"dlc": 7}
        elif r < 0.11:
            kw = {rng.choice(("is_remote_frame", "is_error_frame", "is_fd", "is_extended_id")): True}
        out.append(_msg(arb, data, t, **kw))
    return out


def _f32(rng: random.Random) -> float:
    return rng.choice((rng.uniform(-5.0, 5.0), rng.uniform(-1e7, 1e7), math.nan, math.inf, -math.inf, 3e38,
                       float(2**24), -float(2**24) + 1.0, 0.0, -0.0, 1e-40))


def _odrive_frames(rng: random.Random, n: int) -> list[can.Message]:
    t = 50.0
    out = []
    for _ in range(n):
        t += rng.choice((0.001, 0.002, 0.1))
        node = rng.choice((0, 1, 2, 0, 1, 2, 5, 63))
        r = rng.random()
        kw: dict[str, Any] = {}
        if r < 0.65:
            pos = rng.uniform(-100.0, 100.0) if rng.random() < 0.9 else _f32(rng)
            vel = rng.uniform(-6.0, 6.0) if rng.random() < 0.9 else _f32(rng)  # limit 40·1 / 2π ≈ 6.4 rev/s
            data = struct.pack("<ff", pos, vel)
            arb = od.arbitration_id(node, od.GET_ENCODER_ESTIMATES)
        elif r < 0.85:
            data = struct.pack("<IBBBB", rng.choice((0, 0, 1, 0x80000000, 0xFFFFFFFF)), rng.randrange(256), 0, 0, 0)
            arb = od.arbitration_id(node, od.HEARTBEAT)
        else:
            data = bytes(rng.randrange(256) for _ in range(8))
            arb = rng.randrange(0x800)
        if rng.random() < 0.05:
            data = data[:4]
        if rng.random() < 0.03:
            kw = {rng.choice(("is_remote_frame", "is_error_frame", "is_fd", "is_extended_id")): True}
        out.append(_msg(arb, data, t, **kw))
    return out


FRAMES = {"dji": _dji_frames, "odrive": _odrive_frames}
CASES = [("dji", {}), ("dji", {"speed_aided_unwrap": False}), ("dji", {"realtime_stamps": False}),
         ("odrive", {})]


@needs_codec
@pytest.mark.parametrize(("protocol", "popts"), CASES, ids=lambda c: str(c))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_handle_decodes_every_frame_as_the_python(protocol: str, popts: dict[str, Any], seed: int) -> None:
    rng = random.Random(seed)
    py, cc = _pair(protocol, **popts)
    frames = FRAMES[protocol](rng, 3000)
    codes = set()
    for k, msg in enumerate(frames):
        r = rng.random()
        if r < 0.01:  # the protocol forgets its unwrapping state: the compiled decode must see it (in place)
            py.protocol.reset()
            cc.protocol.reset()
        if r > 0.9:  # the protocol's own Python decode on the compiled group's state: the same state, shared
            a, b = py.protocol.decode(msg, py.feedback), cc.protocol.decode(msg, cc.feedback)
        else:
            a, b = py.handle(msg), cc.handle(msg)
        assert a == b, (k, msg, a, b)
        codes.add(a)
        _assert_same(py, cc, f"frame {k} {msg}")
    # the sequences reached every outcome: each wheel, and every reject reason
    assert {0, 1, 2, -1, -2, -3, -4, -5} <= codes, codes
    assert cc.rejected > 50 and cc.rx > 2000


@needs_codec
@pytest.mark.parametrize("protocol", ["dji", "odrive"])
def test_collect_reads_as_the_python(protocol: str) -> None:
    rng = random.Random(7)
    py, cc = _pair(protocol)
    frames = FRAMES[protocol](rng, 6000)
    k = 0
    results = []
    while k < len(frames):
        m = rng.choice((0, 1, 2, 3, 4, 6, 9))  # frames queued this cycle: none, some wheels, duplicates, a backlog
        for g in (py, cc):
            g.bus.queue.extend(frames[k : k + m])  # type: ignore[attr-defined]
        k += m
        wait = rng.choice((0.0, 0.0, 0.0005, 0.002))  # realtime (never wait) or lockstep (wait for the wheels)
        a = py.collect(py._clock() + wait)
        b = cc.collect(cc._clock() + wait)
        assert a == b, k
        results.append(a)
        _assert_same(py, cc, f"cycle ending at frame {k}")
        assert len(py.bus.queue) == len(cc.bus.queue)  # type: ignore[attr-defined]
    complete = sum(results)  # cycles in which every wheel got fresh feedback
    assert 0 < complete < len(results), (complete, len(results))  # the sequence reached both outcomes


def _torques(rng: random.Random, q: float) -> list[float]:
    def one() -> float:
        r = rng.random()
        if r < 0.5:
            return rng.uniform(-3.0, 3.0)
        if r < 0.6:  # on and next to a command step (DJI) or a float32 (ODrive)
            x = rng.randint(-20000, 20000) * q
            return rng.choice((x, math.nextafter(x, math.inf), math.nextafter(x, -math.inf)))
        if r < 0.7:
            x = float(np.float32(rng.uniform(-10.0, 10.0)))
            return rng.choice((x, math.nextafter(x, math.inf), math.nextafter(x, -math.inf)))
        return rng.choice((math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-310, -1e-310, 1e-45, 3.5e38, -1e300,
                           1e6, -1e6, 20.0, -20.0))

    return [one(), one(), one()]


@needs_codec
@pytest.mark.parametrize("protocol", ["dji", "odrive"])
def test_send_torques_sends_the_same_frames(protocol: str) -> None:
    rng = random.Random(11)
    py, cc = _pair(protocol)
    q = 20.0 / 16384 * 0.3 / dji.M3508_GEAR_RATIO * 19.2 if protocol == "dji" else 1e-3  # a wheel's command step
    fail_at = set(rng.sample(range(12000), 300))
    for g in (py, cc):
        g.bus.fail = lambda k: can.CanOperationError("tx queue full") if k in fail_at else None  # type: ignore
    for k in range(4000):
        tau = _torques(rng, q)
        ts = None if k % 3 else 1000.0 + k * 1e-3
        py.tx_timestamp = cc.tx_timestamp = ts
        a, b = py.send_torques(tau), cc.send_torques(tau)
        assert a == b, (k, tau)
        _assert_same(py, cc, f"torques {tau}")
    assert cc.dropped > 0 and cc.tx > 3000
    # a failure that is not a CanError is not swallowed, by either
    for g in (py, cc):
        g.bus.fail = lambda k: ValueError("not a CAN error")  # type: ignore[attr-defined]
        with pytest.raises(ValueError, match="not a CAN error"):
            g.send_torques([0.1, 0.2, 0.3])
        with pytest.raises(IndexError):  # fewer torques than wheels
            g.send_torques([0.1, 0.2])


@needs_codec
def test_reset_counters_and_the_counts_outside_the_cycle() -> None:
    py, cc = _pair("odrive")
    for g in (py, cc):
        g.handle(_msg(0x7FF, bytes(8), 0.0))  # rejected
        g.send_torques([0.0, 0.0, 0.0])
        g.send_reliably(can.Message(arbitration_id=0x10, is_extended_id=False, data=bytes(8)))  # counted by the group
    _assert_same(py, cc, "before reset")
    assert cc.tx == 4 and cc.rx == 1 and cc.rejected == 1 and cc.reject_counts[1] == 1
    for g in (py, cc):
        g.reset_counters()
    _assert_same(py, cc, "after reset")
    assert cc.tx == cc.rx == cc.rejected == cc.dropped == 0 and sum(cc.reject_counts) == 0


def test_a_protocol_without_compiled_tables_runs_in_python() -> None:
    class Plain(type(get_protocol("odrive"))):  # type: ignore[misc]
        def compiled_codec(self) -> None:
            return None

    g = MotorGroup(FakeBus(), Plain(), _wheels("odrive"), kernel_filters=False)  # type: ignore[arg-type]
    assert not g.compiled
    assert MotorProtocol.compiled_codec(get_protocol("dji")) is None  # the interface's default


def test_omr_pure_python_turns_the_codec_off() -> None:
    code = ("from drivers import compiled; from drivers.motor_group import MotorGroup; print(compiled.c is None)")
    env = {**os.environ, "OMR_PURE_PYTHON": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_the_codec_is_built_where_ci_requires_it() -> None:
    if os.environ.get("OMR_REQUIRE_KERNELS", "") in ("", "0"):
        pytest.skip("OMR_REQUIRE_KERNELS is not set (CI sets it)")
    assert compiled.c is not None, "drivers._codec is missing: `pip install -e .` did not compile it"
