"""``omr probe``: listen to a bus and list the motor drives on it (nothing is sent).

Every frame is offered to the protocol's :meth:`~drivers.protocol.MotorProtocol.probe_frame`; the frames it
recognises are counted per node id and kind (ODrive heartbeats with axis state and error, encoder
estimates; DJI feedback ids), the others per arbitration id. :func:`compare` sets that against the nodes a
config expects.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from drivers.protocol import MotorProtocol


@dataclass
class NodeSeen:
    """One node id heard on the bus."""

    node_id: int
    #: frames per kind ("heartbeat": 10, "encoder": 1000)
    frames: dict[str, int] = field(default_factory=dict)
    #: the last summary per kind
    last: dict[str, str] = field(default_factory=dict)
    #: the last error word reported (None: its frames carry none)
    error: int | None = None

    def describe(self, seconds: float) -> str:
        kinds = ", ".join(f"{k} {n / seconds:.0f}/s" for k, n in sorted(self.frames.items()))
        last = "; ".join(f"{k}: {v}" for k, v in sorted(self.last.items()))
        return f"{kinds} — {last}"


@dataclass
class ProbeResult:
    seconds: float
    nodes: dict[int, NodeSeen] = field(default_factory=dict)
    #: frames no drive of the protocol sends, per arbitration id
    other: dict[int, int] = field(default_factory=dict)
    total: int = 0


def probe(bus: can.BusABC, protocol: MotorProtocol, seconds: float = 1.0) -> ProbeResult:
    """Listen on ``bus`` for ``seconds`` and sort what is heard by node id (``protocol`` need not be configured)."""
    res = ProbeResult(seconds)
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0.0:
            break
        msg = bus.recv(min(left, 0.05))
        if msg is None or msg.is_error_frame:
            continue
        res.total += 1
        pf = protocol.probe_frame(msg)
        if pf is None:
            res.other[msg.arbitration_id] = res.other.get(msg.arbitration_id, 0) + 1
            continue
        node = res.nodes.setdefault(pf.node_id, NodeSeen(pf.node_id))
        node.frames[pf.kind] = node.frames.get(pf.kind, 0) + 1
        node.last[pf.kind] = pf.summary
        if pf.error is not None:
            node.error = pf.error
    return res


def compare(res: ProbeResult, node_ids: list[int]) -> tuple[list[int], list[int], list[int]]:
    """(found, missing, unexpected) node ids against the configured ``node_ids`` (wheel order)."""
    found = [n for n in node_ids if n in res.nodes]
    missing = [n for n in node_ids if n not in res.nodes]
    unexpected = sorted(n for n in res.nodes if n not in node_ids)
    return found, missing, unexpected
