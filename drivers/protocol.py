"""One small interface for motor-driver protocols, and the registry that names them.

Modelled on python-can: :class:`MotorProtocol` is the ``BusABC`` of motor drivers (a protocol implements a
few hooks, the motor group does the rest), and :data:`PROTOCOLS` is its ``BACKENDS``: adding a protocol is
one module in ``drivers/`` and one line here. Nothing outside this module branches on a protocol's name.

Units at this interface are the motor's own (N·m, rad, rad/s at the motor shaft); gear ratio and direction
are applied by :class:`~drivers.motor_group.MotorGroup`.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import can

from drivers.registry import PROTOCOLS as _REGISTRY
from drivers.wheel import WheelConfig, WheelFeedback

# --------------------------------------------------------------------------------------------------
# decode() results: >= 0 is the wheel index of an accepted frame, < 0 a reason for rejecting it
# --------------------------------------------------------------------------------------------------

#: An id this protocol does not decode (another device's frame, a command echoed by a second host).
REJECT_UNKNOWN_ID = -1
#: A feedback frame of this protocol from a node id that is not configured (wiring or id mistake).
REJECT_NODE = -2
#: The DLC (or payload length) differs from the protocol's.
REJECT_DLC = -3
#: A field is out of its range or a float is NaN/Inf.
REJECT_VALUE = -4
#: Extended-id, remote, error or CAN FD frame where the protocol uses classical standard data frames.
REJECT_FRAME_TYPE = -5

#: Human-readable reason per reject code, indexed by ``-code``.
REJECT_REASONS: tuple[str, ...] = (
    "",
    "unknown id",
    "unconfigured node id",
    "wrong DLC",
    "value out of range or not finite",
    "wrong frame type",
)


class ProtocolConfigError(ValueError):
    """A protocol was asked for by a wrong name or configured with wheels it cannot drive."""


# --------------------------------------------------------------------------------------------------
# Bring-up steps and probing: what a protocol declares, what drivers.bringup / drivers.probe run
# --------------------------------------------------------------------------------------------------


class Since:
    """Per-wheel feedback counters at the start of a bring-up step: "a frame received after the request"."""

    __slots__ = ("motion_count", "status_count")

    def __init__(self, fb: WheelFeedback) -> None:
        self.status_count = fb.status_count.copy()
        self.motion_count = fb.motion_count.copy()

    def status(self, fb: WheelFeedback, i: int) -> bool:
        """Wheel ``i`` sent a status frame (ODrive heartbeat) since the step began."""
        return bool(fb.status_count[i] > self.status_count[i])

    def motion(self, fb: WheelFeedback, i: int) -> bool:
        """Wheel ``i`` sent motion feedback since the step began."""
        return bool(fb.motion_count[i] > self.motion_count[i])


@dataclass(frozen=True)
class Step:
    """One step of a protocol's bring-up: frames to send to each wheel, then what each wheel must report.

    Attributes
    ----------
    name : str
        What the step does, for messages ("clear errors", "closed loop").
    done : callable (fb, i, since) -> bool
        Wheel ``i`` has completed the step (``since``: counters at the step's start).
    problem : callable (fb, i, since) -> str
        Why wheel ``i`` has not, and what to check (the runner prefixes "wheel i (node n): ").
    frames : callable (i) -> list of can.Message, or None
        Frames for wheel ``i`` when the step begins, resent to the wheels not yet done every ``retry_s``.
    arms : bool
        The frames may enable a power stage: from this step on, the stop sequence is owed.
    wall_clock : bool
        The step waits on the wall clock (drives appearing on the bus: power-up, a plant process starting),
        not on the drives' clock (their state changes).
    retry_s : float
        Resend interval [s] (a frame lost on the bus, a drive that was still booting).
    """

    name: str
    done: Callable[[WheelFeedback, int, Since], bool]
    problem: Callable[[WheelFeedback, int, Since], str]
    frames: Callable[[int], list[can.Message]] | None = None
    arms: bool = False
    wall_clock: bool = False
    retry_s: float = 0.5


@dataclass(frozen=True)
class ProbeFrame:
    """What one frame of a protocol says about its node, for ``omr probe`` (any node id, configured or not)."""

    node_id: int
    #: frame kind: "heartbeat", "encoder", "feedback"…
    kind: str
    #: one line of what it reports (state, errors, speed…)
    summary: str
    #: the error word it reports (0 = none), None if the frame carries none
    error: int | None = None


# --------------------------------------------------------------------------------------------------
# Bus load
# --------------------------------------------------------------------------------------------------


def frame_bits(dlc: int, extended: bool = False, worst_case: bool = True) -> int:
    """Bits on the wire of one classical CAN data frame, including the 3-bit interframe space.

    Parameters
    ----------
    dlc : int
        Data bytes, 0..8.
    extended : bool
        29-bit identifier.
    worst_case : bool
        Add the worst-case stuff bits, ⌊(g + 8·dlc − 1) / 4⌋ with g = 34 (standard) or 54 (extended) bits
        exposed to stuffing (Davis et al., "CAN schedulability analysis: refuted, revisited and revised",
        2007). Without stuffing an 8-byte standard frame is 111 bits, with worst-case stuffing 135.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"a classical CAN frame carries 0..8 bytes, got dlc={dlc}")
    overhead, stuffed = (67, 54) if extended else (47, 34)
    bits = overhead + 8 * dlc
    if worst_case:
        bits += (stuffed + 8 * dlc - 1) // 4
    return bits


def bus_load(bits_per_cycle: int, rate_hz: float, bitrate: float) -> float:
    """Fraction of the bus used by ``bits_per_cycle`` repeated at ``rate_hz`` on a ``bitrate`` bit/s bus."""
    if bitrate <= 0.0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate}")
    return bits_per_cycle * rate_hz / bitrate


# --------------------------------------------------------------------------------------------------
# The interface
# --------------------------------------------------------------------------------------------------


class MotorProtocol(ABC):
    """Encode wheel-drive torques into frames, decode feedback frames, name the frames to expect.

    Lifecycle: construct (protocol options), :meth:`configure` once with the wheels (allocates the
    messages and lookup tables), then per cycle :meth:`torque_messages` and :meth:`decode`, which allocate
    nothing of their own and never raise on bus input.

    Limits are not the codec's business: the torque a robot may apply is enforced once, by the safety
    supervisor (:meth:`firmware_py.safety.SafetySupervisor.clamp`). A codec only keeps a command encodable
    (a non-finite value becomes zero, a value is kept inside what the frame's field can carry).

    Parameters
    ----------
    realtime_stamps : bool
        Every protocol takes this option: True when the frames' bus timestamps are the times the drives sent
        them (a real bus, a realtime HIL), False when they are not (a lockstep simulation across processes,
        whose frames carry wall time while the drives' clock is simulated). A protocol may use the timestamps
        only when it is True.
    """

    #: Registry name, as in :data:`PROTOCOLS` and the config's ``protocol:`` key.
    name: ClassVar[str] = ""
    #: a torque (current) command may move the motor whatever state the drive is in (no power stage to enable
    #: first): the stop sequence is owed from the first command sent
    commands_arm: ClassVar[bool] = True
    #: The node ids (bus addresses) the protocol can address; config validation reads it from here.
    node_ids: ClassVar[range] = range(0)
    #: What the protocol calls a node id, for messages (``ESC id``…).
    node_id_name: ClassVar[str] = "node id"

    def __init__(self, realtime_stamps: bool = True) -> None:
        self._wheels: tuple[WheelConfig, ...] = ()
        self.realtime_stamps = bool(realtime_stamps)

    # ---- configuration ---------------------------------------------------------------------------

    def configure(self, wheels: Sequence[WheelConfig]) -> None:
        """Set the drives (one per wheel, in wheel order) and preallocate everything the cycle uses.

        Raises
        ------
        ProtocolConfigError
            No wheels, duplicate node ids, or node ids / parameters the protocol cannot address.
        """
        wheels = tuple(wheels)
        if not wheels:
            raise ProtocolConfigError(f"{self.name}: at least one wheel is needed")
        ids = [w.node_id for w in wheels]
        if len(set(ids)) != len(ids):
            raise ProtocolConfigError(f"{self.name}: node ids must be distinct, got {ids}")
        for n in ids:
            problem = self.node_id_problem(n)
            if problem:
                raise ProtocolConfigError(f"{self.name}: {problem}")
        self._configure(wheels)
        self._wheels = wheels

    @classmethod
    def node_id_problem(cls, node_id: int) -> str | None:
        """Why ``node_id`` cannot be addressed by this protocol, or None if it can."""
        r = cls.node_ids
        if node_id in r:
            return None
        return f"{cls.node_id_name} {node_id} cannot be addressed ({cls.node_id_name}s are {r.start}..{r.stop - 1})"

    @abstractmethod
    def _configure(self, wheels: tuple[WheelConfig, ...]) -> None:
        """Validate protocol-specific limits of ``wheels`` and preallocate messages and tables."""

    @property
    def wheels(self) -> tuple[WheelConfig, ...]:
        """The configured drives, in wheel order (empty before :meth:`configure`)."""
        return self._wheels

    @property
    def n_wheels(self) -> int:
        return len(self._wheels)

    def reset(self) -> None:  # noqa: B027 - optional hook, most protocols keep no decoding state
        """Forget decoding state carried between frames (e.g. multi-turn angle unwrapping)."""

    # ---- the cycle -------------------------------------------------------------------------------

    @abstractmethod
    def torque_messages(self, torques_motor_Nm: Sequence[float]) -> list[can.Message]:
        """Frames commanding ``torques_motor_Nm`` (motor shaft, wheel order).

        Returns the same preallocated list of the same :class:`can.Message` objects on every call, their
        data rewritten in place; valid until the next call. A non-finite torque is sent as zero.
        """

    @abstractmethod
    def decode(self, msg: can.Message, out: WheelFeedback) -> int:
        """Decode one received frame into ``out`` (motor-side fields, ``stamp``, ``fresh``, status).

        Returns
        -------
        int
            The wheel index (>= 0) whose record was updated, or a negative ``REJECT_*`` code. Never raises,
            whatever the id, DLC or payload.
        """

    def compiled_codec(self) -> tuple[object, ...] | None:
        """This protocol's tables and state for the compiled cycle (``drivers/_codec.c``), or None: Python only.

        The tuple holds the protocol's own objects (its lookup dicts, its state lists, its torque frames): the
        compiled decode works on the same state as :meth:`decode`, so the protocol must update those lists in
        place (:meth:`reset` included) and rebind them only in :meth:`_configure`. Its layout is the C's.
        """
        return None

    # ---- set-up, shutdown, bookkeeping ------------------------------------------------------------

    @abstractmethod
    def startup_messages(self) -> list[can.Message]:
        """Frames that bring every drive from power-on to accepting torque commands."""

    @abstractmethod
    def stop_messages(self) -> list[can.Message]:
        """Frames that zero the torque and, where the driver has one, disable the power stage."""

    @abstractmethod
    def feedback_ids(self) -> tuple[int, ...]:
        """Standard arbitration ids the drives send (for kernel filters)."""

    @abstractmethod
    def cycle_frames(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """DLCs of the frames sent and of the feedback frames expected per control cycle."""

    def wheel_ready(self, fb: WheelFeedback, i: int) -> bool:
        """True if wheel ``i`` reports that it applies torque commands (default: it has sent feedback)."""
        return bool(fb.motion_count[i] > 0)

    def bring_up_steps(self) -> list[Step]:
        """The bring-up, from power-on to accepting torque commands (default: every wheel's motion feedback).

        Run by :class:`drivers.bringup.BringUp`, which also keeps every drive fed with zero-torque commands at
        the control rate from its first step to the loop's first cycle.
        """
        self._require_configured()
        return [
            Step(
                "presence",
                done=lambda fb, i, since: bool(fb.motion_count[i] > 0),
                problem=lambda fb, i, since: "no feedback frame (powered? CAN wired and terminated? node id?)",
                wall_clock=True,
            )
        ]

    def node_of(self, msg: can.Message) -> int | None:
        """Node id of a frame this protocol's drives send, whether configured or not (None: not such a frame)."""
        probe = self.probe_frame(msg)
        return None if probe is None else probe.node_id

    def probe_frame(self, msg: can.Message) -> ProbeFrame | None:
        """What ``msg`` says about its node if it is a frame this protocol's drives send (any node id)."""
        return None
    def decode_command(self, msg: can.Message, out_motor_Nm: list[float]) -> int:
        """Read a torque command frame as the drives would (offline: ``omr replay`` of a CAN log).

        Writes the commanded motor torque [N·m] of every configured wheel the frame carries into
        ``out_motor_Nm`` (wheel order) and returns the bit mask of the wheels it wrote (bit i: wheel i; > 0), or a
        negative ``REJECT_*`` code for a frame that is not one of this protocol's torque commands. Default: no
        command decoding (REJECT_UNKNOWN_ID).
        """
        return REJECT_UNKNOWN_ID

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can filter list matching exactly :meth:`feedback_ids` (standard frames)."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.feedback_ids()]

    def cycle_bits(self, worst_case: bool = True) -> int:
        """Bits on the bus per control cycle (commands + feedback), from :meth:`cycle_frames`."""
        tx, rx = self.cycle_frames()
        return sum(frame_bits(d, worst_case=worst_case) for d in tx + rx)

    def _require_configured(self) -> None:
        if not self._wheels:
            raise RuntimeError(f"{self.name}: call configure(wheels) first")


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------

#: Protocol name -> (module, class), as python-can's ``BACKENDS`` (declared in :mod:`drivers.registry`).
PROTOCOLS = _REGISTRY


def protocol_class(name: str) -> type[MotorProtocol]:
    """The :class:`MotorProtocol` subclass registered as ``name``.

    Raises
    ------
    ProtocolConfigError
        ``name`` is not in :data:`PROTOCOLS`.
    """
    try:
        module_name, class_name = PROTOCOLS[name]
    except (KeyError, TypeError):
        raise ProtocolConfigError(
            f"unknown motor protocol {name!r}; choose one of: {', '.join(sorted(PROTOCOLS))}"
        ) from None
    cls = getattr(importlib.import_module(module_name), class_name)
    assert issubclass(cls, MotorProtocol)
    return cls


def get_protocol(name: str, **options: object) -> MotorProtocol:
    """A new, not yet configured protocol ``name`` built with its ``options`` (see each class)."""
    return protocol_class(name)(**options)
