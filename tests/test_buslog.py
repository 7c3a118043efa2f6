"""The robot's CAN log from its one bus (firmware_py/buslog.py): no second handle, no notifier thread.

PCAN, slcan, serial and most USB adapters allow one handle per channel: a second python-can bus on the robot's
channel (the log's, as before) fails to open. :class:`OneHandleBus` is python-can's virtual bus with that
limit, installed as the ``virtual`` interface for the run: ``omr run`` must open it once, and its CAN log must
hold exactly what passed through that one handle — every frame sent and every frame read, in that order, with
the direction — as the fake adapter itself recorded it. The plant (the drives on the other end of the wire)
opens python-can's plain VirtualBus class directly, not through the interface table.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import ClassVar

import can
import pytest
from can.interfaces.virtual import VirtualBus
from test_cli_robot import _config, running

from drivers.canlog import open_can_log, read_can_log
from firmware_py.buslog import BusLog, LoggedBus
from firmware_py.config import load_config
from firmware_py.framelog import RingWriter
from hil.plant_sim import PlantSimulator
from tools.cli import main


class OneHandleBus(VirtualBus):
    """python-can's virtual bus, one handle per channel (as a PCAN/slcan adapter), recording what passes it."""

    open_channels: ClassVar[set[str]] = set()
    passed: ClassVar[dict[str, list[tuple[str, int, bytes]]]] = {}

    def __init__(self, channel: str, **kw: object) -> None:
        if channel in OneHandleBus.open_channels:
            raise can.CanInitializationError(f"{channel} is already open: this adapter allows one handle")
        super().__init__(channel=channel, **kw)
        OneHandleBus.open_channels.add(channel)
        self._log = OneHandleBus.passed.setdefault(channel, [])
        self._one = channel

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        self._log.append(("tx", msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = super().recv(timeout)
        if msg is not None:
            self._log.append(("rx", msg.arbitration_id, bytes(msg.data)))
        return msg

    def shutdown(self) -> None:
        OneHandleBus.open_channels.discard(self._one)
        super().shutdown()


@pytest.fixture
def one_handle(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(can.interfaces.BACKENDS, "virtual", (__name__, "OneHandleBus"))


@contextmanager
def _plant(path: Path, channel: str) -> Iterator[PlantSimulator]:
    cfg = load_config(path)
    bus = VirtualBus(channel=channel)  # the drives' end of the wire (python-can's class, not the interface table)
    try:
        with running(PlantSimulator(cfg, bus, cfg.motors.protocol)) as plant:
            yield plant
    finally:
        bus.shutdown()


def test_the_fake_adapter_refuses_a_second_handle(one_handle: None) -> None:
    ch = f"one-{uuid.uuid4().hex[:8]}-v"
    with can.Bus(interface="virtual", channel=ch):
        with pytest.raises(can.CanInitializationError, match="one handle"):
            can.Bus(interface="virtual", channel=ch)
    can.Bus(interface="virtual", channel=ch).shutdown()  # free again once closed


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_omr_run_logs_every_frame_from_its_one_bus(tmp_path: Path, capsys, one_handle: None,
                                                   protocol: str) -> None:
    path, channel = _config(tmp_path, protocol)
    out = tmp_path / "out"
    n_threads = threading.active_count()
    with _plant(path, channel):
        rc = main(["run", "--config", str(path), "--duration", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err[-2000:]
    assert "one handle" not in err
    passed = OneHandleBus.passed[channel]
    logged = [("rx" if m.is_rx else "tx", m.arbitration_id, bytes(m.data))
              for m in read_can_log(out / "blf-dsc" / "can.blf")]
    # 1 s at 500 Hz: 500 cycles of 1 (DJI) or 3 (ODrive) commands sent, and about 3 feedback frames read per cycle
    # (2 per cycle at least: a loaded machine delays a few, 1488 of 1500 seen)
    assert sum(d == "rx" for d, _, _ in passed) >= 2 * 500
    assert sum(d == "tx" for d, _, _ in passed) >= (1 if protocol == "dji" else 3) * 500
    assert logged == passed  # every frame, in the order the one handle passed it, with its direction
    assert threading.active_count() <= n_threads + 1  # no notifier thread left behind (the plant's has ended)


def test_a_long_run_drains_the_ring_from_the_background_writer(tmp_path: Path) -> None:
    """A ring smaller than the run: the writer thread starts at 3/4 and keeps up; nothing dropped, order kept."""
    ch = f"ring-{uuid.uuid4().hex[:8]}-v"
    path = tmp_path / "can.asc"
    with can.Bus(interface="virtual", channel=ch, ignore_config=True) as raw, \
            can.Bus(interface="virtual", channel=ch, ignore_config=True) as peer:
        log = BusLog(raw, path, capacity=1024)
        bus = log.bus
        assert isinstance(bus, LoggedBus) and log.writer.ring is not None
        expect = []
        for k in range(4000):
            if k % 2:
                peer.send(can.Message(arbitration_id=0x100 + k % 64, data=k.to_bytes(4, "little"),
                                      is_extended_id=False))
                msg = bus.recv(1.0)
                assert msg is not None
                expect.append(("rx", msg.arbitration_id, bytes(msg.data)))
            else:
                bus.send(can.Message(arbitration_id=0x200 + k % 64, data=k.to_bytes(4, "little"),
                                     is_extended_id=False))
                expect.append(("tx", 0x200 + k % 64, k.to_bytes(4, "little")))
            ring = bus.ring
            if ring.written - ring.read > 800:  # past 3/4 (768): give the writer thread its turn (every 0.25 s)
                end = time.monotonic() + 10.0
                while ring.written - ring.read > 100 and time.monotonic() < end:
                    time.sleep(0.01)
        assert log.writer._thread is not None  # the ring filled: the background writer ran
        assert log.stop() is None and log.writer.dropped == 0
    got = [("rx" if m.is_rx else "tx", m.arbitration_id, bytes(m.data)) for m in read_can_log(path)]
    assert got == expect


def test_a_full_ring_is_an_incomplete_log_not_a_silent_one(tmp_path: Path) -> None:
    ch = f"full-{uuid.uuid4().hex[:8]}-v"
    with can.Bus(interface="virtual", channel=ch, ignore_config=True) as raw:
        log = BusLog(raw, tmp_path / "can.blf", capacity=256)
        log.writer.half_full = lambda: None  # type: ignore[method-assign]  # a writer that never gets to run
        for k in range(300):
            log.bus.send(can.Message(arbitration_id=k, data=b"", is_extended_id=False))
        err = log.stop()
    # 300 frames into a ring of 256 that nobody drains: 44 not logged, and said (as the HIL's in-process log does;
    # omr run then removes the incomplete log, exit 1)
    assert err is not None and "44 frames did not fit" in err
    assert len(list(read_can_log(tmp_path / "can.blf"))) == 256


def test_the_ring_writer_merges_rings_in_recording_order(tmp_path: Path) -> None:
    path = tmp_path / "can.log"
    w = RingWriter(open_can_log(path), 512)
    a, b = w.ring(), w.ring()
    for k in range(100):
        (a if k % 3 else b).record(can.Message(arbitration_id=k, data=b"\x01", is_extended_id=False), 5.0 - k * 0.01,
                                   w.next_seq(), bool(k % 2))
    w.close()
    assert [m.arbitration_id for m in read_can_log(path)] == list(range(100))  # by sequence, not by timestamp
