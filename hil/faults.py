"""Fault injection for the HIL plant (``--faults FILE`` on ``omr hil`` and ``omr plant``; issue #4).

A real bus drops frames, goes silent, delivers garbage and reports driver errors. :class:`FaultInjector`
reproduces that on the plant's side of the bus, deterministically for a given seed:

* on every frame the motor-driver emulator sends (plant → controller: feedback, heartbeat) it decides, in
  this order: bus silence (all frames, from t), one wheel's node silent (from t), random loss and bursts of
  consecutive losses, latency (+ jitter), and malformed frames mixed in or replacing the real one (wrong DLC,
  NaN/Inf float patterns, unknown ids, a frame from a node id that is not configured);
* time-triggered events: a driver error reported by one wheel from t (the emulator reports it in its
  heartbeat), plant parameter changes from t (friction ×k, mass ×k, inertia ×k);
* encoder faults: Gaussian noise on the wheel angles and speeds the emulator reads, angle quantisation.

The frame decisions are protocol-agnostic: which wheel a frame belongs to and whether it is motion feedback
or a status frame is learnt by decoding the first frame of each id with a private instance of the drivers'
own protocol; malformed frames are derived from the real frame (truncate the DLC, overwrite a 4-byte slot
with a NaN/Inf float32 pattern, move the id to an unused node, pick an id nobody decodes) and — with a
protocol — checked to be rejected by that protocol's decoder before they are sent.

Wiring (the emulator's ``frame_hook``, see :data:`hil.emulator.FrameHook`)::

    faults = FaultInjector(load_faults(path), seed=cfg.hil.seed)
    plant = PlantSimulator(cfg, bus, protocol, frame_hook=faults.hook)
    faults.attach(plant)       # learns the protocol and wheels, applies events and encoder faults itself

Times (``now``, every ``*_s`` key) are seconds of the plant's clock since the start of the run.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from drivers.protocol import REJECT_NODE, REJECT_UNKNOWN_ID, MotorProtocol, get_protocol
from drivers.wheel import WheelConfig, WheelFeedback
from firmware_py.safety import STOP_REASONS
from firmware_py.schema import ConfigError, param, parse_section, read_yaml_mapping, section

__all__ = [
    "MALFORMED_KINDS",
    "FaultConfig",
    "FaultCounts",
    "FaultInjector",
    "NoisyEncoderPlant",
    "load_faults",
    "parse_faults",
]

#: which outgoing frames a loss or latency applies to
FRAME_KINDS = ("all", "feedback", "status")
#: malformed frame kinds, in counter order
MALFORMED_KINDS = ("wrong_dlc", "nan", "inf", "unknown_id", "wrong_node")
#: known wheel-side parameters of the plant a change may scale (PlantConfig field names)
PLANT_FIELDS = ("c", "m", "Iv")


# --------------------------------------------------------------------------------------------------
# The schema (declared once; see firmware_py.schema)
# --------------------------------------------------------------------------------------------------


def _check_window(start: float | None, end: float | None) -> None:
    if start is not None and end is not None and not end > start:
        raise ValueError(f"end_s ({end:g}) must be greater than start_s ({start:g})")


@dataclass(frozen=True)
class LossConfig:
    """Random loss of outgoing frames: independent losses and bursts of consecutive losses."""

    probability: float = param(0.0, "probability that a selected frame is lost", "", ge=0, le=1)
    burst_rate_hz: float = param(
        0.0, "mean rate at which loss bursts start (Poisson); 0 = no bursts", "1/s", ge=0, le=1e5
    )
    burst_length: int = param(
        10, "consecutive selected frames lost per burst (all wheels counted)", "frames", ge=1, le=1_000_000
    )
    frames: str = param("all", "frames concerned: all, feedback (motion) or status (heartbeat)", choices=FRAME_KINDS)
    start_s: float = param(0.0, "active from this time", "s", ge=0)
    end_s: float | None = param(None, "active until this time (none: to the end)", "s", ge=0)

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)

    @property
    def enabled(self) -> bool:
        return self.probability > 0.0 or self.burst_rate_hz > 0.0


@dataclass(frozen=True)
class LatencyConfig:
    """Delivery delay of outgoing frames: delay + uniform jitter in [0, jitter]."""

    delay_s: float = param(0.0, "added delivery delay", "s", ge=0, le=10.0)
    jitter_s: float = param(
        0.0, "extra uniform random delay in [0, jitter] (frames may be reordered)", "s", ge=0, le=10.0
    )
    frames: str = param("all", "frames concerned: all, feedback (motion) or status (heartbeat)", choices=FRAME_KINDS)
    start_s: float = param(0.0, "active from this time", "s", ge=0)
    end_s: float | None = param(None, "active until this time (none: to the end)", "s", ge=0)

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)

    @property
    def enabled(self) -> bool:
        return self.delay_s > 0.0 or self.jitter_s > 0.0


@dataclass(frozen=True)
class SilenceConfig:
    """Bus silence: no frame from any drive reaches the controller."""

    start_s: float | None = param(None, "all outgoing frames stop from this time (none: off)", "s", ge=0)
    end_s: float | None = param(None, "and resume at this time (none: never)", "s", ge=0)
    commands: bool = param(False, "also drop the controller's frames to the drives (see FaultInjector.incoming)")

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True)
class WheelDropoutConfig:
    """One wheel's drive goes silent (its node sends nothing: crashed, unplugged, bus-off)."""

    wheel: int = param(0, "wheel index (0..2, as in the config's per-wheel lists)", "", ge=0, le=2)
    start_s: float | None = param(None, "the node stops sending at this time (none: off)", "s", ge=0)
    end_s: float | None = param(None, "and resumes at this time (none: never)", "s", ge=0)

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)


@dataclass(frozen=True)
class MalformedConfig:
    """Malformed frames derived from real outgoing frames; each enabled kind equally likely."""

    rate: float = param(
        0.0, "fraction of outgoing frames that get a malformed companion (or replacement)", "", ge=0, le=1
    )
    mode: str = param(
        "insert", "insert: sent after the real frame; replace: sent instead of it", choices=("insert", "replace")
    )
    wrong_dlc: bool = param(True, "kind: the DLC truncated (or, for a 0-byte frame, extended)")
    nan: bool = param(True, "kind: a 4-byte slot overwritten with a float32 NaN (either byte order)")
    inf: bool = param(True, "kind: a 4-byte slot overwritten with a float32 ±Inf")
    unknown_id: bool = param(True, "kind: an id the protocol does not decode")
    wrong_node: bool = param(True, "kind: the same frame from a node id that is not configured")
    start_s: float = param(0.0, "active from this time", "s", ge=0)
    end_s: float | None = param(None, "active until this time (none: to the end)", "s", ge=0)

    def __post_init__(self) -> None:
        _check_window(self.start_s, self.end_s)
        if self.rate > 0.0 and not self.kinds:
            raise ValueError("rate > 0 needs at least one kind enabled (" + ", ".join(MALFORMED_KINDS) + ")")

    @property
    def kinds(self) -> tuple[int, ...]:
        """Indices into :data:`MALFORMED_KINDS` of the enabled kinds."""
        return tuple(i for i, k in enumerate(MALFORMED_KINDS) if getattr(self, k))


@dataclass(frozen=True)
class DriverErrorConfig:
    """A drive reports an error (in its heartbeat) from a given time."""

    wheel: int = param(0, "wheel index (0..2)", "", ge=0, le=2)
    at_s: float | None = param(None, "time the error appears (none: off)", "s", ge=0)
    code: int = param(0x40, "error word reported (ODrive axis_error; 0x40 = MOTOR_FAILED)", "", ge=1, le=0xFFFFFFFF)
    persistent: bool = param(False, "the fault's cause stays (hardware): Clear_Errors clears the word, the drive "
                             "sets it again at once, so the axis cannot be brought up")


@dataclass(frozen=True)
class EncoderConfig:
    """Encoder faults on what the emulator reads from the plant (wheel side)."""

    angle_noise_std: float = param(0.0, "Gaussian noise on each wheel angle read", "rad", ge=0, le=100.0)
    speed_noise_std: float = param(0.0, "Gaussian noise on each wheel speed read", "rad/s", ge=0, le=1000.0)
    counts_per_rev: int | None = param(
        None,
        "quantise wheel angles to this many counts per wheel revolution (none: the emulator's own quantisation only)",
        "",
        ge=1,
        le=1_000_000_000,
    )

    @property
    def enabled(self) -> bool:
        return self.angle_noise_std > 0.0 or self.speed_noise_std > 0.0 or self.counts_per_rev is not None


@dataclass(frozen=True)
class PlantChangeConfig:
    """True-parameter changes of the plant from a given time (relative to the plant config's values)."""

    at_s: float | None = param(None, "time of the change (none: off)", "s", ge=0)
    friction_factor: float = param(1.0, "viscous friction c ×", "", gt=0, le=1000.0)
    mass_factor: float = param(1.0, "body mass m ×", "", gt=0, le=100.0)
    inertia_factor: float = param(1.0, "body inertia Iv ×", "", gt=0, le=100.0)

    def changes(self) -> tuple[tuple[str, float], ...]:
        """(PlantConfig field, factor) pairs that differ from 1."""
        pairs = (("c", self.friction_factor), ("m", self.mass_factor), ("Iv", self.inertia_factor))
        return tuple(p for p in pairs if p[1] != 1.0)


@dataclass(frozen=True)
class ExpectedConfig:
    """What the scenario should do to a correct robot stack (for tests and reports; not enforced here)."""

    outcome: str = param("completes", "the run completes, or ends in a safe stop", choices=("completes", "safe_stop"))
    stop_reason: str | None = param(
        None, "the supervisor's stop_reason when outcome is safe_stop", choices=tuple(STOP_REASONS)
    )

    def __post_init__(self) -> None:
        if self.outcome == "completes" and self.stop_reason is not None:
            raise ValueError("stop_reason is only meaningful with outcome: safe_stop")


@dataclass(frozen=True)
class FaultConfig:
    """A fault scenario (``--faults FILE``): every section is off by default."""

    description: str = param("", "one line: what the scenario does")
    seed: int = param(0, "random seed (the CLI's/hil seed overrides it when given)", "", ge=0)
    loss: LossConfig = section(LossConfig)
    latency: LatencyConfig = section(LatencyConfig)
    silence: SilenceConfig = section(SilenceConfig)
    wheel_dropout: WheelDropoutConfig = section(WheelDropoutConfig)
    malformed: MalformedConfig = section(MalformedConfig)
    driver_error: DriverErrorConfig = section(DriverErrorConfig)
    encoder: EncoderConfig = section(EncoderConfig)
    plant: PlantChangeConfig = section(PlantChangeConfig)
    expected: ExpectedConfig = section(ExpectedConfig)


def parse_faults(data: Any, source: str = "<mapping>") -> FaultConfig:
    """Validate a mapping (parsed YAML) into a FaultConfig, or raise ConfigError (one line per key path)."""
    problems: list[str] = []
    try:
        cfg = parse_section(FaultConfig, data, "", problems)
    except (OverflowError, ValueError, TypeError) as e:  # e.g. an integer too large for a float bound check
        raise ConfigError([f"{source}: invalid value ({e})"], kind="fault file", source=source) from None
    if problems or cfg is None:
        raise ConfigError(problems or [f"{source}: invalid fault scenario"], kind="fault file", source=source)
    return cfg


def load_faults(path: str | Path) -> FaultConfig:
    """Load a fault scenario YAML file; ConfigError naming the file and key path of every problem."""
    path = Path(path)
    data = read_yaml_mapping(path, "fault file")
    try:
        return parse_faults(data, str(path))
    except ConfigError as e:
        raise ConfigError([f"{path}: {p}" for p in e.problems], kind="fault file", source=str(path)) from None


# --------------------------------------------------------------------------------------------------
# Counters
# --------------------------------------------------------------------------------------------------


class FaultCounts:
    """What was injected (for metrics.json ``faults``)."""

    __slots__ = (
        "burst_lost",
        "bursts",
        "commands_silenced",
        "delayed",
        "driver_errors",
        "frames",
        "lost",
        "malformed",
        "malformed_skipped",
        "plant_changes",
        "queue_overflow",
        "silenced",
        "wheel_silenced",
    )

    def __init__(self) -> None:
        self.frames = 0  # outgoing frames seen
        self.silenced = 0  # dropped by bus silence
        self.wheel_silenced = 0  # dropped by the wheel dropout
        self.lost = 0  # dropped by random loss
        self.burst_lost = 0  # dropped inside a burst
        self.bursts = 0  # bursts started
        self.delayed = 0  # delivered late
        self.malformed = [0] * len(MALFORMED_KINDS)  # per kind
        self.malformed_skipped = 0  # no enabled kind gave a frame the decoder rejects
        self.commands_silenced = 0  # controller → drive frames dropped (silence.commands)
        self.queue_overflow = 0  # standalone queue full: frame dropped
        self.driver_errors = 0
        self.plant_changes = 0

    @property
    def dropped(self) -> int:
        return self.silenced + self.wheel_silenced + self.lost + self.burst_lost

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: getattr(self, k) for k in self.__slots__ if k != "malformed"}
        d["dropped"] = self.dropped
        d["malformed"] = dict(zip(MALFORMED_KINDS, self.malformed))
        d["malformed_total"] = sum(self.malformed)
        return d


# --------------------------------------------------------------------------------------------------
# The injector
# --------------------------------------------------------------------------------------------------

_KIND_OTHER, _KIND_FEEDBACK, _KIND_STATUS = 0, 1, 2
_SELECT = {"all": 0, "feedback": _KIND_FEEDBACK, "status": _KIND_STATUS}
_WRONG_DLC, _NAN, _INF, _UNKNOWN_ID, _WRONG_NODE = range(5)
#: a float32 NaN in either byte order (palindromic bytes); as big-endian u16 0x7FC0 it is also out of range
_NAN_BYTES = b"\x7f\xc0\xc0\x7f"
#: ±Inf float32, little- and big-endian
_INF_BYTES = (b"\x00\x00\x80\x7f", b"\x7f\x80\x00\x00", b"\x00\x00\x80\xff", b"\xff\x80\x00\x00")
_NO_FRAMES: tuple[tuple[float, can.Message], ...] = ()
_NO_EVENTS: tuple[Any, ...] = ()
_INF_T = math.inf


def _window(start: float | None, end: float | None) -> tuple[float, float]:
    """(start, end) with off = (inf, inf) and open end = inf."""
    if start is None:
        return _INF_T, _INF_T
    return float(start), (_INF_T if end is None else float(end))


def _copy_frame(
    msg: can.Message, arbitration_id: int | None = None, data: bytes | bytearray | None = None, dlc: int | None = None
) -> can.Message:
    data = bytearray(msg.data) if data is None else bytearray(data)
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id if arbitration_id is None else arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=len(data) if dlc is None else dlc,
        data=data,
        is_fd=msg.is_fd,
        check=False,
    )


class FaultInjector:
    """Decides the fate of each outgoing plant → controller frame and when events happen.

    Parameters
    ----------
    cfg : FaultConfig
        The scenario.
    seed : int, optional
        Overrides ``cfg.seed``. Each fault draws from its own generator, so enabling one fault does not
        change the random sequence of another.
    protocol : str or MotorProtocol, optional
        The drivers' protocol (a name, or a *private* instance — never the motor group's own): used to learn
        which wheel and kind each frame is, and to check malformed frames are rejected. :meth:`attach` sets
        it from the emulator. Without it every frame counts as motion feedback of an unknown wheel (wheel
        dropout and wrong-node frames then need :meth:`attach`).
    wheels : sequence of WheelConfig, optional
        The drives, to configure ``protocol`` if it is not configured.
    queue_capacity : int
        Bound of the standalone delivery queue (:meth:`submit` / :meth:`pop_due`).

    Attributes
    ----------
    hook : callable
        ``hook(msg, now) -> iterable of (deliver_at, msg)``: the emulator's ``frame_hook`` (= :meth:`outgoing`).
    counts : FaultCounts
        What was injected.
    """

    def __init__(
        self,
        cfg: FaultConfig,
        seed: int | None = None,
        *,
        protocol: str | MotorProtocol | None = None,
        wheels: Sequence[WheelConfig] | None = None,
        queue_capacity: int = 4096,
    ) -> None:
        if queue_capacity < 1:
            raise ValueError(f"queue_capacity must be >= 1, got {queue_capacity}")
        self.cfg = cfg
        self.seed = int(cfg.seed if seed is None else seed)
        base = self.seed * 16
        self._rng_loss = random.Random(base + 1)
        self._rng_burst = random.Random(base + 2)
        self._rng_latency = random.Random(base + 3)
        self._rng_malformed = random.Random(base + 4)
        self._rng_encoder = random.Random(base + 5)
        self.counts = FaultCounts()
        # per-frame parameters as plain attributes (the hot path reads no dataclass)
        lo, la, mf = cfg.loss, cfg.latency, cfg.malformed
        self._sil0, self._sil1 = _window(cfg.silence.start_s, cfg.silence.end_s)
        self._silence_commands = cfg.silence.commands
        self._drop_wheel = cfg.wheel_dropout.wheel
        self._drop0, self._drop1 = _window(cfg.wheel_dropout.start_s, cfg.wheel_dropout.end_s)
        self._loss_on = lo.enabled
        self._loss0, self._loss1 = _window(lo.start_s, lo.end_s)
        self._loss_sel = _SELECT[lo.frames]
        self._loss_p = lo.probability
        self._burst_rate = lo.burst_rate_hz
        self._burst_len = lo.burst_length
        self._burst_left = 0
        self._next_burst: float | None = None
        self._lat_on = la.enabled
        self._lat0, self._lat1 = _window(la.start_s, la.end_s)
        self._lat_sel = _SELECT[la.frames]
        self._delay, self._jitter = la.delay_s, la.jitter_s
        self._mal_on = mf.rate > 0.0
        self._mal0, self._mal1 = _window(mf.start_s, mf.end_s)
        self._mal_rate = mf.rate
        self._mal_replace = mf.mode == "replace"
        self._mal_kinds = mf.kinds
        self._needs_wheels = cfg.wheel_dropout.start_s is not None
        # frame classes: arbitration id -> (wheel index or -1, kind)
        self._classes: dict[int, tuple[int, int]] = {}
        self._scratch: MotorProtocol | None = None
        self._scratch_fb: WheelFeedback | None = None
        self._node_ids: list[int] = []  # ids the protocol rejects as "unconfigured node"
        self._unknown_ids: list[int] = []  # ids the protocol does not decode (and no drive listens to)
        self._wrong_node: dict[int, int] = {}
        if protocol is not None:
            self.use_protocol(protocol, wheels)
        # time-triggered events
        de, pc = cfg.driver_error, cfg.plant
        self._error_at = _INF_T if de.at_s is None else float(de.at_s)
        self._plant_at = _INF_T if pc.at_s is None or not pc.changes() else float(pc.at_s)
        self._target: Any = None
        self._emulator: Any = None
        self._plant_base: Any = None
        self._next_event = _INF_T  # only while attached
        # encoder faults
        enc = cfg.encoder
        self._angle_std, self._speed_std = enc.angle_noise_std, enc.speed_noise_std
        self._quantum = 2.0 * math.pi / enc.counts_per_rev if enc.counts_per_rev else 0.0
        # standalone delivery queue
        self._queue: list[tuple[float, int, can.Message]] = []
        self._queue_cap = int(queue_capacity)
        self._seq = 0
        self.hook = self.outgoing

    # ---- set-up ----------------------------------------------------------------------------------

    def use_protocol(self, protocol: str | MotorProtocol, wheels: Sequence[WheelConfig] | None = None) -> None:
        """Learn frames through ``protocol`` (a name or a private instance; configured with ``wheels`` if not)."""
        p = get_protocol(protocol) if isinstance(protocol, str) else protocol
        if not p.wheels:
            if wheels is None:
                raise ValueError("FaultInjector: an unconfigured protocol needs the wheels")
            p.configure(wheels)
        fb = WheelFeedback(p.n_wheels)
        used = {m.arbitration_id for m in p.torque_messages([0.0] * p.n_wheels)}
        used.update(m.arbitration_id for m in p.startup_messages())
        used.update(m.arbitration_id for m in p.stop_messages())
        used.update(p.feedback_ids())
        # "unknown" ids are drawn from outside the span of ids the configured drives use, widened by its own
        # width, so that none is a command to a configured drive that the protocol merely does not decode
        # (ODrive: every cmd of nodes 0..2 lies in 0x000..0x05F; DJI: 0x1FF commands ESCs 5..8)
        lo_id, hi_id = min(used), max(used)
        lo_id, hi_id = lo_id - (hi_id - lo_id), hi_id + (hi_id - lo_id)
        node_ids, unknown = [], []
        probe = can.Message(arbitration_id=0, is_extended_id=False, data=bytearray(8))
        for arb in range(0x800):  # every standard id, decided by the id alone (payload valid-looking zeros)
            probe.arbitration_id = arb
            code = p.decode(probe, fb)
            if code == REJECT_NODE:
                node_ids.append(arb)
            elif code == REJECT_UNKNOWN_ID and arb != 0 and not lo_id <= arb <= hi_id:  # 0: CANopen NMT
                unknown.append(arb)
        p.reset()
        fb.reset()
        self._scratch, self._scratch_fb = p, fb
        self._node_ids, self._unknown_ids = node_ids, unknown
        self._classes.clear()
        self._wrong_node.clear()

    def attach(self, target: Any) -> None:
        """Let the injector act on the plant side by itself.

        ``target`` is a plant simulator with an ``emulator`` attribute (and ``body`` = RigidBodyPlant), or an
        emulator. From then on: the protocol and wheels come from the emulator (if not given), due events are
        applied from inside :meth:`outgoing` (driver error → ``emulator.inject_error(wheel, code)``, else
        ``emulator.axis_error[wheel] |= code``; plant changes → ``target.apply_plant_changes(changes)``, else
        ``target.body.set_params(...)`` from the parameters at attach time), and encoder faults wrap the
        emulator's plant (:class:`NoisyEncoderPlant`).
        """
        emulator = getattr(target, "emulator", target)
        self._target, self._emulator = target, emulator
        if self._scratch is None and getattr(emulator, "name", "") and getattr(emulator, "wheels", None):
            self.use_protocol(emulator.name, emulator.wheels)
        body = getattr(target, "body", None)
        self._plant_base = getattr(body, "cfg", None)
        if self._error_at < _INF_T and not (
            callable(getattr(emulator, "inject_error", None)) or isinstance(getattr(emulator, "axis_error", None), list)
        ):
            raise ValueError(
                f"fault driver_error: the {getattr(emulator, 'name', '?')} emulator cannot report a driver error "
                "(its protocol has no error status frame; it needs inject_error(wheel, code) or an axis_error list)"
            )
        if self._plant_at < _INF_T and not (
            callable(getattr(target, "apply_plant_changes", None))
            or (hasattr(body, "set_params") and dataclasses.is_dataclass(self._plant_base))
        ):
            raise ValueError("fault plant: the attached plant has no apply_plant_changes() or body.set_params()")
        if (
            self.cfg.encoder.enabled
            and hasattr(emulator, "plant")
            and not isinstance(emulator.plant, NoisyEncoderPlant)
        ):
            emulator.plant = NoisyEncoderPlant(emulator.plant, self)
        self._next_event = min(self._error_at, self._plant_at)

    # ---- the per-frame path ----------------------------------------------------------------------

    def outgoing(self, msg: can.Message, now: float) -> Iterable[tuple[float, can.Message]]:
        """The fate of one outgoing frame at ``now``: ``(deliver_at, frame)`` pairs (empty = dropped).

        ``msg`` is the caller's copy: it may be returned as is, or replaced.
        """
        c = self.counts
        c.frames += 1
        if now >= self._next_event:
            self._apply_events(now)
        if self._sil0 <= now < self._sil1:
            c.silenced += 1
            return _NO_FRAMES
        info = self._classes.get(msg.arbitration_id)
        if info is None:
            info = self._classify(msg)
        wheel, kind = info
        if wheel == self._drop_wheel and self._drop0 <= now < self._drop1:
            c.wheel_silenced += 1
            return _NO_FRAMES
        if self._loss_on and self._loss0 <= now < self._loss1 and (self._loss_sel == 0 or self._loss_sel == kind):
            if self._burst_left > 0:
                self._burst_left -= 1
                c.burst_lost += 1
                return _NO_FRAMES
            if self._burst_rate > 0.0:
                nb = self._next_burst
                if nb is None:
                    nb = self._next_burst = now + self._rng_burst.expovariate(self._burst_rate)
                if now >= nb:
                    self._next_burst = now + self._rng_burst.expovariate(self._burst_rate)
                    self._burst_left = self._burst_len - 1
                    c.bursts += 1
                    c.burst_lost += 1
                    return _NO_FRAMES
            if self._loss_p > 0.0 and self._rng_loss.random() < self._loss_p:
                c.lost += 1
                return _NO_FRAMES
        when = now
        if self._lat_on and self._lat0 <= now < self._lat1 and (self._lat_sel == 0 or self._lat_sel == kind):
            when = now + self._delay
            if self._jitter > 0.0:
                when += self._jitter * self._rng_latency.random()
            c.delayed += 1
        if self._mal_on and self._mal0 <= now < self._mal1 and self._rng_malformed.random() < self._mal_rate:
            bad = self._malformed(msg)
            if bad is not None:
                if self._mal_replace:
                    return ((when, bad),)
                return ((when, msg), (when, bad))
        return ((when, msg),)

    __call__ = outgoing

    def incoming(self, msg: can.Message, now: float) -> bool:
        """Whether a controller → drive frame reaches the drives (False during silence with ``commands``).

        The emulators do not call this yet: a caller that wants a two-way silence filters with it before
        ``emulator.handle``.
        """
        if self._silence_commands and self._sil0 <= now < self._sil1:
            self.counts.commands_silenced += 1
            return False
        return True

    # ---- standalone delivery queue (for callers without the emulator's own) ---------------------------

    def submit(self, msg: can.Message, now: float) -> int:
        """Pass ``msg`` through :meth:`outgoing` and queue what comes out; returns the frames queued."""
        q = self._queue
        n = 0
        for when, out in self.outgoing(msg, now):
            if len(q) >= self._queue_cap:
                self.counts.queue_overflow += 1
                continue
            self._seq += 1
            heapq.heappush(q, (when, self._seq, out))
            n += 1
        return n

    def pop_due(self, now: float) -> list[can.Message]:
        """Frames whose delivery time is ≤ ``now``, in delivery order (ties: submission order)."""
        q = self._queue
        out = []
        while q and q[0][0] <= now:
            out.append(heapq.heappop(q)[2])
        return out

    @property
    def queued(self) -> int:
        return len(self._queue)

    def next_due(self) -> float:
        """Delivery time of the next queued frame (inf if none)."""
        return self._queue[0][0] if self._queue else _INF_T

    # ---- time-triggered events -------------------------------------------------------------------

    def driver_errors_due(self, now: float) -> Sequence[tuple[int, int]]:
        """``[(wheel, error code)]`` due at ``now`` and not yet reported (each event once)."""
        if now >= self._error_at:
            self._error_at = _INF_T
            self.counts.driver_errors += 1
            de = self.cfg.driver_error
            return [(de.wheel, de.code)]
        return _NO_EVENTS

    def plant_changes_due(self, now: float) -> Sequence[tuple[str, float]]:
        """``[(PlantConfig field, factor)]`` due at ``now`` and not yet reported (each event once).

        The factor multiplies the plant config's own value (not cumulative): ``c`` friction, ``m`` mass,
        ``Iv`` body inertia.
        """
        if now >= self._plant_at:
            self._plant_at = _INF_T
            self.counts.plant_changes += 1
            return list(self.cfg.plant.changes())
        return _NO_EVENTS

    # ---- encoder faults --------------------------------------------------------------------------

    def measure_angles(self, angles: Sequence[float]) -> tuple[float, ...]:
        """Wheel angles as the encoders report them: + noise, then quantised."""
        std, q, g = self._angle_std, self._quantum, self._rng_encoder.gauss
        out = []
        for a in angles:
            if std > 0.0:
                a += g(0.0, std)
            if q > 0.0:
                a = round(a / q) * q
            out.append(a)
        return tuple(out)

    def measure_speeds(self, speeds: Sequence[float]) -> tuple[float, ...]:
        """Wheel speeds as reported: + noise."""
        std = self._speed_std
        if std <= 0.0:
            return tuple(speeds)
        g = self._rng_encoder.gauss
        return tuple(v + g(0.0, std) for v in speeds)

    # ---- reporting -------------------------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """The ``faults`` block for metrics.json: scenario, seed and counters."""
        return {"description": self.cfg.description, "seed": self.seed, **self.counts.as_dict()}

    # ---- internals -------------------------------------------------------------------------------

    def _classify(self, msg: can.Message) -> tuple[int, int]:
        p, fb = self._scratch, self._scratch_fb
        if p is None or fb is None:
            if self._needs_wheels:
                raise RuntimeError("FaultInjector: wheel_dropout needs the protocol: call attach() or pass protocol=")
            info = (-1, _KIND_FEEDBACK)
            self._classes[msg.arbitration_id] = info
            return info
        before = int(fb.motion_count.sum())
        code = p.decode(msg, fb)
        if code >= 0:
            info = (code, _KIND_FEEDBACK if int(fb.motion_count.sum()) > before else _KIND_STATUS)
        elif code == REJECT_UNKNOWN_ID or code == REJECT_NODE:
            info = (-1, _KIND_OTHER)
        else:
            return (-1, _KIND_FEEDBACK)  # a known id with a bad payload: decide again on the next frame
        self._classes[msg.arbitration_id] = info
        return info

    def _rejected(self, msg: can.Message) -> bool:
        p, fb = self._scratch, self._scratch_fb
        if p is None or fb is None:
            return True  # cannot check without the protocol
        return p.decode(msg, fb) < 0

    def _malformed(self, msg: can.Message) -> can.Message | None:
        kinds = self._mal_kinds
        rng = self._rng_malformed
        n = len(kinds)
        first = rng.randrange(n)
        for j in range(n):
            k = kinds[(first + j) % n]
            for bad in self._candidates(k, msg, rng):
                if self._rejected(bad):
                    self.counts.malformed[k] += 1
                    return bad
        self.counts.malformed_skipped += 1
        return None

    def _candidates(self, kind: int, msg: can.Message, rng: random.Random) -> Iterable[can.Message]:
        data = bytes(msg.data)
        if kind == _WRONG_DLC:
            dlc = len(data)
            if dlc > 0:
                k = rng.randrange(dlc)
                return (_copy_frame(msg, data=data[:k]),)
            k = rng.randrange(1, 9)
            return (_copy_frame(msg, data=bytes(k)),)
        if kind == _NAN or kind == _INF:
            slots = list(range(0, len(data) - 3, 4))
            if not slots:
                return ()
            s0 = rng.randrange(len(slots))
            slots = slots[s0:] + slots[:s0]
            if kind == _NAN:
                patterns: tuple[bytes, ...] = (_NAN_BYTES,)
            else:
                neg = rng.random() < 0.5
                patterns = (_INF_BYTES[2], _INF_BYTES[3]) if neg else (_INF_BYTES[0], _INF_BYTES[1])
            out = []
            for s in slots:
                for pat in patterns:
                    b = bytearray(data)
                    b[s : s + 4] = pat
                    out.append(_copy_frame(msg, data=b))
            return out
        if kind == _UNKNOWN_ID:
            pool = self._unknown_ids
            if pool:
                return (_copy_frame(msg, arbitration_id=pool[rng.randrange(len(pool))]),)
            arb = rng.randrange(0x800)
            if arb == msg.arbitration_id:
                arb ^= 0x400
            return (_copy_frame(msg, arbitration_id=arb),)
        if kind == _WRONG_NODE:
            arb = self._wrong_node_id(msg.arbitration_id)
            return () if arb < 0 else (_copy_frame(msg, arbitration_id=arb),)
        return ()

    def _wrong_node_id(self, arb: int) -> int:
        """The id of the same frame from an unconfigured node: the REJECT_NODE id closest in bits (-1: none)."""
        got = self._wrong_node.get(arb)
        if got is None:
            best, key = -1, None
            for cand in self._node_ids:
                k = ((cand ^ arb).bit_count(), abs(cand - arb))
                if key is None or k < key:
                    best, key = cand, k
            got = self._wrong_node[arb] = best
        return got

    def _apply_events(self, now: float) -> None:
        """Apply due events to the attached plant side (capabilities checked by :meth:`attach`)."""
        em, target = self._emulator, self._target
        for wheel, code in self.driver_errors_due(now):
            inject = getattr(em, "inject_error", None)
            if callable(inject):
                if self.cfg.driver_error.persistent:
                    inject(wheel, code, persistent=True)
                else:
                    inject(wheel, code)
            else:
                em.axis_error[wheel] |= code
        changes = self.plant_changes_due(now)
        if changes:
            apply = getattr(target, "apply_plant_changes", None)
            if callable(apply):
                apply(list(changes))
            else:
                base = self._plant_base
                target.body.set_params(dataclasses.replace(base, **{f: getattr(base, f) * k for f, k in changes}))
        self._next_event = min(self._error_at, self._plant_at)


class NoisyEncoderPlant:
    """A plant as the encoders see it: the injector's noise and quantisation on angles and speeds.

    Implements the emulator's :class:`~hil.emulator.Plant` protocol; every other attribute is the plant's.
    """

    def __init__(self, plant: Any, injector: FaultInjector) -> None:
        self._plant = plant
        self._injector = injector

    def wheel_angles(self) -> Sequence[float]:
        return self._injector.measure_angles(self._plant.wheel_angles())

    def wheel_speeds(self) -> Sequence[float]:
        return self._injector.measure_speeds(self._plant.wheel_speeds())

    def set_wheel_torques(self, t0: float, t1: float, t2: float) -> None:
        self._plant.set_wheel_torques(t0, t1, t2)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)
