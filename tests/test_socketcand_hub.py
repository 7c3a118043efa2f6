"""Tests of ``hil.socketcand_hub`` against real python-can ``socketcand`` clients.

Every wait here is functional (bounded by a generous timeout so that a broken hub fails instead of
hanging); no test asserts on wall time. Negative checks ("X receives nothing") use a sentinel frame
sent *after* the frames that must not arrive: the hub keeps per-client order, so a wrongly routed
frame would be received before the sentinel.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import can
import canhelpers
import pytest
from can.interfaces.socketcand import socketcand as pycan_socketcand
from hypothesis import given
from hypothesis import strategies as st

from hil.socketcand_hub import (
    THREAD_NAME_PREFIX,
    SocketcandHub,
    format_error_frame,
    format_frame,
    main,
    parse_send,
)

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 60.0  # upper bound of functional waits; they normally take milliseconds

MsgKey = tuple[int, bool, bool, int, bytes]


# --------------------------------------------------------------------------- helpers


@pytest.fixture(autouse=True)
def _quiet_python_can() -> Iterator[None]:
    """python-can's socketcand client logs a WARNING whenever one recv() ends inside an element."""
    logger = logging.getLogger("can.interfaces.socketcand.socketcand")
    level = logger.level
    logger.setLevel(logging.ERROR)
    yield
    logger.setLevel(level)


def key(msg: can.Message) -> MsgKey:
    """What a frame on the bus is made of (no timestamp, channel or direction)."""
    return (msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, msg.dlc, bytes(msg.data))


def sample_frames() -> list[can.Message]:
    """Standard and extended ids (including an extended id below 0x800), each with DLC 0..8."""
    ids = [(0x000, False), (0x123, False), (0x7FF, False), (0x00000000, True), (0x00000123, True),
           (0x1ABCDEF0, True), (0x1FFFFFFF, True)]  # fmt: skip
    return [
        can.Message(
            arbitration_id=can_id,
            is_extended_id=ext,
            data=bytes((0xFF - 17 * i - n) & 0xFF for i in range(n)),
        )
        for can_id, ext in ids
        for n in range(9)
    ]


def sentinel(tag: int) -> can.Message:
    """A frame that marks "everything before me has been routed"."""
    return can.Message(arbitration_id=0x5A5, is_extended_id=False, data=b"SENT" + tag.to_bytes(4, "big"))


@contextlib.contextmanager
def client(port: int, channel: str = "can0", **kwargs: object) -> Iterator[can.BusABC]:
    """A python-can socketcand client of the hub on 127.0.0.1:*port*; shut down on exit."""
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel=channel, ignore_config=True, **kwargs)
    try:
        yield bus
    finally:
        bus.shutdown()


def recv_n(bus: can.BusABC, n: int, timeout: float = TIMEOUT) -> list[can.Message]:
    """Receive up to *n* frames, giving up after *timeout* seconds in total."""
    return canhelpers.recv_n(bus, n, timeout)


def wait_until(predicate: Callable[[], bool], timeout: float = TIMEOUT) -> bool:
    """Poll *predicate* until it holds (True) or *timeout* passes (False)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def hub_threads() -> list[str]:
    """Names of live threads started by any SocketcandHub."""
    return [t.name for t in threading.enumerate() if t.name.startswith(THREAD_NAME_PREFIX)]


def socket_fds() -> int:
    """Number of this process's open socket file descriptors (Linux /proc)."""
    count = 0
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            count += os.readlink(f"/proc/self/fd/{fd}").startswith("socket:")
    return count


class RawClient:
    """A hand-driven socketcand client on a plain TCP socket, for protocol-level checks."""

    def __init__(self, port: int, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(TIMEOUT)
        self.sock.connect(("127.0.0.1", port))
        self.buf = b""

    def send(self, text: str) -> None:
        self.sock.sendall(text.encode("ascii"))

    def element(self) -> str:
        """Next complete ``< ... >`` element from the server."""
        while b">" not in self.buf:
            data = self.sock.recv(4096)
            if not data:
                raise EOFError(f"server closed; pending {self.buf!r}")
            self.buf += data
        end = self.buf.index(b">") + 1
        out, self.buf = self.buf[:end], self.buf[end:]
        return out.decode("ascii")

    def join(self, channel: str = "can0") -> None:
        assert self.element() == "< hi >"
        self.send(f"< open {channel} >")
        assert self.element() == "< ok >"
        self.send("< rawmode >")
        assert self.element() == "< ok >"

    def reset(self) -> None:
        """Close abruptly: RST instead of FIN."""
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        self.sock.close()

    def close(self) -> None:
        self.sock.close()


def python_c(code: str, *args: str) -> list[str]:
    """Arguments of ``python -c CODE ARGS...`` (CODE dedented)."""
    return ["-c", textwrap.dedent(code), *args]


class ChildProcess:
    """A Python child process whose stdout+stderr lines are collected by a thread."""

    def __init__(self, argv: Sequence[str]) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
        self.proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=REPO,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, pattern: str, timeout: float = TIMEOUT) -> re.Match[str]:
        """Wait for a line matching *pattern*; fail with everything the child printed otherwise."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            try:
                line = self.lines.get(timeout=max(0.0, remaining))
            except queue.Empty:
                pytest.fail(f"child never printed {pattern!r}; output: {self.seen}, rc={self.proc.poll()}")
            self.seen.append(line)
            match = re.search(pattern, line)
            if match:
                return match

    def finish(self, timeout: float = TIMEOUT) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.kill()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(TIMEOUT)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@pytest.fixture
def hub() -> Iterator[SocketcandHub]:
    with SocketcandHub() as h:
        yield h
    assert hub_threads() == []


# --------------------------------------------------------------------------- encoding


@given(
    can_id=st.integers(0, 0x1FFFFFFF),
    extended=st.booleans(),
    data=st.binary(min_size=0, max_size=8),
)
def test_encoding_round_trips_through_python_can_converters(can_id: int, extended: bool, data: bytes) -> None:
    """What python-can sends, parse_send reads; what format_frame writes, python-can reads back."""
    if not extended:
        can_id &= 0x7FF
    msg = can.Message(arbitration_id=can_id, is_extended_id=extended, data=data)
    sent = pycan_socketcand.convert_can_message_to_ascii_message(msg)
    fields = sent[1:-1].split()
    assert fields[0] == "send"
    assert parse_send(fields[1:]) == (can_id, extended, data)
    received = pycan_socketcand.convert_ascii_message_to_can_message(
        format_frame(can_id, extended, data).decode("ascii")
    )
    assert received is not None
    assert key(received) == key(msg)


def test_error_frame_encoding_is_read_as_error_frame_by_python_can() -> None:
    msg = pycan_socketcand.convert_ascii_message_to_can_message(format_error_frame(0x40).decode())
    assert msg is not None and msg.is_error_frame and msg.arbitration_id == 0x40


@pytest.mark.parametrize(
    "fields",
    [
        [],
        ["123"],
        ["123", "2", "1"],  # fewer bytes than DLC (what python-can sends for a remote frame)
        ["123", "1", "1", "2"],  # more bytes than DLC
        ["123", "9", *["0"] * 9],  # DLC > 8 (CAN FD is not supported)
        ["800", "0"],  # 3-digit id beyond 11 bit
        ["20000000", "0"],  # 8-digit id beyond 29 bit
        ["xyz", "0"],
        ["123", "1", "100"],  # byte > 0xFF
        ["123", "A"],  # DLC is decimal in socketcand
    ],
)
def test_parse_send_rejects_malformed_commands(fields: list[str]) -> None:
    assert parse_send(fields) is None


# --------------------------------------------------------------------------- python-can clients


def test_two_clients_exchange_frames_both_ways_without_echo(hub: SocketcandHub) -> None:
    frames = sample_frames()
    with client(hub.port) as a, client(hub.port) as b:
        for msg in frames:
            a.send(msg)
        assert [key(m) for m in recv_n(b, len(frames))] == [key(m) for m in frames]

        back = frames[::-1]
        for msg in back:
            b.send(msg)
        # a's own frames were routed before these: an echo to the sender would come first
        assert [key(m) for m in recv_n(a, len(back))] == [key(m) for m in back]

        a.send(sentinel(1))
        assert [key(m) for m in recv_n(b, 1)] == [key(sentinel(1))]

        n = 2 * len(frames) + 1
        assert wait_until(lambda: hub.stats().frames_forwarded == n)
        stats = hub.stats()
        assert (stats.frames_received, stats.frames_dropped, stats.frames_rejected) == (n, 0, 0)
        assert (stats.clients_connected, stats.clients_total) == (2, 2)
        assert hub.frames_forwarded == n


def test_client_on_another_channel_sees_nothing(hub: SocketcandHub) -> None:
    frames = sample_frames()
    with (
        client(hub.port, "can0") as a,
        client(hub.port, "can0") as b,
        client(hub.port, "can1") as c,
        client(hub.port, "can1") as d,
    ):
        for msg in frames:
            a.send(msg)
        assert len(recv_n(b, len(frames))) == len(frames)  # all of them routed by now
        d.send(sentinel(2))
        assert [key(m) for m in recv_n(c, 1)] == [key(sentinel(2))]
        a.send(sentinel(3))
        assert [key(m) for m in recv_n(b, 1)] == [key(sentinel(3))]  # d's frame did not leak either
        assert (hub.receivers("can0"), hub.receivers("can1"), hub.receivers("can2")) == (2, 2, 0)


def test_many_frames_both_ways_without_loss(hub: SocketcandHub) -> None:
    n = 5000

    def numbered(i: int, ext: bool) -> can.Message:
        return can.Message(arbitration_id=i & 0x7FF, is_extended_id=ext, data=i.to_bytes(4, "little"))

    with client(hub.port) as a, client(hub.port) as b:
        errors: list[BaseException] = []

        def blast(bus: can.BusABC, ext: bool) -> None:
            try:
                for i in range(n):
                    bus.send(numbered(i, ext))
            except BaseException as exc:  # reported by the main thread
                errors.append(exc)

        senders = [threading.Thread(target=blast, args=(a, False)), threading.Thread(target=blast, args=(b, True))]
        for t in senders:
            t.start()
        got_b = recv_n(b, n)
        got_a = recv_n(a, n)
        for t in senders:
            t.join(TIMEOUT)
        assert errors == []
        assert [key(m) for m in got_b] == [key(numbered(i, False)) for i in range(n)]
        assert [key(m) for m in got_a] == [key(numbered(i, True)) for i in range(n)]
        assert wait_until(lambda: hub.stats().frames_forwarded == 2 * n)
        assert hub.stats().frames_dropped == 0


def test_error_frame_injection_reaches_python_can_receivers(hub: SocketcandHub) -> None:
    with client(hub.port, "can0") as a, client(hub.port, "can1") as other:
        assert hub.inject_error_frame("can0", 0x40) == 1
        (msg,) = recv_n(a, 1)
        assert msg.is_error_frame and msg.arbitration_id == 0x40
        with client(hub.port, "can1") as peer:
            peer.send(sentinel(4))
            assert [key(m) for m in recv_n(other, 1)] == [key(sentinel(4))]
        assert hub.inject_error_frame("nobody", 0x04) == 0
        assert hub.stats().error_frames_injected == 1
        with pytest.raises(ValueError):
            hub.inject_error_frame("can0", 0x20000000)


def test_join_while_traffic_flows_even_if_the_client_reads_its_ok_late(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A frame glued to ``< ok >`` makes python-can's handshake fail; the hub holds frames back.

    The client is made to pause between sending ``< rawmode >`` and reading the answer, as a
    descheduled process would; meanwhile another client keeps sending. (With ``join_delay_s=0``
    this fails on every join.)
    """
    original = pycan_socketcand.SocketCanDaemonBus._tcp_send

    def slow_tcp_send(self: pycan_socketcand.SocketCanDaemonBus, msg: str) -> None:
        original(self, msg)
        if msg == "< rawmode >":
            time.sleep(0.05)

    with SocketcandHub(join_delay_s=2.0) as hub, client(hub.port) as sender:
        stop = threading.Event()

        def traffic() -> None:
            while not stop.is_set():
                sender.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01"))
                time.sleep(0.002)

        thread = threading.Thread(target=traffic)
        thread.start()
        try:
            monkeypatch.setattr(pycan_socketcand.SocketCanDaemonBus, "_tcp_send", slow_tcp_send)
            for _ in range(3):
                with client(hub.port) as late:  # raises can.CanError if a frame was glued to '< ok >'
                    late.send(sentinel(5))  # also ends the hold early: the client has read its '< ok >'
                    (msg,) = recv_n(late, 1)
                    assert key(msg)[:2] == (0x42, False)
        finally:
            stop.set()
            thread.join(TIMEOUT)


def test_channel_allowlist_refuses_other_channels() -> None:
    with SocketcandHub(channels=["can0"]) as hub:
        with pytest.raises(can.CanError, match="could not open bus"), client(hub.port, "can1"):
            pass
        with pytest.raises(can.CanError, match="could not open bus"), client(hub.port, "can0" * 5):
            pass
        with client(hub.port, "can0") as a, client(hub.port, "can0") as b:
            a.send(sentinel(6))
            assert [key(m) for m in recv_n(b, 1)] == [key(sentinel(6))]
        assert wait_until(lambda: hub.stats().clients_connected == 0)


def test_wait_for_receivers(hub: SocketcandHub) -> None:
    assert hub.wait_for_receivers("can0", 1, timeout=0.05) is False
    with client(hub.port):
        assert hub.wait_for_receivers("can0", 1, timeout=TIMEOUT) is True
        assert hub.receivers("can0") == 1
    assert wait_until(lambda: hub.receivers("can0") == 0)


# --------------------------------------------------------------------------- protocol on a raw socket


def test_protocol_elements_on_a_raw_socket(hub: SocketcandHub) -> None:
    raw = RawClient(hub.port)
    try:
        assert raw.element() == "< hi >"
        raw.send("< send 123 0 >")  # no bus opened yet
        assert raw.element() == "< error unknown command >"
        raw.send("< open can0 >")
        assert raw.element() == "< ok >"
        raw.send("< echo >")
        assert raw.element() == "< echo >"
        raw.send("< subscribe 0 0 123 >")  # BCM commands are not implemented
        assert raw.element() == "< error unknown command >"
        raw.send("garbage before < rawmode >")
        assert raw.element() == "< ok >"
        with client(hub.port) as peer:
            peer.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b""))
            peer.send(can.Message(arbitration_id=0x1ABCDEF0, is_extended_id=True, data=b"\x01\xab"))
            assert re.fullmatch(r"< frame 123 \d+\.\d{6}  >", raw.element())
            assert re.fullmatch(r"< frame 1ABCDEF0 \d+\.\d{6} 01AB >", raw.element())

            # malformed sends are ignored without a reply; commands may arrive split and batched
            raw.send("< send 123 2 1 >< send 800 0 >< send 1")
            raw.send("23 1 1 2 >< send 7E5 2 0a F1 >")
            (msg,) = recv_n(peer, 1)
            assert key(msg) == (0x7E5, False, False, 2, b"\x0a\xf1")
            assert hub.stats().frames_rejected == 3

            raw.send("< bcmmode >")
            assert raw.element() == "< ok >"
            received = hub.stats().frames_received
            peer.send(sentinel(7))  # not for a client in BCM mode
            assert wait_until(lambda: hub.stats().frames_received == received + 1)  # routed
            raw.send("< rawmode >")
            assert raw.element() == "< ok >"
            peer.send(sentinel(8))
            assert raw.element().endswith(" 53454E5400000008 >")  # sentinel 8, not 7
            raw.send("< echo >")
            assert raw.element() == "< echo >"
    finally:
        raw.close()


# --------------------------------------------------------------------------- robustness, shutdown


def test_abrupt_disconnects_do_not_break_the_hub(hub: SocketcandHub, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger="hil.socketcand_hub")
    with client(hub.port) as a, client(hub.port) as b:
        # a raw client that resets the connection in the middle of a command
        raw = RawClient(hub.port)
        raw.join()
        raw.send("< send 12")
        # a python-can client in another process, killed with SIGKILL while frames flow to it
        child = ChildProcess(
            python_c(
                """
            import sys, time, can
            bus = can.Bus(interface="socketcand", host="127.0.0.1", port=int(sys.argv[1]),
                          channel="can0", ignore_config=True)
            print("JOINED", flush=True)
            time.sleep(600)
            """,
                str(hub.port),
            )
        )
        try:
            child.expect("JOINED")
            # a python-can client in this process that goes away with frames queued for it
            gone = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="can0", ignore_config=True)
            assert hub.wait_for_receivers("can0", 5, timeout=TIMEOUT)
            for i in range(200):
                a.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=i.to_bytes(2, "big")))
                if i == 50:
                    raw.reset()
                    child.proc.kill()
                if i == 100:
                    gone.shutdown()
        finally:
            child.kill()
        assert [int.from_bytes(m.data, "big") for m in recv_n(b, 200)] == list(range(200))
        assert wait_until(lambda: hub.receivers("can0") == 2 and hub.stats().clients_connected == 2)
        b.send(sentinel(9))
        assert [key(m) for m in recv_n(a, 1)] == [key(sentinel(9))]
        with client(hub.port) as c:  # still accepting
            a.send(sentinel(10))
            assert [key(m) for m in recv_n(c, 1)] == [key(sentinel(10))]
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR] == []


def test_a_client_that_stops_reading_loses_frames_but_does_not_stall_the_bus() -> None:
    queue_limit = 2000
    with open("/proc/sys/net/ipv4/tcp_wmem") as f:
        wmem_max = int(f.read().split()[2])
    # enough to fill the kernel's send buffer towards the stuck client, then its queue in the hub
    n = 2 * wmem_max // 40 + 10 * queue_limit
    chunk = 1000  # < what the TCP buffers towards b hold while b is not reading
    with SocketcandHub(queue_limit=queue_limit) as hub:
        a, b, stuck = RawClient(hub.port), RawClient(hub.port), RawClient(hub.port, rcvbuf=4096)
        try:
            for c in (a, b, stuck):
                c.join()
            seen = 0
            for first in range(0, n, chunk):  # b reads as it goes, so b never falls a chunk behind
                count = min(chunk, n - first)
                commands = (
                    f"< send 200 4 {' '.join(f'{x:x}' for x in i.to_bytes(4, 'big'))} >"
                    for i in range(first, first + count)
                )
                a.send("".join(commands))
                for i in range(first, first + count):
                    element = b.element()
                    assert element.endswith(f" {i:08X} >"), element
                    seen += 1
            assert seen == n
            stats = hub.stats()
            assert stats.frames_received == n
            assert stats.frames_dropped > 0  # for the stuck client only: b got every frame
            hub.close()  # must not hang on the writer blocked in sendall() to the stuck client
            assert hub_threads() == []
        finally:
            for c in (a, b, stuck):
                c.close()


def test_close_joins_all_threads_and_closes_all_sockets() -> None:
    gc.collect()
    fds_before = socket_fds()
    threads_before = threading.active_count()
    hub = SocketcandHub().start()
    port = hub.port
    raws = [RawClient(port) for _ in range(3)]
    raws[0].join()
    raws[1].element()  # greeted, nothing opened
    with client(port) as a, client(port) as b:
        a.send(sentinel(11))
        assert len(recv_n(b, 1)) == 1
        assert len(hub_threads()) == 1 + 2 * 5  # acceptor + reader/writer per client
        hub.close()
        assert hub_threads() == []
        assert threading.active_count() == threads_before
        for raw in raws:  # every client connection was closed by the hub: EOF after pending data
            with contextlib.suppress(EOFError):
                while True:
                    raw.element()
            assert raw.sock.recv(1) == b""
        with pytest.raises(ConnectionRefusedError), socket.create_connection(("127.0.0.1", port), 5):
            pass
    for raw in raws:
        raw.close()
    hub.close()  # idempotent
    gc.collect()
    assert socket_fds() == fds_before


def test_context_manager_closes_on_exception_and_hub_cannot_restart() -> None:
    with pytest.raises(ZeroDivisionError), SocketcandHub() as hub, client(hub.port):
        assert hub_threads() != []
        _ = 1 / 0
    assert hub_threads() == []
    with pytest.raises(RuntimeError):
        hub.start()
    never_started = SocketcandHub()
    never_started.close()
    with pytest.raises(RuntimeError):
        _ = never_started.port


def test_port_in_use_raises_and_leaves_nothing_running() -> None:
    with SocketcandHub() as first:
        second = SocketcandHub(port=first.port)
        with pytest.raises(OSError):
            second.start()
        second.close()
        assert [n for n in hub_threads() if not n.endswith(f"-{first.port}")] == []


@pytest.mark.parametrize("kwargs", [{"port": -1}, {"port": 65536}, {"queue_limit": 0}, {"join_delay_s": -1.0}])
def test_invalid_parameters_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        SocketcandHub(**kwargs)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- other processes


def test_cross_process_hub_and_client_in_a_child_process() -> None:
    """Hub + an echo-service client in a child process; the other client here, as in HIL."""
    burst = 2000
    child = ChildProcess(
        python_c(
            """
        import sys, logging, can
        from hil.socketcand_hub import SocketcandHub
        logging.getLogger("can").setLevel(logging.ERROR)
        burst = int(sys.argv[1])
        with SocketcandHub() as hub:
            print(f"PORT {hub.port}", flush=True)
            with can.Bus(interface="socketcand", host=hub.host, port=hub.port, channel="hil",
                         ignore_config=True) as bus:
                if not hub.wait_for_receivers("hil", 2, timeout=120):
                    sys.exit(3)
                print("READY", flush=True)  # both ends joined: from now on nothing is lost
                served = 0
                while True:
                    msg = bus.recv(timeout=120)
                    if msg is None:
                        sys.exit(4)
                    if (msg.arbitration_id, msg.is_extended_id) == (0x7FF, False):
                        break
                    bus.send(can.Message(arbitration_id=msg.arbitration_id ^ 1,
                                         is_extended_id=msg.is_extended_id,
                                         data=bytes(reversed(msg.data))))
                    served += 1
                for i in range(burst):
                    bus.send(can.Message(arbitration_id=0x300, is_extended_id=False,
                                         data=i.to_bytes(4, "little")))
                bye = bus.recv(timeout=120)
                if bye is None or bye.arbitration_id != 0x7FE:
                    sys.exit(5)
            print(f"SERVED {served} RECEIVED {hub.stats().frames_received}", flush=True)
        """,
            str(burst),
        )
    )
    try:
        port = int(child.expect(r"^PORT (\d+)$").group(1))
        frames = [m for m in sample_frames() if m.arbitration_id not in (0x7FF, 0x7FE)]
        with client(port, "hil") as bus:
            child.expect("^READY$")  # frames sent before the child's client joined would be lost
            for msg in frames:
                bus.send(msg)
                (reply,) = recv_n(bus, 1)
                assert key(reply) == (
                    msg.arbitration_id ^ 1,
                    msg.is_extended_id,
                    False,
                    msg.dlc,
                    bytes(reversed(msg.data)),
                )
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
            got = recv_n(bus, burst)
            assert [int.from_bytes(m.data, "little") for m in got] == list(range(burst))
            bus.send(can.Message(arbitration_id=0x7FE, is_extended_id=False))
        child.expect(rf"^SERVED {len(frames)} RECEIVED {2 * len(frames) + 2 + burst}$")
        assert child.finish() == 0
    finally:
        child.kill()


def test_cli_serves_until_sigint_and_reports_counters() -> None:
    child = ChildProcess(["-m", "hil.socketcand_hub", "--port", "0", "--channel", "can0"])
    try:
        port = int(child.expect(r"^socketcand hub listening on 127\.0\.0\.1:(\d+)$").group(1))
        with client(port) as a, client(port) as b:
            a.send(sentinel(12))
            assert [key(m) for m in recv_n(b, 1)] == [key(sentinel(12))]
        child.proc.send_signal(signal.SIGINT)
        child.expect(r"^socketcand hub stopped: frames_received=1 frames_forwarded=1 ")
        assert child.finish() == 0
    finally:
        child.kill()


@pytest.mark.parametrize("argv", [["--port", "65536"], ["--port", "x"], ["--queue-limit", "0"]])
def test_cli_bad_arguments_exit_2(argv: Sequence[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


def test_cli_port_in_use_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    with SocketcandHub() as hub:
        assert main(["--port", str(hub.port)]) == 1
    assert "cannot listen on 127.0.0.1" in capsys.readouterr().err
