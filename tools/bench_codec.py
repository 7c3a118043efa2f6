"""Benchmark: the motor group's cycle compiled (drivers/_codec.c) against its Python, back to back.

Not a test: prints per-call times measured in this one run (the best of five batches) and their ratios, for each
protocol: ``handle`` (decode one feedback frame and convert it to the wheel side), ``collect`` (three frames
queued on an in-process bus, read and decoded) and ``send_torques`` (three torques encoded and sent on the
in-process bus). Usage: ``python tools/bench_codec.py [--calls N]``.
"""

from __future__ import annotations

import argparse
import time
import uuid
from collections.abc import Callable

import can

from drivers import compiled, dji
from drivers import odrive as od
from drivers.motor_group import MotorGroup
from drivers.protocol import get_protocol
from drivers.wheel import WheelConfig
from hil.inproc_bus import InProcessBus


def per_call_us(fn: Callable[[], object], calls: int) -> float:
    """Best of five batches of ``calls`` calls [µs per call]."""
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls * 1e6)
    return best


def frames(protocol: str) -> list[can.Message]:
    if protocol == "dji":
        return [can.Message(arbitration_id=dji.feedback_id(i + 1), is_extended_id=False,
                            data=dji.encode_feedback(1000 + i, 100, 50, 30)) for i in range(3)]
    return [can.Message(arbitration_id=od.arbitration_id(i, od.GET_ENCODER_ESTIMATES), is_extended_id=False,
                        data=od.encode_encoder_estimates(0.1 * i, 1.0)) for i in range(3)]


def wheels(protocol: str) -> list[WheelConfig]:
    if protocol == "dji":
        return [WheelConfig(n, dji.M3508_GEAR_RATIO, 1, 0.3 / dji.M3508_GEAR_RATIO) for n in (1, 2, 3)]
    return [WheelConfig(n, 1.0, 1) for n in (0, 1, 2)]


def measure(protocol: str, pure: bool, calls: int) -> dict[str, float]:
    ch = f"bench-codec-{uuid.uuid4().hex}"
    bus, drives = InProcessBus(channel=ch), InProcessBus(channel=ch)
    try:
        g = MotorGroup(bus, get_protocol(protocol), wheels(protocol), kernel_filters=False, pure_python=pure)
        fb = frames(protocol)
        tau = [0.1, 0.2, -0.3]

        def send3() -> None:
            for m in fb:
                drives.send(m)

        def collect() -> None:
            send3()
            g.collect(time.monotonic())

        def send() -> None:
            g.send_torques(tau)
            while drives.recv(0.0) is not None:
                pass

        def drain() -> None:
            while drives.recv(0.0) is not None:
                pass

        def send3_read() -> None:
            send3()
            while bus.recv(0.0) is not None:
                pass

        return {"handle": per_call_us(lambda: g.handle(fb[0]), calls),
                "collect": per_call_us(collect, calls) - per_call_us(send3_read, calls),
                "send_torques": per_call_us(send, calls) - per_call_us(drain, calls)}
    finally:
        bus.shutdown()
        drives.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    a = ap.parse_args()
    if compiled.c is None:
        print("drivers._codec is not built (or OMR_PURE_PYTHON is set): nothing to compare")
        return
    print(f"{'protocol':8} {'call':13} {'python µs':>10} {'compiled µs':>12} {'ratio':>6}")
    for protocol in ("dji", "odrive"):
        py, cc = measure(protocol, True, a.calls), measure(protocol, False, a.calls)
        for k in py:
            print(f"{protocol:8} {k:13} {py[k]:10.2f} {cc[k]:12.2f} {py[k] / max(cc[k], 1e-3):5.1f}×")
    print("collect: three queued frames read and decoded (the queueing itself subtracted); send_torques: three "
          "torques encoded and sent (the drives' draining subtracted)")


if __name__ == "__main__":
    main()
