"""Smoke tests of python-can's ``socketcan`` interface on a kernel ``vcan0``.

They check what only a real kernel provides and HIL relies on: frames between processes, kernel
receive filters, broadcast-manager (BCM) periodic transmission and error-frame reception. Marked
``vcan``: skipped where vcan0 is missing (see tests/conftest.py); CI runs them inside User-Mode Linux,
where system calls and process start are much slower, so every bound here is functional or loose.
"""

from __future__ import annotations

import contextlib
import os
import queue
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import canhelpers
import pytest
from can.interfaces.socketcan import CyclicSendTask

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 120.0  # upper bound of functional waits (process start under UML takes seconds)

# CAN_ERR_* classes of linux/can/error.h
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040


@contextlib.contextmanager
def vcan_bus(channel: str, **kwargs: object) -> Iterator[can.BusABC]:
    """A python-can socketcan bus on *channel*, shut down on exit."""
    bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True, **kwargs)
    try:
        yield bus
    finally:
        bus.shutdown()


def recv_n(bus: can.BusABC, n: int, timeout: float = TIMEOUT) -> list[can.Message]:
    """Receive up to *n* frames, giving up after *timeout* seconds in total."""
    return canhelpers.recv_n(bus, n, timeout)


def drain(bus: can.BusABC, quiet: float = 0.3, limit: int = 10_000) -> int:
    """Read until nothing arrives for *quiet* seconds (at most *limit* frames); return the count."""
    n = 0
    while n < limit and bus.recv(timeout=quiet) is not None:
        n += 1
    return n


def key(msg: can.Message) -> tuple[int, bool, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, bytes(msg.data))


ECHO_CHILD = """
import sys, can
channel = sys.argv[1]
with can.Bus(interface="socketcan", channel=channel, ignore_config=True) as bus:
    print("READY", flush=True)
    served = 0
    while True:
        msg = bus.recv(timeout=120)
        if msg is None:
            print("TIMEOUT", flush=True)
            sys.exit(3)
        if (msg.arbitration_id, msg.is_extended_id) == (0x7FF, False):
            break
        if msg.arbitration_id % 2 == 0:  # requests have even ids; answer with id + 1, data reversed
            bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, is_extended_id=msg.is_extended_id,
                                 data=bytes(reversed(msg.data))))
            served += 1
print(f"SERVED {served}", flush=True)
"""


def test_two_processes_exchange_frames(vcan_channel: str) -> None:
    requests = [
        can.Message(arbitration_id=can_id, is_extended_id=ext, data=bytes(range(1, n + 1)))
        for can_id, ext in [(0x120, False), (0x1ABCDE00, True), (0x000, False), (0x00000122, True)]
        for n in range(9)
    ]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(ECHO_CHILD), vcan_channel],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        assert child.stdout is not None
        for line in child.stdout:
            lines.put(line.strip())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert lines.get(timeout=TIMEOUT) == "READY"
        with vcan_bus(vcan_channel) as bus:
            for req in requests:
                bus.send(req)
                replies = recv_n(bus, 1)
                assert [key(m) for m in replies] == [
                    (req.arbitration_id + 1, req.is_extended_id, False, bytes(reversed(req.data)))
                ]
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        assert child.wait(timeout=TIMEOUT) == 0
        reader.join(TIMEOUT)
        assert lines.get(timeout=1) == f"SERVED {len(requests)}"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        reader.join(TIMEOUT)
        if child.stdout is not None:
            child.stdout.close()


def test_kernel_receive_filters(vcan_channel: str) -> None:
    filters = [
        {"can_id": 0x100, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x1ABCDE00, "can_mask": 0x1FFFFF00, "extended": True},
    ]
    blocked = [(0x200, False), (0x100, True), (0x101, False), (0x1ABCDF00, True), (0x0BCDE00, True)]
    passed = [(0x100, False), (0x1ABCDE42, True)]
    with vcan_bus(vcan_channel, can_filters=filters) as rx, vcan_bus(vcan_channel) as tx:
        # python-can applies filters in the kernel when it can and then skips its own software
        # filtering (_is_filtered); if it had fallen back to software, this test would prove nothing
        assert getattr(rx, "_is_filtered", None) is True
        for can_id, ext in blocked + passed:  # blocked first: a leak would be received first
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=ext, data=b"\x11"))
        got = recv_n(rx, len(passed))
        assert [(m.arbitration_id, m.is_extended_id) for m in got] == passed
        tx.send(can.Message(arbitration_id=0x300, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"end"))
        assert [key(m) for m in recv_n(rx, 1)] == [(0x100, False, False, b"end")]


def test_periodic_send_through_the_broadcast_manager(vcan_channel: str) -> None:
    period = 0.01
    window = 1.0
    msg = can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x01\x02")
    with vcan_bus(vcan_channel, can_filters=[{"can_id": 0x321, "can_mask": 0x7FF}]) as rx, vcan_bus(vcan_channel) as tx:
        task = tx.send_periodic(msg, period)
        try:
            assert isinstance(task, CyclicSendTask)  # the kernel BCM, not python-can's thread fallback
            assert len(recv_n(rx, 1)) == 1
            start = time.monotonic()
            count = 0
            while (remaining := start + window - time.monotonic()) > 0:
                if rx.recv(timeout=remaining) is not None:
                    count += 1
            expected = (time.monotonic() - start) / period
            assert 0.2 * expected <= count <= 5 * expected, (count, expected)

            task.modify_data(can.Message(arbitration_id=0x321, is_extended_id=False, data=b"\x03\x04\x05"))
            deadline = time.monotonic() + TIMEOUT
            while (m := rx.recv(timeout=TIMEOUT)) is not None and bytes(m.data) != b"\x03\x04\x05":
                assert time.monotonic() < deadline
            assert m is not None
        finally:
            task.stop()
        drained = drain(rx)  # in flight when the task stopped
        assert drained < 10_000  # else the quiet period never came: still sending
        assert rx.recv(timeout=0.5) is None

        # a task with a duration sends about duration / period frames, then stops by itself
        tx.send_periodic(msg, period, duration=0.2)
        sent = drain(rx, quiet=1.0)
        assert 1 <= sent <= 100, sent
        assert rx.recv(timeout=0.5) is None


def test_error_frames_are_received_without_crashing(vcan_channel: str) -> None:
    error = can.Message(
        arbitration_id=CAN_ERR_BUSOFF | CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False, data=bytes(8)
    )
    after = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"ok")
    with (
        vcan_bus(vcan_channel) as rx,
        vcan_bus(vcan_channel, ignore_rx_error_frames=True) as rx_no_errors,
        vcan_bus(vcan_channel) as tx,
    ):
        tx.send(error)
        tx.send(after)
        first, second = recv_n(rx, 2)
        assert first.is_error_frame
        assert first.arbitration_id & (CAN_ERR_BUSOFF | CAN_ERR_CRTL) == CAN_ERR_BUSOFF | CAN_ERR_CRTL
        assert key(second) == key(after)
        # the kernel's error filter (CAN_RAW_ERR_FILTER = 0) keeps error frames from this one
        assert [key(m) for m in recv_n(rx_no_errors, 1)] == [key(after)]
        # and the bus keeps working after an error frame
        tx.send(after)
        assert [key(m) for m in recv_n(rx, 1)] == [key(after)]
