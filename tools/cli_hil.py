"""``omr hil`` and ``omr plant``: the robot's runtime against the plant simulator on a CAN bus (``omr run`` is
tools/cli_robot.py)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivers.canlog import LOG_FORMATS
from drivers.registry import PROTOCOLS as _PROTOCOLS
from firmware_py.config import Config
from firmware_py.controllers import CONTROLLERS
from firmware_py.resources import PLANT_MAX_S, duration_problem, output_bytes
from firmware_py.timing import CLOCKS
from hil.buses import HIL_BUSES
from tools.errors import UsageError

#: choices, from the registries (never typed again here)
BUSES = tuple(HIL_BUSES)
PROTOCOLS = tuple(_PROTOCOLS)
CONTROLLER_NAMES = tuple(CONTROLLERS)


def add_parsers(sub: Any) -> None:
    """Register the CAN-side subcommands on the ``omr`` parser."""
    h = sub.add_parser("hil", help="the controller loop against the plant simulator over CAN")
    h.add_argument("--config", type=Path, default=None, help="YAML config (default: embedded paper scenario)")
    h.add_argument("--controller", choices=CONTROLLER_NAMES, default="blf-dsc")
    h.add_argument("--bus", choices=BUSES, default="virtual")
    h.add_argument("--channel", default=None, help="bus channel (default: config bus.channel; virtual: a fresh one)")
    h.add_argument("--protocol", choices=PROTOCOLS, default=None, help="default: config motors.protocol")
    h.add_argument("--clock", choices=CLOCKS, default=None, help="default: config loop.clock")
    h.add_argument("--duration", type=float, default=None, help="run length [s] (default: sim.horizon)")
    h.add_argument("--faults", type=Path, default=None, help="fault-injection scenario (config/faults/*.yaml)")
    h.add_argument("--out", type=Path, default=Path("out/hil"))
    h.add_argument("--log-format", choices=LOG_FORMATS, default="blf",
                   help="CAN log format, python-can's (log: candump -L; mf4 needs the mf4 extra)")
    h.add_argument("--port", type=int, default=None, help="socketcand hub port (default: a free one)")
    h.add_argument("--no-figures", action="store_true")
    h.add_argument("--mcap", action="store_true",
                   help="also write run.mcap: trace and CAN frames in one file for Foxglove (the mcap extra)")
    h.add_argument("--quiet", action="store_true", help="no status line (there is none when not on a terminal)")

    p = sub.add_parser("plant", help="the plant simulator alone, answering on the bus as the motor drivers")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--bus", choices=BUSES, required=True)
    p.add_argument("--channel", required=True)
    p.add_argument("--protocol", choices=PROTOCOLS, default=None)
    p.add_argument("--clock", choices=CLOCKS, default="realtime")
    p.add_argument("--duration", type=float, default=3600.0, help="stop after this many seconds (or SIGTERM)")
    p.add_argument("--faults", type=Path, default=None)
    p.add_argument("--log", type=Path, default=None, help="write the true state history here (.npz)")
    p.add_argument("--can-log", type=Path, default=None,
                   help="write every frame on the bus here (.blf/.asc): the HIL's CAN log, out of the loop's process")
    p.add_argument("--port", type=int, default=None, help="socketcand hub port")
    p.add_argument("--quiet", action="store_true", help="no status line (there is none when not on a terminal)")


def _with_clock(cfg: Config, clock: str | None) -> Config:
    """The config as the run will see it with ``--clock`` (the memory of a realtime plant differs)."""
    return replace(cfg, loop=replace(cfg.loop, clock=clock)) if clock else cfg


def _check_faults(path: Path | None) -> None:
    if path is not None:
        from hil.faults import load_faults

        load_faults(path)  # ConfigError → exit 2 before anything starts


def _check_log_format(fmt: str) -> None:
    from drivers.canlog import CanLogError, check_format

    try:
        check_format(fmt)
    except CanLogError as e:
        raise UsageError(f"--log-format: {e}") from None


def _check_mcap() -> None:
    from tools.mcapfile import McapMissingError, check_available

    try:
        check_available()
    except McapMissingError as e:
        raise UsageError(str(e)) from None


def _write_mcap(cfg: Any, o: Any) -> None:
    from firmware_py.results import write_atomic
    from hil.runner import effective_config
    from tools.mcapfile import write_run_mcap

    folder = o.out / o.controller
    counts: dict[str, int] = {}
    write_atomic(folder / "run.mcap", lambda tmp: counts.update(  # complete or absent (firmware_py.results)
        write_run_mcap(tmp, effective_config(cfg, o), folder / f"can.{o.log_format}", folder / "trace.csv")))
    n = counts
    print(f"mcap: {folder}/run.mcap (" + ", ".join(f"{k} {v}" for k, v in n.items()) + " messages)")


def cmd_hil(a: argparse.Namespace) -> int:
    from firmware_py.config import load_config
    from firmware_py.status import progress_mode
    from hil.runner import HILOptions, run_hil
    from tools.cli import check_run, effort_table, summary_table

    _check_log_format(a.log_format)
    if a.mcap:
        _check_mcap()
    cfg = load_config(a.config)
    _check_faults(a.faults)
    run_cfg = _with_clock(cfg, a.clock)
    check_run(run_cfg, "hil", a.duration, figures=not a.no_figures)
    need = output_bytes(run_cfg, "hil", a.duration, figures=not a.no_figures, log_format=a.log_format)
    o = HILOptions(controller=a.controller, bus=a.bus, channel=a.channel, protocol=a.protocol, clock=a.clock,
                   duration=a.duration, faults=a.faults, out=a.out, figures=not a.no_figures,
                   log_format=a.log_format, port=a.port, status=progress_mode(quiet=a.quiet))
    from firmware_py.results import OutputFolder

    telemetry: list[Any] = []
    if o.figures:
        o.on_telemetry = telemetry.append
    with OutputFolder(a.out, need):  # checked before the run, locked while it runs
        m, rc = run_hil(cfg, o)
        if o.figures:  # the CLI draws (the runner never imports tools)
            from tools import effort_figures, figures

            figures.plot_dir(a.out / a.controller, cfg)
            if telemetry:
                effort_figures.from_telemetry(a.out / a.controller, a.controller, telemetry[0], cfg, m)
        if a.mcap and not m["can"].get("log_error"):
            _write_mcap(cfg, o)
    print(summary_table([m]))
    print(effort_table([m]))
    lp, cn, es, sf = m["loop"], m["can"], m["estimator"], m["safety"]
    print(f"loop: {lp['clock']} {lp['rate_hz']:.0f} Hz, {lp['deadline_misses']} deadline misses, "
          f"jitter p50/p99 {lp['jitter_us']['p50']:.0f}/{lp['jitter_us']['p99']:.0f} µs, "
          f"step p50/p99 {lp['step_us']['p50']:.0f}/{lp['step_us']['p99']:.0f} µs, "
          f"{lp.get('kernels', 'python')} kernels")
    if lp.get("phase_us"):
        print("step phases p50/p99 µs: " + ", ".join(f"{k} {v['p50']:.0f}/{v['p99']:.0f}"
                                                     for k, v in lp["phase_us"].items()))
    print(f"can: {cn['protocol']} on {cn['interface']} ({cn.get('codec', 'python')} codec): tx {cn['tx']}, "
          f"rx {cn['rx']}, dropped {cn['dropped']}, "
          f"rejected {cn['rejected']}, bus load {100 * cn['bus_load']:.1f} %")
    print("estimator: velocity rms error " + ", ".join(f"{1000 * v:.2f}" for v in es["velocity_rms_error"])
          + " mm/s, mrad/s")
    print(f"safety: {sf['state']} ({sf['stop_reason']})")
    folder = a.out / a.controller
    log_error = cn.get("log_error")
    print(f"results: {folder}/metrics.json, trace.csv" + ("" if log_error else f", can.{a.log_format}")
          + ("" if a.no_figures else ", *.png"))
    if log_error:
        print(f"omr hil: {log_error}", file=sys.stderr)
    return rc


def cmd_plant(a: argparse.Namespace) -> int:
    from firmware_py.config import load_config
    from firmware_py.status import progress_mode
    from hil.plant_process import run_plant

    cfg = load_config(a.config)
    problem = duration_problem(a.duration, cfg.sim.Ts, maximum=PLANT_MAX_S)  # a stop timer, not a run length
    if problem:
        raise UsageError(problem)
    _check_faults(a.faults)
    return run_plant(cfg, a.bus, a.channel, a.protocol or cfg.motors.protocol, a.clock, a.duration, a.faults,
                     a.log, a.port, status=progress_mode(quiet=a.quiet), can_log=a.can_log)


HANDLERS: dict[str, Any] = {"hil": cmd_hil, "plant": cmd_plant}
