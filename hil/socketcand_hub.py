"""A small socketcand-protocol hub: a software CAN bus over TCP.

The hub speaks enough of the socketcand protocol (linux-can/socketcand, ``doc/protocol.md``) for
python-can's ``socketcand`` client interface::

    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="can0",
                  ignore_config=True)

Every client that opened channel ``C`` and switched to raw mode receives every frame that any *other*
client sends on ``C`` (never its own, like a SocketCAN raw socket without ``CAN_RAW_RECV_OWN_MSGS``,
which is what socketcand gives its clients). Channels are created on first use; frames are never
routed between channels. Frames sent while nobody else listens are counted and dropped, as on a bus
without receivers.

Protocol subset (``<`` and ``>`` delimit each element; replies are sent without line ends)::

    server: < hi >                                   on connect
    client: < open CHANNEL >      server: < ok >      (or < error could not open bus >, then close)
    client: < rawmode >           server: < ok >      now receives < frame ... > elements
    client: < bcmmode >           server: < ok >      stops receiving frames
    client: < send ID DLC B0 .. > (no reply)          ID hex, 8 digits = extended; DLC 0..8;
                                                      malformed ones are ignored, as socketcand does
    client: < echo >              server: < echo >
    other commands                server: < error unknown command >

    server: < frame ID SECS.USECS HEXDATA >           ID as %03X or %08X; data bytes concatenated
    server: < error CLASS SECS.USECS >                only from inject_error_frame()

Details that python-can's client (``can/interfaces/socketcand/socketcand.py``, 4.x) depends on and the
hub honours:

- ``< hi >`` and each ``< ok >`` must arrive alone: the client reads them with one ``recv(256)`` and
  compares the whole string. The hub therefore holds frames for a client that just entered raw mode
  for ``join_delay_s`` (or until that client sends something), so they cannot be glued to its
  ``< ok >``; held frames are delivered afterwards, not lost.
- Data bytes are concatenated without spaces, and a frame without data keeps the two spaces
  (``< frame 123 1.000000  >``): the client splits on single spaces and needs a third field.
- The client decides "extended" by the length of the id field (3 = standard), so ids are always
  printed with 3 or 8 hex digits.
- The client does not transmit remote or error frames as such (it sends them as ``< send >`` without
  their flags; a remote frame with DLC > 0 arrives without data and is rejected here, as socketcand
  rejects it); CAN FD is not supported by either side.

Run it as a program with ``python -m hil.socketcand_hub --port 29536``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import os
import selectors
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Iterable, Sequence
from types import FrameType, TracebackType

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "THREAD_NAME_PREFIX",
    "HubStats",
    "SocketcandHub",
    "format_error_frame",
    "format_frame",
    "main",
    "parse_send",
]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
THREAD_NAME_PREFIX = "socketcand-hub"
MAX_CHANNEL_NAME = 16  # socketcand: "canbus may be at maximum 16 characters long"
_MAX_ELEMENT = 4096  # an unterminated '<...' longer than this is garbage and is discarded
_RECV_SIZE = 65536
_MAX_BATCH = 512  # frames written to a client with one sendall()
_STD_MAX = 0x7FF
_EXT_MAX = 0x1FFFFFFF

_HI = b"< hi >"
_OK = b"< ok >"
_ECHO = b"< echo >"
_ERR_UNKNOWN = b"< error unknown command >"
_ERR_OPEN = b"< error could not open bus >"


@dataclasses.dataclass(frozen=True)
class HubStats:
    """Counters of a :class:`SocketcandHub` (a consistent snapshot).

    Attributes
    ----------
    frames_received : int
        Valid ``< send >`` commands accepted from clients.
    frames_forwarded : int
        ``< frame >`` (and injected ``< error >``) elements written to receiving clients' sockets;
        one frame sent to three receivers counts three.
    frames_dropped : int
        Deliveries given up: the receiver's queue was full, or the receiver left (or switched to BCM
        mode) before they were written.
    frames_rejected : int
        Malformed ``< send >`` commands (ignored without reply, as socketcand does).
    error_frames_injected : int
        Calls of :meth:`SocketcandHub.inject_error_frame` that reached at least one receiver.
    clients_connected : int
        TCP clients connected now.
    clients_total : int
        TCP clients accepted since start.
    """

    frames_received: int = 0
    frames_forwarded: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    error_frames_injected: int = 0
    clients_connected: int = 0
    clients_total: int = 0


def _timestamp() -> str:
    """Return the current wall-clock time as socketcand's ``SECS.USECS``."""
    secs, usecs = divmod(time.time_ns() // 1000, 1_000_000)
    return f"{secs}.{usecs:06d}"


def format_frame(can_id: int, is_extended_id: bool, data: bytes, timestamp: str | None = None) -> bytes:
    """Encode a received frame as socketcand raw mode does.

    Parameters
    ----------
    can_id : int
        Arbitration id (11 or 29 bit).
    is_extended_id : bool
        Print the id with 8 hex digits (extended) instead of 3.
    data : bytes
        0..8 data bytes.
    timestamp : str, optional
        ``SECS.USECS``; default: now.

    Returns
    -------
    bytes
        ``< frame ID SECS.USECS HEXDATA >`` in ASCII. Without data the element ends in two spaces
        before ``>``, exactly as socketcand writes it and as python-can's parser needs it.
    """
    ident = f"{can_id:08X}" if is_extended_id else f"{can_id:03X}"
    stamp = _timestamp() if timestamp is None else timestamp
    return f"< frame {ident} {stamp} {data.hex().upper()} >".encode("ascii")


def format_error_frame(error_class: int, timestamp: str | None = None) -> bytes:
    """Encode an error frame as socketcand raw mode does (``< error CLASS SECS.USECS >``).

    Parameters
    ----------
    error_class : int
        Error class bits (``CAN_ERR_*`` of ``linux/can/error.h``, without ``CAN_ERR_FLAG``), e.g.
        ``0x40`` for bus-off. python-can reports them as the error frame's ``arbitration_id``.
    timestamp : str, optional
        ``SECS.USECS``; default: now.

    Returns
    -------
    bytes
        The ASCII element.
    """
    stamp = _timestamp() if timestamp is None else timestamp
    return f"< error {error_class:03X} {stamp} >".encode("ascii")


def parse_send(args: Sequence[str]) -> tuple[int, bool, bytes] | None:
    """Parse the arguments of a ``< send ID DLC DATA... >`` command.

    Parameters
    ----------
    args : sequence of str
        The whitespace-separated fields after ``send``.

    Returns
    -------
    tuple of (int, bool, bytes) or None
        ``(can_id, is_extended_id, data)``, or None when the command is malformed: DLC not a decimal
        0..8, number of data bytes different from DLC, a byte not hex 00..FF, or an id out of range.
        As in socketcand, the id is extended exactly when it is written with 8 hex digits.
    """
    if len(args) < 2:
        return None
    id_field, dlc_field, *byte_fields = args
    try:
        can_id = int(id_field, 16)
        dlc = int(dlc_field, 10)
        data = bytes(int(b, 16) for b in byte_fields)
    except ValueError:
        return None
    if not 0 <= dlc <= 8 or len(data) != dlc:
        return None
    extended = len(id_field) == 8
    if not 0 <= can_id <= (_EXT_MAX if extended else _STD_MAX):
        return None
    return can_id, extended, data


def _take_elements(buf: bytearray) -> list[str]:
    """Remove every complete ``< ... >`` element from *buf* and return them in order.

    Bytes before a ``<`` are garbage and are dropped (as socketcand does); an incomplete element
    stays in *buf*, unless it grew longer than any valid command, in which case it is dropped too.
    """
    out: list[str] = []
    pos = 0
    while True:
        start = buf.find(b"<", pos)
        if start < 0:
            pos = len(buf)
            break
        end = buf.find(b">", start + 1)
        if end < 0:
            pos = start
            break
        out.append(buf[start : end + 1].decode("ascii", "replace"))
        pos = end + 1
    del buf[:pos]
    if len(buf) > _MAX_ELEMENT:
        log.warning("discarding %d bytes without a closing '>'", len(buf))
        buf.clear()
    return out


class _Outbox:
    """Bounded FIFO of encoded elements for one client, drained by that client's writer thread.

    While *held*, items accumulate but are not handed out (see ``join_delay_s``).
    """

    def __init__(self, limit: int) -> None:
        self._items: deque[bytes] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._limit = limit
        self._closed = False
        self._hold_until = 0.0

    def push(self, item: bytes) -> bool:
        """Queue *item*; return False (item dropped) if the box is full or closed."""
        with self._cond:
            if self._closed or len(self._items) >= self._limit:
                return False
            self._items.append(item)
            if len(self._items) == 1:
                self._cond.notify()
            return True

    def hold(self, until: float) -> None:
        """Hand nothing out before ``time.monotonic() >= until`` (``math.inf``: until release)."""
        with self._cond:
            self._hold_until = until
            self._cond.notify()

    def release(self) -> None:
        """End a hold now."""
        with self._cond:
            if self._hold_until:
                self._hold_until = 0.0
                self._cond.notify()

    def clear(self) -> int:
        """Discard queued items; return how many."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def close(self) -> int:
        """Refuse further items, wake the writer, and return the number of items discarded."""
        with self._cond:
            self._closed = True
            n = len(self._items)
            self._items.clear()
            self._cond.notify_all()
            return n

    def pop_batch(self) -> list[bytes] | None:
        """Block until items may be handed out; return up to ``_MAX_BATCH`` of them, None if closed."""
        with self._cond:
            while True:
                if self._closed:
                    return None
                if self._items:
                    wait = self._hold_until - time.monotonic() if self._hold_until else 0.0
                    if wait <= 0.0:
                        n = min(len(self._items), _MAX_BATCH)
                        return [self._items.popleft() for _ in range(n)]
                    self._cond.wait(None if math.isinf(wait) else wait)
                else:
                    self._cond.wait()


class _Session:
    """One TCP client: a reader thread (commands) and a writer thread (frames to the client)."""

    def __init__(self, hub: SocketcandHub, sock: socket.socket, peer: str) -> None:
        self.hub = hub
        self.sock = sock
        self.peer = peer
        self.channel: str | None = None
        self.mode = "nobus"  # "nobus" -> "bcm" <-> "raw"
        self.outbox = _Outbox(hub.queue_limit)
        self._send_lock = threading.Lock()
        self.reader = threading.Thread(target=self._run_reader, name=f"{THREAD_NAME_PREFIX}-rx-{peer}", daemon=True)
        self.writer = threading.Thread(target=self._run_writer, name=f"{THREAD_NAME_PREFIX}-tx-{peer}", daemon=True)

    def start(self) -> None:
        self.writer.start()
        self.reader.start()

    def abort(self) -> None:
        """Make both threads finish soon: blocked recv() returns b'' and sendall() fails."""
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def _reply(self, element: bytes) -> None:
        with self._send_lock:
            self.sock.sendall(element)

    def _run_writer(self) -> None:
        while True:
            batch = self.outbox.pop_batch()
            if batch is None:
                return
            try:
                with self._send_lock:
                    self.sock.sendall(b"".join(batch))
            except OSError as exc:
                log.debug("client %s: send failed (%s)", self.peer, exc)
                self.hub._count(dropped=len(batch) + self.outbox.close())
                self.abort()
                return
            self.hub._count(forwarded=len(batch))

    def _run_reader(self) -> None:
        try:
            self._reply(_HI)
            buf = bytearray()
            while True:
                data = self.sock.recv(_RECV_SIZE)
                if not data:
                    break
                self.hub._quickack(self.sock)
                if self.mode == "raw":
                    # the client has read its '< ok >' (python-can sends only after that)
                    self.outbox.release()
                buf += data
                if not all(self._handle(element) for element in _take_elements(buf)):
                    break
        except OSError as exc:
            log.debug("client %s: %s", self.peer, exc)
        except Exception:  # a bug here must not take the hub down; the client is dropped
            log.exception("client %s: unexpected error, closing it", self.peer)
        finally:
            self.hub._leave(self)
            dropped = self.outbox.close()
            self.abort()
            self.writer.join()
            with contextlib.suppress(OSError):
                self.sock.close()
            self.hub._session_ended(self, dropped)

    def _handle(self, element: str) -> bool:
        """Execute one command element; return False to close the connection."""
        fields = element[1:-1].split()
        cmd = fields[0] if fields else ""
        args = fields[1:]
        if cmd == "echo":
            self._reply(_ECHO)
        elif self.mode == "nobus":
            if cmd != "open" or len(args) != 1:
                self._reply(_ERR_UNKNOWN)
            elif not self.hub._channel_allowed(args[0]):
                log.info("client %s: refused channel %r", self.peer, args[0])
                self._reply(_ERR_OPEN)
                return False
            else:
                self.channel = args[0]
                self.mode = "bcm"
                self._reply(_OK)
        elif cmd == "send":
            parsed = parse_send(args)
            if parsed is None:
                log.debug("client %s: malformed %s", self.peer, element)
                self.hub._count(rejected=1)
            else:
                assert self.channel is not None
                self.hub._route(self, self.channel, format_frame(*parsed))
        elif cmd == "rawmode" and not args:
            if self.mode != "raw":
                self.outbox.hold(math.inf)
                self.mode = "raw"
                self.hub._join(self)
            self._reply(_OK)
            self.outbox.hold(time.monotonic() + self.hub.join_delay_s)
        elif cmd == "bcmmode" and not args:
            if self.mode == "raw":
                self.mode = "bcm"
                self.hub._leave(self)
                self.hub._count(dropped=self.outbox.clear())
            self._reply(_OK)
        else:
            log.debug("client %s: unknown command %s", self.peer, element)
            self._reply(_ERR_UNKNOWN)
        return True


class SocketcandHub:
    """A software CAN bus served over the socketcand protocol on a TCP port.

    Parameters
    ----------
    host : str, default "127.0.0.1"
        Address to listen on.
    port : int, default 0
        TCP port; 0 picks a free one (read it from :attr:`port` after :meth:`start`).
    channels : iterable of str, optional
        If given, only these channel names may be opened (others get
        ``< error could not open bus >`` and are disconnected, as socketcand does). Default: any name
        of 1..16 characters.
    queue_limit : int, default 100_000
        Frames queued per receiving client before further frames for it are dropped (and counted):
        a client that stops reading loses frames, like a full socket buffer, instead of stalling
        the bus.
    join_delay_s : float, default 0.05
        After a client's ``< rawmode >`` is answered, frames for it are held this long (or until it
        sends anything), so they cannot arrive glued to the ``< ok >`` it is reading; 0 disables.
        Held frames count against ``queue_limit``.
    quickack : bool, default True
        Set ``TCP_QUICKACK`` after each read (Linux), so clients that do not disable Nagle's
        algorithm (python-can without ``tcp_tune``) are not slowed down by delayed ACKs.

    Notes
    -----
    Threads: one acceptor plus a reader and a writer per client, all named
    ``THREAD_NAME_PREFIX-...`` and all joined by :meth:`close`, which also closes every socket.
    Use as a context manager (``with SocketcandHub() as hub: ...``) or call :meth:`start` and
    :meth:`close`.

    Examples
    --------
    >>> with SocketcandHub() as hub:                                 # doctest: +SKIP
    ...     a = can.Bus(interface="socketcand", host=hub.host, port=hub.port, channel="can0",
    ...                 ignore_config=True)
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        *,
        channels: Iterable[str] | None = None,
        queue_limit: int = 100_000,
        join_delay_s: float = 0.05,
        quickack: bool = True,
    ) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be 0..65535, got {port}")
        if queue_limit < 1:
            raise ValueError(f"queue_limit must be >= 1, got {queue_limit}")
        if not join_delay_s >= 0.0:
            raise ValueError(f"join_delay_s must be >= 0, got {join_delay_s}")
        self._requested = (host, port)
        self._allowed = None if channels is None else frozenset(channels)
        self.queue_limit = queue_limit
        self.join_delay_s = float(join_delay_s)
        self._quickack_on = quickack and hasattr(socket, "TCP_QUICKACK")
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._receivers: dict[str, list[_Session]] = {}
        self._sessions: set[_Session] = set()
        #: every session ever started, until close() has joined its threads (a session leaves _sessions
        #: when its client disconnects, while its threads are still finishing)
        self._started: list[_Session] = []
        # counters, guarded by self._lock (plain ints: this is on every frame's path)
        self._n_received = self._n_forwarded = self._n_dropped = self._n_rejected = 0
        self._n_injected = self._n_clients_total = 0
        self._lsock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._acceptor: threading.Thread | None = None
        self._address: tuple[str, int] | None = None
        self._closing = False

    # ----------------------------------------------------------------- lifecycle

    def start(self) -> SocketcandHub:
        """Bind, listen and start accepting clients.

        Returns
        -------
        SocketcandHub
            ``self``, so that ``hub = SocketcandHub().start()`` works.

        Raises
        ------
        OSError
            If the address cannot be bound (e.g. the port is in use).
        RuntimeError
            If the hub was already started or closed.
        """
        with self._lock:
            if self._closing or self._lsock is not None:
                raise RuntimeError("SocketcandHub.start() may be called once, before close()")
            lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                lsock.bind(self._requested)
                lsock.listen(64)
                lsock.setblocking(False)
                wake_r, wake_w = socket.socketpair()
            except BaseException:
                lsock.close()
                raise
            host, port = lsock.getsockname()[:2]
            self._lsock, self._wake_r, self._wake_w = lsock, wake_r, wake_w
            self._address = (host, port)
            self._acceptor = threading.Thread(
                target=self._run_acceptor, name=f"{THREAD_NAME_PREFIX}-accept-{port}", daemon=True
            )
            self._acceptor.start()
        log.info("socketcand hub listening on %s:%d", host, port)
        return self

    def close(self, timeout: float = 10.0) -> None:
        """Stop accepting, disconnect every client, join all threads and close all sockets.

        Idempotent; safe to call on a hub that was never started.

        Parameters
        ----------
        timeout : float, default 10.0
            Upper bound for joining the threads (they normally end within milliseconds; a thread
            still running after this is logged as an error).
        """
        with self._lock:
            if self._closing:
                return
            self._closing = True
            sessions = list(self._sessions)
            self._changed.notify_all()
        deadline = time.monotonic() + timeout
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                self._wake_w.send(b"x")
        if self._acceptor is not None:
            self._acceptor.join(max(0.0, deadline - time.monotonic()))
        for sock in (self._lsock, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        for session in sessions:
            session.abort()
        for session in sessions:
            session.reader.join(max(0.0, deadline - time.monotonic()))
        # a client that disconnected just before close() left the session set already, but its threads may
        # still be finishing: join every thread of this hub, not only those of the sessions seen above
        me = threading.current_thread()
        for t in self._threads():
            if t is not me:
                t.join(max(0.0, deadline - time.monotonic()))
        stuck = [t.name for t in self._threads() if t.is_alive()]
        if stuck:
            log.error("socketcand hub: threads still running after close(): %s", stuck)
        else:
            log.info("socketcand hub on %s closed: %s", self._address, self.stats())

    def __enter__(self) -> SocketcandHub:
        if self._lsock is None:
            self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _threads(self) -> list[threading.Thread]:
        """Every thread this hub started (for close() and tests)."""
        threads = [self._acceptor] if self._acceptor is not None else []
        with self._lock:
            sessions = list(self._sessions | set(self._started))
        for s in sessions:
            threads += [s.reader, s.writer]
        return threads

    # ----------------------------------------------------------------- queries

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` actually listened on.

        Raises
        ------
        RuntimeError
            Before :meth:`start`.
        """
        if self._address is None:
            raise RuntimeError("SocketcandHub not started")
        return self._address

    @property
    def host(self) -> str:
        """Host listened on (see :attr:`address`)."""
        return self.address[0]

    @property
    def port(self) -> int:
        """TCP port listened on, the real one when 0 was requested (see :attr:`address`)."""
        return self.address[1]

    @property
    def frames_forwarded(self) -> int:
        """Frames written to receiving clients so far (see :class:`HubStats`)."""
        with self._lock:
            return self._n_forwarded

    def stats(self) -> HubStats:
        """Return a consistent snapshot of the counters.

        Returns
        -------
        HubStats
            The counters now.
        """
        with self._lock:
            return HubStats(
                frames_received=self._n_received,
                frames_forwarded=self._n_forwarded,
                frames_dropped=self._n_dropped,
                frames_rejected=self._n_rejected,
                error_frames_injected=self._n_injected,
                clients_connected=len(self._sessions),
                clients_total=self._n_clients_total,
            )

    def receivers(self, channel: str) -> int:
        """Number of clients in raw mode on *channel* (those that receive its frames).

        Parameters
        ----------
        channel : str
            Channel name as opened by the clients.

        Returns
        -------
        int
            The count now.
        """
        with self._lock:
            return len(self._receivers.get(channel, ()))

    def wait_for_receivers(self, channel: str, count: int, timeout: float | None = None) -> bool:
        """Block until at least *count* clients receive on *channel*.

        Frames are only delivered to clients that have joined, as on a real bus, so a sender that must
        not lose its first frames waits for its peers with this.

        Parameters
        ----------
        channel : str
            Channel name.
        count : int
            Receivers to wait for.
        timeout : float, optional
            Seconds; None waits indefinitely (or until :meth:`close`).

        Returns
        -------
        bool
            True when reached, False on timeout or when the hub is closing.
        """
        with self._changed:
            ok = self._changed.wait_for(
                lambda: self._closing or len(self._receivers.get(channel, ())) >= count, timeout
            )
            return bool(ok) and not self._closing

    def inject_error_frame(self, channel: str, error_class: int) -> int:
        """Send an error frame to every receiver on *channel* (fault injection).

        python-can's socketcand client turns it into a :class:`can.Message` with
        ``is_error_frame=True`` and ``arbitration_id=error_class``.

        Parameters
        ----------
        channel : str
            Channel name.
        error_class : int
            ``CAN_ERR_*`` class bits, 0..0x1FFFFFFF (e.g. 0x40 bus-off, 0x04 controller problem).

        Returns
        -------
        int
            Number of receivers it was queued for.
        """
        if not 0 <= error_class <= _EXT_MAX:
            raise ValueError(f"error_class must be 0..0x1FFFFFFF, got {error_class:#x}")
        return self._route(None, channel, format_error_frame(error_class), error=True)

    # ----------------------------------------------------------------- internals

    def _quickack(self, sock: socket.socket) -> None:
        if self._quickack_on:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)

    def _channel_allowed(self, name: str) -> bool:
        if not 0 < len(name) <= MAX_CHANNEL_NAME:
            return False
        return self._allowed is None or name in self._allowed

    def _count(self, *, forwarded: int = 0, dropped: int = 0, rejected: int = 0) -> None:
        with self._lock:
            self._n_forwarded += forwarded
            self._n_dropped += dropped
            self._n_rejected += rejected

    def _route(self, sender: _Session | None, channel: str, element: bytes, error: bool = False) -> int:
        """Queue *element* for every receiver on *channel* except *sender*; return how many."""
        with self._lock:
            queued = dropped = 0
            for receiver in self._receivers.get(channel, ()):
                if receiver is sender:
                    continue
                if receiver.outbox.push(element):
                    queued += 1
                else:
                    dropped += 1
            self._n_dropped += dropped
            if not error:
                self._n_received += 1
            elif queued:
                self._n_injected += 1
            return queued

    def _join(self, session: _Session) -> None:
        assert session.channel is not None
        with self._lock:
            self._receivers.setdefault(session.channel, []).append(session)
            self._changed.notify_all()

    def _leave(self, session: _Session) -> None:
        with self._lock:
            members = self._receivers.get(session.channel or "", [])
            if session in members:
                members.remove(session)
                if not members:
                    del self._receivers[session.channel or ""]
                self._changed.notify_all()

    def _session_ended(self, session: _Session, dropped: int) -> None:
        with self._lock:
            self._sessions.discard(session)
            self._n_dropped += dropped
        log.debug("client %s disconnected", session.peer)

    def _run_acceptor(self) -> None:
        assert self._lsock is not None and self._wake_r is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._lsock, selectors.EVENT_READ)
            sel.register(self._wake_r, selectors.EVENT_READ)
            while True:
                for key, _ in sel.select():
                    if key.fileobj is self._wake_r:
                        return
                    try:
                        conn, addr = self._lsock.accept()
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError as exc:  # e.g. EMFILE: back off instead of spinning
                        log.error("socketcand hub: accept failed: %s", exc)
                        time.sleep(0.1)
                        continue
                    self._start_session(conn, f"{addr[0]}:{addr[1]}")

    def _start_session(self, conn: socket.socket, peer: str) -> None:
        conn.setblocking(True)
        with contextlib.suppress(OSError):
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            if self._closing:
                conn.close()
                return
            session = _Session(self, conn, peer)
            self._sessions.add(session)
            self._started = [x for x in self._started if x.reader.is_alive() or x.writer.is_alive()]
            self._started.append(session)
            self._n_clients_total += 1
            session.start()
        log.debug("client %s connected", peer)


# --------------------------------------------------------------------- command line


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m hil.socketcand_hub",
        description="socketcand-protocol hub: a software CAN bus for python-can's socketcand clients.",
    )
    parser.add_argument("--host", default=DEFAULT_HOST, help="address to listen on (default %(default)s)")
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help="TCP port, 0 = any free one (default %(default)s)"
    )
    parser.add_argument(
        "--channel",
        action="append",
        dest="channels",
        metavar="NAME",
        help="allow only this channel name (repeatable; default: any)",
    )
    parser.add_argument("--queue-limit", type=int, default=100_000, help="frames queued per client")
    parser.add_argument("--join-delay", type=float, default=0.05, help="seconds, see SocketcandHub")
    parser.add_argument(
        "--stats-interval", type=float, default=0.0, help="print counters every S seconds (0 = only at exit)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log every client")
    parser.add_argument("--sched-fifo", type=int, default=0, metavar="PRIO",
                        help="run the hub's threads under SCHED_FIFO at this priority (0: no; a realtime HIL's bus "
                             "must not stall while the loop runs; ignored where not permitted)")
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be 0..65535, got {args.port}")
    if args.queue_limit < 1:
        parser.error("--queue-limit must be >= 1")
    if not args.join_delay >= 0.0 or not args.stats_interval >= 0.0:
        parser.error("--join-delay and --stats-interval must be >= 0")
    return args


def _format_stats(stats: HubStats) -> str:
    return " ".join(f"{k}={v}" for k, v in dataclasses.asdict(stats).items())


def main(argv: Sequence[str] | None = None) -> int:
    """Run a hub until SIGINT or SIGTERM.

    Prints ``socketcand hub listening on HOST:PORT`` once listening (a parent process that asked for
    port 0 reads the port from it) and a line of counters at exit.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        0 after a signal, 1 if the port cannot be listened on, 2 for bad arguments (via argparse).
    """
    args = _parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if args.sched_fifo > 0:  # before any thread starts: they inherit it
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.sched_fifo))
    hub = SocketcandHub(
        args.host,
        args.port,
        channels=args.channels,
        queue_limit=args.queue_limit,
        join_delay_s=args.join_delay,
    )
    try:
        try:
            hub.start()
        except OSError as exc:
            print(f"error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 1
        print(f"socketcand hub listening on {hub.host}:{hub.port}", flush=True)
        interval = args.stats_interval or None
        while not stop.wait(interval):
            print(f"socketcand hub stats: {_format_stats(hub.stats())}", flush=True)
    finally:
        hub.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"socketcand hub stopped: {_format_stats(hub.stats())}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
