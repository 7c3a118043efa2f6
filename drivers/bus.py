"""Open a python-can bus from config, with an actionable message for the usual wiring mistakes.

* ``socketcan``: the robot's ``can0``, or a kernel ``vcan0`` in HIL.
* ``virtual``: python-can's in-process bus (every bus opened on the same channel name sees the others).
* ``socketcand``: python-can's socketcand client, for a hub on ``host:port`` (controller and plant in separate
  processes); ``channel`` is the interface name on the hub's side.

Other python-can interface names (``slcan``, ``gs_usb``, ``pcan``…) are passed through unchanged.
Buses are always opened with ``ignore_config=True`` so that a host's ``can.conf`` cannot leak in.
"""

from __future__ import annotations

import errno
import logging
import socket
from pathlib import Path
from typing import Any

import can

# python-can's socketcand client warns on every TCP read that splits a frame ("Got incomplete message"):
# normal on a stream socket, and noise on a user's console.
logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

#: The socketcand daemon's default TCP port.
SOCKETCAND_DEFAULT_PORT = 29536
_IFF_UP = 0x1

_VCAN_SETUP = "sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}"
_CAN_SETUP = "sudo ip link set {ch} up type can bitrate 1000000"


class BusOpenError(RuntimeError):
    """The bus could not be opened; the message says why and what to do.

    ``kind`` classifies the cause (``no_socketcan``, ``no_device``, ``down``, ``permission``, ``unreachable``,
    ``other``) so that a caller can replace the generic advice with one that fits its context (``omr run`` has
    no ``--bus`` option); ``problem`` is the cause alone, without advice.
    """

    def __init__(self, message: str, kind: str = "other", problem: str | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.problem = problem or message


def _is_virtual_can_name(channel: str) -> bool:
    return channel.startswith("vcan")


def _setup_hint(channel: str) -> str:
    return (_VCAN_SETUP if _is_virtual_can_name(channel) else _CAN_SETUP).format(ch=channel)


def _check_link(channel: str, sysfs: Path = Path("/sys/class/net")) -> None:
    """Raise BusOpenError if ``channel`` is known to sysfs but administratively down."""
    flags_file = sysfs / channel / "flags"
    try:
        flags = int(flags_file.read_text().strip(), 16)
    except (OSError, ValueError):
        return  # not visible here (other namespace, no sysfs): let the bind tell
    if not flags & _IFF_UP:
        raise BusOpenError(f"{channel} exists but is down: run `sudo ip link set up {channel}`")


def _open_socketcan(channel: str, kw: dict[str, Any]) -> can.BusABC:
    if not channel:
        raise BusOpenError("socketcan needs a channel (the interface name, e.g. can0 or vcan0)")
    try:
        bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True, **kw)
    except OSError as e:
        code = e.errno
        if code == errno.EAFNOSUPPORT:
            problem = "this kernel has no SocketCAN (socket(AF_CAN) failed with errno 97, EAFNOSUPPORT)"
            raise BusOpenError(
                f"{problem}: a kernel with CAN support is needed (CONFIG_CAN); without one, HIL runs use the "
                "virtual or socketcand bus, or ../shared/tools/vcan-uml/vcan-uml-run (a kernel with vcan0)",
                kind="no_socketcan", problem=problem,
            ) from e
        if code == errno.ENODEV:
            raise BusOpenError(f"{channel} not found: run `{_setup_hint(channel)}`", kind="no_device") from e
        if code == errno.ENETDOWN:
            raise BusOpenError(f"{channel} is down: run `sudo ip link set up {channel}`", kind="down") from e
        if code in (errno.EPERM, errno.EACCES):
            raise BusOpenError(f"no permission to open {channel}: {e.strerror}", kind="permission") from e
        raise BusOpenError(f"cannot open socketcan channel {channel}: {e}") from e
    try:
        _check_link(channel)
    except BusOpenError:
        bus.shutdown()
        raise
    return bus


def _open_virtual(channel: str, kw: dict[str, Any]) -> can.BusABC:
    if kw.get("rx_queue_size"):
        raise BusOpenError(
            "do not set rx_queue_size on the virtual bus: a full receive queue makes every sender's send() "
            "raise or block (leave it unset: unbounded)"
        )
    return can.Bus(interface="virtual", channel=channel or "omni-dsc", ignore_config=True, **kw)


def _probe_tcp(host: str, port: int, timeout_s: float) -> None:
    """Fail fast if nothing listens on host:port (python-can would retry for 10 s, then time out)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as e:
        raise BusOpenError(
            f"socketcand hub not reachable at {host}:{port} ({e.strerror or e}): start it first "
            f"(`python -m hil.socketcand_hub --port {port}`), or check host and port"
        ) from e


def _open_socketcand(channel: str, kw: dict[str, Any]) -> can.BusABC:
    host = kw.pop("host", "127.0.0.1")
    port = int(kw.pop("port", SOCKETCAND_DEFAULT_PORT))
    connect_timeout_s = float(kw.pop("connect_timeout_s", 2.0))
    if not channel:
        raise BusOpenError("socketcand needs a channel: the CAN interface name on the hub's side (e.g. vcan0)")
    _probe_tcp(host, port, connect_timeout_s)
    try:
        return can.Bus(interface="socketcand", channel=channel, host=host, port=port, ignore_config=True, **kw)
    except TimeoutError as e:
        raise BusOpenError(f"socketcand hub at {host}:{port} stopped answering while connecting: {e}") from e
    except can.CanError as e:
        raise BusOpenError(
            f"socketcand hub at {host}:{port} refused channel {channel!r} ({e}): "
            "check the channel name against the interfaces the hub serves"
        ) from e
    except OSError as e:
        raise BusOpenError(f"socketcand hub at {host}:{port}: connection failed ({e})") from e


def open_bus(interface: str, channel: str, bitrate: int | None = None, **kw: Any) -> can.BusABC:
    """Open a python-can bus (a context manager: ``with open_bus(...) as bus:``).

    Parameters
    ----------
    interface : str
        ``socketcan``, ``virtual``, ``socketcand`` or another python-can interface name.
    channel : str
        ``can0`` / ``vcan0`` (socketcan), any name (virtual: buses on the same name are connected), the
        hub-side interface name (socketcand).
    bitrate : int or None
        Bit/s. Passed to interfaces that set it themselves. A socketcan link's bitrate belongs to the link
        (``sudo ip link set can0 up type can bitrate 1000000``) and virtual/socketcand have none, so it is not
        passed to those three.
    **kw
        Passed to python-can (e.g. ``receive_own_messages``, ``preserve_timestamps`` for virtual). For
        socketcand: ``host`` (default 127.0.0.1), ``port`` (default 29536), ``connect_timeout_s`` (2.0).

    Raises
    ------
    BusOpenError
        With a message naming the problem and the fix (no such interface, no SocketCAN in this kernel,
        link down, hub not reachable, unknown interface name).
    """
    if bitrate is not None and not (isinstance(bitrate, int) and bitrate > 0):
        raise BusOpenError(f"bitrate must be a positive integer [bit/s], got {bitrate!r}")
    kw = dict(kw)
    if interface == "socketcan":
        return _open_socketcan(channel, kw)
    if interface == "virtual":
        return _open_virtual(channel, kw)
    if interface == "socketcand":
        return _open_socketcand(channel, kw)
    if interface not in can.interfaces.VALID_INTERFACES:
        raise BusOpenError(
            f"unknown CAN interface {interface!r}: use socketcan (robot, vcan0), virtual (in-process) or "
            "socketcand (hub on TCP)"
        )
    if bitrate is not None:
        kw["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kw)
    except (can.CanError, OSError, ImportError, ValueError) as e:
        raise BusOpenError(f"cannot open {interface} channel {channel!r}: {e}") from e
