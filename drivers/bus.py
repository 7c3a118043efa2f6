"""Open a python-can bus from config, with an actionable message for the usual wiring mistakes.

* ``socketcan``: the robot's ``can0``, or a kernel ``vcan0`` in HIL.
* ``virtual``: python-can's in-process bus (every bus opened on the same channel name sees the others).
* ``socketcand``: python-can's socketcand client, for a hub on ``host:port`` (controller and plant in separate
  processes); ``channel`` is the interface name on the hub's side.

* any other python-can interface (``pcan``, ``slcan``, ``kvaser``, ``gs_usb``…): :data:`INTERFACES` is python-can's
  own list of names; a missing driver or library is a :class:`BusOpenError` saying what to install.
* ``from-can-config`` (:data:`FROM_CAN_CONFIG`): interface, channel, bitrate… from python-can's own configuration
  (``~/can.conf``, ``/etc/can.conf``, ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``/``CAN_CONFIG``), opted into
  explicitly. Every other bus is opened with ``ignore_config=True``, so a host's can.conf cannot leak in.
"""

from __future__ import annotations

import difflib
import errno
import socket
from pathlib import Path
from typing import Any

import can

#: The socketcand daemon's default TCP port.
SOCKETCAND_DEFAULT_PORT = 29536
_IFF_UP = 0x1

_VCAN_SETUP = "sudo modprobe vcan && sudo ip link add dev {ch} type vcan && sudo ip link set up {ch}"
_CAN_SETUP = "sudo ip link set {ch} up type can bitrate 1000000"


#: every interface name python-can knows (its BACKENDS table, plug-ins included): the one list of valid names
INTERFACES: tuple[str, ...] = tuple(sorted(can.interfaces.VALID_INTERFACES))
#: ``bus.interface`` value that opts in to python-can's own configuration (can.conf, CAN_* environment variables)
FROM_CAN_CONFIG = "from-can-config"
#: the values ``bus.interface`` accepts
BUS_INTERFACES: tuple[str, ...] = (*INTERFACES, FROM_CAN_CONFIG)

_SOCKETCAN_TOO = "; on Linux the adapter is also a SocketCAN device (interface socketcan, channel can0)"
#: what to install when an interface's driver or library is missing (python-can's docs, "Hardware Interfaces")
INSTALL_HINTS: dict[str, str] = {
    "pcan": "install PEAK's PCAN-Basic library (libpcanbasic; `pip install 'python-can[pcan]'` adds uptime for "
            "epoch timestamps)" + _SOCKETCAN_TOO + " through the kernel's peak_usb driver",
    "kvaser": "install Kvaser's CANlib (linuxcan driver + libcanlib.so on Linux, CANlib SDK on Windows)"
              + _SOCKETCAN_TOO + " through the kernel's kvaser_usb driver",
    "gs_usb": "`pip install 'python-can[gs-usb]'` (gs_usb, pyusb) and libusb" + _SOCKETCAN_TOO
              + " through the kernel's gs_usb driver (candleLight, CANable with candlelight firmware)",
    "slcan": "`pip install 'python-can[serial]'` (pyserial); channel is the serial port, e.g. /dev/ttyACM0@115200",
    "serial": "`pip install 'python-can[serial]'` (pyserial)",
    "robotell": "`pip install 'python-can[serial]'` (pyserial)",
    "seeedstudio": "`pip install 'python-can[seeedstudio]'` (pyserial)",
    "neovi": "`pip install 'python-can[neovi]'` (python-ics) and Intrepid's libicsneo",
    "cantact": "`pip install 'python-can[cantact]'`",
    "canalystii": "`pip install 'python-can[canalystii]'`",
    "nixnet": "NI-XNET (Windows) and `pip install 'python-can[nixnet]'`",
    "udp_multicast": "`pip install 'python-can[multicast]'` (msgpack)",
    "vector": "Vector's XL Driver Library (Windows only)",
    "ixxat": "IXXAT's VCI driver (Windows) or ECI (Linux)",
    "usb2can": "8devices' usb2can library (Windows)" + _SOCKETCAN_TOO + " through the kernel's usb_8dev driver",
    "systec": "SYS TEC's USB-CANmodul driver (Windows)",
    "etas": "ETAS's BOA / ECI (Windows)",
    "nican": "National Instruments' NI-CAN (Windows)",
    "iscan": "the isCAN library (Windows)",
    "neousys": "Neousys' WDT_DIO library (Windows)",
}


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


def install_hint(interface: str) -> str:
    """What to install for ``interface`` (python-can's docs are the reference for every name)."""
    hint = INSTALL_HINTS.get(interface, "")
    docs = f"https://python-can.readthedocs.io/en/stable/interfaces/{interface}.html"
    return f"{hint} (python-can's page: {docs})" if hint else f"see python-can's page {docs}"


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
        ``socketcan``, ``virtual``, ``socketcand``, any other name in :data:`INTERFACES`, or
        :data:`FROM_CAN_CONFIG` (then python-can's configuration gives interface, channel and the rest).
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
    if interface == FROM_CAN_CONFIG:
        resolved = resolve_can_config()  # python-can's config wins; our bitrate only where it names none
        return open_bus(resolved.pop("interface"), resolved.pop("channel"), resolved.pop("bitrate", bitrate),
                        **{**resolved, **kw})
    if interface == "socketcan":
        return _open_socketcan(channel, kw)
    if interface == "virtual":
        return _open_virtual(channel, kw)
    if interface == "socketcand":
        return _open_socketcand(channel, kw)
    if interface not in can.interfaces.VALID_INTERFACES:
        near = difflib.get_close_matches(interface, INTERFACES, n=1)
        raise BusOpenError(
            f"unknown CAN interface {interface!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
            + f": python-can knows {', '.join(INTERFACES)}; or {FROM_CAN_CONFIG} (python-can's can.conf / CAN_* "
            "environment variables)"
        )
    if bitrate is not None:
        kw["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, ignore_config=True, **kw)
    except Exception as e:  # a third-party driver raises anything: OSError, ImportError, NameError (kvaser)…
        missing = isinstance(e, (can.CanInterfaceNotImplementedError, ImportError, NameError)) or (
            isinstance(e, OSError) and "librar" in str(e).lower())
        what = f"the {interface} driver or library is missing: {install_hint(interface)}" if missing else \
            f"check the adapter is plugged in and the channel name; {install_hint(interface)}"
        raise BusOpenError(f"cannot open {interface} channel {channel!r} ({type(e).__name__}: {e}): {what}") from e


def resolve_can_config(context: str | None = None) -> dict[str, Any]:
    """python-can's own configuration of the bus (``can.util.load_config``), for ``bus.interface: from-can-config``.

    Sources, first wins: ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` (JSON) environment
    variables, then the ``[default]`` section (or ``context``) of ``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
    ``~/.canrc``.

    Raises
    ------
    BusOpenError
        The configuration names no interface, or one python-can does not know.
    """
    files = ", ".join(can.util.CONFIG_FILES)
    try:
        return dict(can.util.load_config(context=context))
    except can.CanInterfaceNotImplementedError as e:
        named = (can.rc.get("interface") or can.util.load_environment_config(context).get("interface")
                 or can.util.load_environment_config().get("interface")
                 or can.util.load_file_config(section=context or "default").get("interface"))
        if not named:
            raise BusOpenError(
                f"bus.interface is {FROM_CAN_CONFIG}, but python-can's configuration names no interface: set "
                f"CAN_INTERFACE and CAN_CHANNEL, or write a [default] section (interface = …, channel = …) to one "
                f"of {files}") from e
        raise BusOpenError(f"bus.interface is {FROM_CAN_CONFIG}, but python-can's configuration names interface "
                           f"{named!r}, which python-can does not know: use one of {', '.join(INTERFACES)}") from e
    except (ValueError, TypeError) as e:  # CAN_CONFIG not JSON, a bad port…
        raise BusOpenError(f"bus.interface is {FROM_CAN_CONFIG}, but python-can's configuration is invalid: {e}") from e
