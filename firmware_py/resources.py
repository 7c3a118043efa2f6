"""What a run will ask of the machine, known before it starts: memory, disk, a sane duration (issue 10).

A config can validate key by key and still be unable to run: ``sim.horizon: 86400`` at ``sim.Ts: 1e-5`` asks
``omr sim`` for a 2.6 TiB log, ``loop.telemetry_rows: 9007199254740992`` asks the loop for a 3.4 EiB ring.
:func:`memory_estimate` is the one owner of "how much memory does this run need": ``omr check-config`` and
every command (before it allocates anything) compare it with ``limits.memory_mb`` and with the memory this
machine has available (:func:`memory_problems`). :func:`output_bytes` estimates the results a run writes, for
the free-space check of the output folder, and :func:`duration_problem` checks ``--duration``.

The per-step sizes are those of the arrays the code allocates (widths taken from the code that owns them)
plus the Python objects around them, calibrated with tracemalloc on real runs (``tests/test_resources.py``
holds the estimate above the measured peak and within a small factor of it).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

from firmware_py.config import Config, SimConfig
from firmware_py.controllers.base import N_SIGNALS

__all__ = [
    "MAX_RUN_S",
    "MemoryEstimate",
    "available_memory",
    "duration_problem",
    "memory_estimate",
    "memory_problems",
    "output_bytes",
]

_F8 = 8  # bytes of a float64

#: the longest run [s] of omr sim / hil / run: the bound of sim.horizon, declared once in the schema
MAX_RUN_S: float = next(f.metadata["le"] for f in dataclasses.fields(SimConfig) if f.name == "horizon")

# ---- omr sim (hil/sim.py): a full-rate log of t, x1, x2 and the controller's signals, and F_true per step,
# kept for every controller of the run (figures and the summary need them all); metrics, the trace table and
# the true drift are computed from it afterwards (about 215 B per step measured, once at a time)
SIM_LOG_WIDTH = 7 + N_SIGNALS
SIM_RETAINED_PER_STEP = (SIM_LOG_WIDTH + 3) * _F8
SIM_TRANSIENT_PER_STEP = 320
# ---- the HIL / robot loop (firmware_py/loop.py): the telemetry ring (allocated whole at start), per retained
# row its snapshot and the output tables (about 745 B measured), per cycle LoopStats' arrays (3 float64 + 1 bool)
#: width of firmware_py.loop.TELEMETRY_COLUMNS (t, 6 estimates, 3 torques, fresh, signals, 6 true, 4 phases),
#: not imported: the loop pulls in filterpy, 0.6 s that check-config does not need (a test keeps them equal)
RING_COLUMNS = 11 + N_SIGNALS + 6 + 4
RING_BYTES_PER_ROW = RING_COLUMNS * _F8
LOOP_OUTPUT_PER_ROW = 1024
LOOP_STATS_PER_STEP = 3 * _F8 + 1
# ---- the HIL plant's record of the true state: a tuple of 10 floats per integration step (about 330 B) and
# its array (80 B); a realtime plant may integrate twice per cycle (whole periods and the remainder)
PLANT_HISTORY_PER_STEP = 448
#: buses, CAN-log writer buffers, controller, estimator, emulator: independent of the run's length
LOOP_FIXED_BYTES = 4 << 20
# ---- figures (matplotlib, Agg): the canvases and artists of the largest figure, independent of the run length
FIGURES_BYTES = 128 << 20
#: the interpreter with numpy, python-can, filterpy imported (resident, not part of a run's estimate)
INTERPRETER_BYTES = 160 << 20

# ---- results on disk (for the output folder's free-space check); upper bounds of measured sizes
#: one trace.csv value: %.9g plus the comma (12–13 B measured)
TRACE_BYTES_PER_VALUE = 16
SIM_TRACE_COLUMNS = 41
HIL_TRACE_COLUMNS = 47
#: per run folder: figures (≈ 0.8 MiB measured), metrics, bounds
RUN_FIGURES_BYTES = 2 << 20
COMPARISON_FIGURES_BYTES = 1 << 20
#: bytes per CAN frame in the log: BLF is compressed (≈ 9 B measured), ASC is text (≈ 62 B measured)
CAN_LOG_BYTES_PER_FRAME = {"blf": 24, "asc": 80}
#: frames a run sends and receives per cycle, beyond the protocol's cycle frames: heartbeats etc. (estimate)
_HEARTBEATS_PER_S = 3 * 100.0


@dataclass
class MemoryEstimate:
    """Bytes a run will allocate, by part (``parts``: name → bytes, for the message)."""

    command: str
    steps: int
    parts: dict[str, float] = field(default_factory=dict)

    @property
    def total(self) -> float:
        return sum(self.parts.values())


def _steps(duration: float, Ts: float) -> int:
    return max(1, round(duration / Ts)) if math.isfinite(duration / Ts) else 2**63


def memory_estimate(cfg: Config, command: str, duration: float | None = None, *, controllers: int = 1,
                    figures: bool = True, in_process_plant: bool | None = None) -> MemoryEstimate:
    """Memory [bytes] that ``command`` (``sim``, ``hil`` or ``run``) needs for ``duration`` (default
    ``sim.horizon``) with this config, before any of it is allocated.

    Parameters
    ----------
    controllers : int
        ``omr sim --controller all`` keeps three runs' logs.
    figures : bool
        The figures are drawn (sim, hil).
    in_process_plant : bool, optional
        ``hil``: the plant runs in this process and records the true state (default: ``bus.interface`` is
        virtual). A plant process records the same in its own memory; it is counted too (same machine).
    """
    d = cfg.sim.horizon if duration is None else duration
    Ts = cfg.sim.Ts
    n = _steps(d, Ts)
    est = MemoryEstimate(command, n)
    if command == "sim":
        est.parts["log"] = float(controllers) * SIM_RETAINED_PER_STEP * n
        est.parts["metrics and trace"] = float(SIM_TRANSIENT_PER_STEP) * n
    elif command in ("hil", "run"):
        rows = cfg.loop.telemetry_rows
        est.parts["set-up"] = float(LOOP_FIXED_BYTES)
        est.parts["telemetry ring"] = float(RING_BYTES_PER_ROW) * rows
        est.parts["outputs"] = float(LOOP_OUTPUT_PER_ROW) * min(rows, n)
        est.parts["loop timing"] = float(LOOP_STATS_PER_STEP) * (n + cfg.safety.stop_cycles + 16)
        if command == "hil":
            realtime = cfg.loop.clock == "realtime"
            per_s = 2.0 * max(1.0 / Ts, cfg.hil.encoder_rate_hz) if realtime else 1.0 / Ts
            est.parts["plant record"] = float(PLANT_HISTORY_PER_STEP) * per_s * d
    else:
        raise ValueError(f"no memory estimate for command {command!r}")
    if figures and command != "run":
        est.parts["figures"] = float(FIGURES_BYTES)
    return est


def available_memory() -> int | None:
    """Memory available to a new allocation on this machine [bytes] (Linux ``MemAvailable``), None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _size(n: float) -> str:
    for unit, k in (("EiB", 60), ("PiB", 50), ("TiB", 40), ("GiB", 30), ("MiB", 20)):
        if n >= 2**k:
            return f"{n / 2**k:.1f} {unit}"
    return f"{n / 1024:.0f} KiB"


#: the config key that sizes each part of an estimate (a problem line names the key of its largest part)
_PART_KEYS = {"log": "sim.horizon", "metrics and trace": "sim.horizon", "telemetry ring": "loop.telemetry_rows",
              "outputs": "loop.telemetry_rows", "loop timing": "sim.horizon", "plant record": "sim.horizon",
              "figures": "sim.horizon", "set-up": "sim.horizon"}


def memory_problems(est: MemoryEstimate, cfg: Config, argument: str | None = None,
                    available: int | None = None) -> list[str]:
    """Problems (empty: fine) of running ``est`` under ``limits.memory_mb`` and in this machine's memory.

    Each line starts with what to change: ``argument`` when the run's length came from the command line
    (``--duration 1e+06 s``), else the config key behind the largest part of the estimate.
    """
    total = est.total
    ranked = sorted(est.parts.items(), key=lambda kv: -kv[1])
    parts = ", ".join(f"{k} {_size(v)}" for k, v in ranked if v)
    key = _PART_KEYS.get(ranked[0][0], "sim.horizon")
    if key == "loop.telemetry_rows":
        lead = f"loop.telemetry_rows: {cfg.loop.telemetry_rows} rows"
        fix = f"lower loop.telemetry_rows (a whole run of {est.steps} control periods needs {est.steps} rows)"
    else:
        lead = argument or f"sim.horizon: {cfg.sim.horizon:g} s at sim.Ts = {cfg.sim.Ts:g} s"
        fix = "shorten the run or lengthen sim.Ts"
    head = (f"{lead}: omr {est.command} would need about {_size(total)} of memory for {est.steps} control "
            f"periods ({parts})")
    cap = cfg.limits.memory_mb * 2**20
    if total > cap:
        return [f"{head}, above limits.memory_mb = {cfg.limits.memory_mb} MiB: {fix}, or raise limits.memory_mb"]
    if available is None:
        available = available_memory()
    if available is not None and total + INTERPRETER_BYTES > available:
        return [f"{head}, and this machine has {_size(available)} available: {fix}"]
    return []


def duration_problem(duration: float, Ts: float, option: str = "--duration", maximum: float = MAX_RUN_S) -> str | None:
    """Why ``duration`` [s] cannot be a run's length (finite, at least one control period, at most
    ``maximum``), or None."""
    if not isinstance(duration, (int, float)) or isinstance(duration, bool):
        return f"{option}: expected a number of seconds, got {duration!r}"
    if not math.isfinite(duration):
        return f"{option}: must be a finite number of seconds, got {duration!r}"
    if duration <= 0:
        return f"{option}: must be > 0 s, got {duration:g}"
    if duration < Ts:
        return f"{option}: {duration:g} s is shorter than one control period (sim.Ts = {Ts:g} s)"
    if duration > maximum:
        return f"{option}: {duration:g} s is longer than the longest run, {maximum:g} s"
    return None


#: ``omr plant --duration`` is a stop timer, not a run length: the longest wait the platform supports
PLANT_MAX_S = float(threading.TIMEOUT_MAX)


def _frames_per_s(cfg: Config) -> float:
    from drivers.protocol import get_protocol
    from drivers.wheel import WheelConfig

    d = cfg.motors.drives()
    proto = get_protocol(cfg.motors.protocol)
    proto.configure([WheelConfig(node_id=n, gear_ratio=d.gear_ratio[i], torque_constant=d.torque_constant[i])
                     for i, n in enumerate(d.node_ids)])
    tx, rx = proto.cycle_frames()
    Ts = cfg.sim.Ts
    rx_rate = max(1.0 / Ts, cfg.hil.encoder_rate_hz) if cfg.loop.clock == "realtime" else 1.0 / Ts
    return len(tx) / Ts + len(rx) * rx_rate + _HEARTBEATS_PER_S


def output_bytes(cfg: Config, command: str, duration: float | None = None, *, controllers: int = 1,
                 figures: bool = True, log_format: str | None = "blf") -> int:
    """Bytes of the results ``command`` writes (trace.csv, figures, the CAN log), for the free-space check."""
    d = cfg.sim.horizon if duration is None else duration
    n = _steps(d, cfg.sim.Ts)
    every = cfg.sim.trace_every
    if command == "sim":
        rows = math.ceil(n / every)
        total = controllers * (rows * SIM_TRACE_COLUMNS * TRACE_BYTES_PER_VALUE + (RUN_FIGURES_BYTES if figures
                                                                                   else 8192))
        if figures and controllers > 1:
            total += COMPARISON_FIGURES_BYTES
        return int(total)
    rows = math.ceil(min(n, cfg.loop.telemetry_rows) / every)
    total = rows * HIL_TRACE_COLUMNS * TRACE_BYTES_PER_VALUE + (RUN_FIGURES_BYTES if figures else 8192)
    if log_format is not None:
        per_frame = CAN_LOG_BYTES_PER_FRAME.get(Path(f"x.{log_format}").suffix.lstrip("."), 80)
        total += per_frame * _frames_per_s(cfg) * d
    return int(total)
