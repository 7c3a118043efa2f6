"""CAN logs by suffix (drivers/canlog.py): every format python-can writes and reads round-trips our frames."""

from __future__ import annotations

import importlib.util
import struct
import subprocess
import sys
from pathlib import Path

import can
import pytest

from drivers.canlog import LOG_FORMATS, CanLogError, check_format, open_can_log, read_can_log

HAVE_ASAMMDF = importlib.util.find_spec("asammdf") is not None


def _frames() -> list[can.Message]:
    """ODrive CANSimple frames of one cycle (node << 5 | cmd) and a DJI command, on a channel whose name ends in
    digits (python-can's BLF writer would take 99999 as the u16 channel number and its thread would die)."""
    out = []
    for k in range(50):
        t = 1000.0 + 0.001 * k
        for node in range(3):
            out.append(can.Message(timestamp=t, arbitration_id=(node << 5) | 0x00E, is_extended_id=False,
                                   data=struct.pack("<f", 0.01 * k - 0.2) + bytes(4), dlc=8,
                                   channel="omr-hil-99999"))
            out.append(can.Message(timestamp=t + 2e-4, arbitration_id=(node << 5) | 0x009, is_extended_id=False,
                                   data=struct.pack("<ff", 0.5 * k, -1.25), channel="omr-hil-99999", is_rx=True))
        out.append(can.Message(timestamp=t + 5e-4, arbitration_id=0x200, is_extended_id=False,
                               data=struct.pack(">4h", 100, -200, 300, 0), channel="omr-hil-99999"))
    return out


def test_the_formats_are_python_cans_writers_that_it_reads_back() -> None:
    # the list (.blf, .asc, .log, .mf4, .trc, .csv) plus python-can's SQLite .db; not .txt (write-only)
    assert set(LOG_FORMATS) == {"asc", "blf", "csv", "db", "log", "mf4", "trc"}


@pytest.mark.parametrize("fmt", LOG_FORMATS)
def test_every_format_round_trips_the_frames(fmt: str, tmp_path: Path) -> None:
    if fmt == "mf4" and not HAVE_ASAMMDF:
        pytest.skip("asammdf not installed (the mf4 extra)")
    path = tmp_path / f"can.{fmt}"
    sent = _frames()
    writer = open_can_log(path)
    for msg in sent:
        writer.on_message_received(msg)
    writer.stop()
    got = list(read_can_log(path))
    assert len(got) == len(sent) == 350
    for a, b in zip(sent, got, strict=True):
        assert (b.arbitration_id, bytes(b.data), b.is_extended_id) == (a.arbitration_id, bytes(a.data), False)
        # relative timing kept to 10 µs: ASC and candump write 6 decimals, TRC 0.1 ms… checked below
    tol = 1e-4 if fmt == "trc" else 1e-5
    dt_sent = [m.timestamp - sent[0].timestamp for m in sent]
    dt_got = [m.timestamp - got[0].timestamp for m in got]
    assert max(abs(x - y) for x, y in zip(dt_sent, dt_got, strict=True)) < tol


def test_unknown_format_and_missing_file_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(CanLogError, match=r"unknown CAN log format 'pcap'.*asc, blf"):
        check_format("pcap")
    with pytest.raises(CanLogError, match="unknown CAN log format 'txt'"):
        open_can_log(tmp_path / "can.txt")
    with pytest.raises(CanLogError, match="no such CAN log file"):
        read_can_log(tmp_path / "nothing.blf")
    (tmp_path / "x.pcap").write_bytes(b"\0")
    with pytest.raises(CanLogError, match=r"reads no \.pcap logs"):
        read_can_log(tmp_path / "x.pcap")


@pytest.mark.skipif(HAVE_ASAMMDF, reason="asammdf is installed: the missing-library message cannot show")
def test_mf4_without_asammdf_says_what_to_install(tmp_path: Path) -> None:
    with pytest.raises(CanLogError, match=r"needs the asammdf package: pip install 'omni-dsc\[mf4\]'"):
        open_can_log(tmp_path / "can.mf4")
    r = subprocess.run([sys.executable, "-m", "firmware_py", "hil", "--log-format", "mf4", "--duration", "0.1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--log-format: CAN log format mf4 needs the asammdf package" in r.stderr
