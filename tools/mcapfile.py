"""``--mcap``: a run's telemetry and its CAN frames in one MCAP file (Foxglove, PlotJuggler open it).

Written after the run from what the run wrote (trace rows and the CAN log), never from the loop. Topics, JSON
messages with a JSON Schema each (the encoding Foxglove and PlotJuggler decode without plug-ins):

* ``/can`` — every frame of the CAN log: ``id``, ``extended``, ``dlc``, ``data`` (byte list), ``rx``; its log
  time is the frame's own timestamp;
* a table topic (``/omr/trace`` for ``omr hil``, ``/omr/replay`` for ``omr replay``) — one message per row, one
  numeric field per column (``t``, ``x``, ``est_vx``, ``tau1``, …); its log time is the log's time of the loop's
  first cycle (found by decoding the log as ``omr replay`` does) plus ``t``, so rows and frames line up.

Times are nanoseconds: a lockstep run's log carries simulated time from 0, a realtime one wall-clock time.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import can
import numpy as np

MCAP_MISSING = "--mcap needs the mcap package: pip install 'omni-dsc[mcap]'"
PROFILE = ""  # no ROS profile: plain JSON channels

_FRAME_SCHEMA = {
    "title": "omni_dsc.CanFrame",
    "type": "object",
    "properties": {
        "id": {"type": "integer", "description": "arbitration id"},
        "extended": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
        "rx": {"type": "boolean", "description": "received (true) or sent by the logging host"},
    },
}


class McapMissingError(RuntimeError):
    """The mcap package is not installed (``pip install 'omni-dsc[mcap]'``)."""


def check_available() -> None:
    """Raise McapMissingError unless the mcap package can be imported."""
    import importlib.util

    if importlib.util.find_spec("mcap") is None:
        raise McapMissingError(MCAP_MISSING)


def _ns(t: float) -> int:
    return max(0, round(t * 1e9))


def write_mcap(path: Path, frames: Sequence[can.Message], topic: str, columns: Sequence[str], rows: np.ndarray,
               t0: float, name: str = "omni_dsc.Trace") -> dict[str, int]:
    """Write ``frames`` on ``/can`` and ``rows`` (one per message, time column ``t``) on ``topic``.

    Returns the number of messages per topic.
    """
    check_available()
    from mcap.writer import Writer

    from tools.cli import version

    cols = list(columns)
    assert cols and cols[0] == "t", cols
    table_schema = {"title": name, "type": "object",
                    "properties": {c: {"type": ["number", "null"]} for c in cols}}
    with path.open("wb") as f:
        w = Writer(f)
        w.start(profile=PROFILE, library=f"omni-dsc {version()}")
        s_frame = w.register_schema(name="omni_dsc.CanFrame", encoding="jsonschema",
                                    data=json.dumps(_FRAME_SCHEMA).encode())
        s_table = w.register_schema(name=name, encoding="jsonschema", data=json.dumps(table_schema).encode())
        c_frame = w.register_channel(topic="/can", message_encoding="json", schema_id=s_frame)
        c_table = w.register_channel(topic=topic, message_encoding="json", schema_id=s_table)
        for k, m in enumerate(frames):
            ns = _ns(float(m.timestamp))
            msg = {"id": m.arbitration_id, "extended": bool(m.is_extended_id), "dlc": m.dlc,
                   "data": list(bytes(m.data)), "rx": bool(m.is_rx)}
            w.add_message(channel_id=c_frame, log_time=ns, publish_time=ns, sequence=k, data=json.dumps(msg).encode())
        for k, row in enumerate(rows):
            ns = _ns(t0 + float(row[0]))
            rec = {c: (float(v) if math.isfinite(v) else None) for c, v in zip(cols, row)}
            w.add_message(channel_id=c_table, log_time=ns, publish_time=ns, sequence=k, data=json.dumps(rec).encode())
        w.finish()
    return {"/can": len(frames), topic: len(rows)}


def write_run_mcap(path: Path, cfg, log: Path, trace: Path) -> dict[str, int]:  # cfg: Config
    """``omr hil --mcap``: the run's trace.csv rows and its CAN log in one file."""
    from drivers.canlog import read_can_log
    from tools.figures import read_table
    from tools.replay import replay_frames

    frames = list(read_can_log(log))
    t0 = replay_frames(cfg, frames, str(log), estimate=False).summary["t0_log_s"]
    tb = read_table(trace)
    cols = list(tb)
    rows = np.column_stack([tb[c] for c in cols])
    return write_mcap(path, frames, "/omr/trace", cols, rows, t0)


def read_mcap(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every message of an MCAP file written here, per topic: (log time [ns], decoded JSON), in log-time order."""
    check_available()
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, dict]]] = {}
    with path.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out


def frames_of(messages: Iterable[tuple[int, dict]]) -> list[can.Message]:
    """``/can`` messages back as python-can frames (timestamps in s)."""
    return [can.Message(timestamp=ns * 1e-9, arbitration_id=d["id"], is_extended_id=d["extended"], dlc=d["dlc"],
                        data=bytes(d["data"]), is_rx=d["rx"]) for ns, d in messages]
