"""Small helpers shared by the CAN-level tests (imported as ``canhelpers``: tests/ is on sys.path)."""

from __future__ import annotations

import time

import can


def recv_n(bus: can.BusABC, n: int, timeout: float) -> list[can.Message]:
    """Receive up to *n* frames, giving up after *timeout* seconds in total."""
    deadline = time.monotonic() + timeout
    out: list[can.Message] = []
    while len(out) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        msg = bus.recv(timeout=remaining)
        if msg is not None:
            out.append(msg)
    return out
