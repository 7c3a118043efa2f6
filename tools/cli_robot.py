"""``omr run``, ``omr probe``, ``omr spin``: the robot side of the command line.

Each is a thin shell around the robot's own modules (``firmware_py.runtime``, ``drivers.probe``): it parses
and checks the arguments (bad input: exit 2), calls them, and prints what they return.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivers.registry import PROTOCOLS
from firmware_py.controllers import CONTROLLERS
from tools.errors import UsageError

#: ``omr spin`` runs at most this long [s]: a bench test, not a run
SPIN_MAX_S = 60.0
#: ``omr probe`` listens at most this long [s]
PROBE_MAX_S = 600.0


def add_parsers(sub: Any) -> None:
    """Register ``run``, ``probe`` and ``spin`` on the ``omr`` parser."""
    r = sub.add_parser("run", help="the real robot: bring-up, the controller loop, safety supervisor on")
    r.add_argument("--config", type=Path, required=True, help="the robot's YAML config (config/robot-*.yaml)")
    r.add_argument("--controller", choices=tuple(CONTROLLERS), default="blf-dsc")
    r.add_argument("--duration", type=float, default=None, help="run length [s] (default: sim.horizon)")
    r.add_argument("--out", type=Path, default=Path("out/run"), help="output folder (default out/run)")
    r.add_argument("--quiet", action="store_true", help="no status line once per second")
    _bus_arguments(r)

    p = sub.add_parser("probe", help="list the motor drives on the bus and compare them with the config")
    p.add_argument("--config", type=Path, default=None, help="expected drives and bus (default: embedded default)")
    p.add_argument("--bus", default=None, help="python-can interface (default: config bus.interface)")
    p.add_argument("--channel", default=None, help="bus channel, e.g. can0 (default: config bus.channel)")
    p.add_argument("--protocol", choices=tuple(PROTOCOLS), default=None, help="default: config motors.protocol")
    p.add_argument("--seconds", type=float, default=1.0, help="how long to listen [s] (default 1)")

    s = sub.add_parser("spin", help="one-wheel torque test inside the config's limits, supervisor on")
    s.add_argument("--config", type=Path, required=True)
    s.add_argument("--wheel", type=int, required=True, help="wheel index 0, 1 or 2 (config order)")
    s.add_argument("--torque", type=float, required=True, help="wheel torque [N·m], within the config's limits")
    s.add_argument("--seconds", type=float, required=True, help=f"how long [s] (at most {SPIN_MAX_S:g})")
    s.add_argument("--out", type=Path, default=Path("out/spin"), help="output folder (default out/spin)")
    s.add_argument("--quiet", action="store_true", help="no status line once per second")
    _bus_arguments(s)


def _bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", default=None, help="python-can interface (default: config bus.interface)")
    p.add_argument("--channel", default=None, help="bus channel, e.g. can0 or vcan0 (default: config bus.channel)")


def _with_bus(cfg: Any, a: argparse.Namespace) -> Any:
    """The config with ``--bus`` / ``--channel`` applied."""
    bus = cfg.bus
    if a.bus is not None:
        bus = replace(bus, interface=a.bus)
    if a.channel is not None:
        bus = replace(bus, channel=a.channel)
    return replace(cfg, bus=bus)


def _positive(name: str, v: float, upper: float | None = None) -> None:
    if not (math.isfinite(v) and v > 0.0):
        raise UsageError(f"{name}: must be a finite number > 0 s, got {v:g}")
    if upper is not None and v > upper:
        raise UsageError(f"{name}: at most {upper:g} s, got {v:g}")


def _run_robot(cfg: Any, controller: Any, duration: float | None, a: argparse.Namespace) -> tuple[dict, int]:
    """check the run (duration, memory) and ``--out`` before a frame is sent, lock ``--out`` while it runs."""
    from firmware_py.resources import output_bytes
    from firmware_py.results import OutputFolder
    from firmware_py.runtime import robot_config, run_robot
    from tools.cli import check_run

    run_cfg = robot_config(cfg)
    check_run(run_cfg, "run", duration, figures=False, option="--seconds" if a.cmd == "spin" else "--duration")
    need = output_bytes(run_cfg, "run", duration, figures=False, log_format="blf")
    with OutputFolder(a.out, need):  # checked before the drives are touched, locked while it runs
        m, rc = run_robot(cfg, controller, duration, a.out, status="off" if a.quiet else "lines")
    if m["can"].get("log_error"):
        print(f"omr {a.cmd}: {m['can']['log_error']}", file=sys.stderr)
    return m, rc


def _print_start_up(m: dict[str, Any], rc: int, folder: Path) -> None:
    s = m["safety"]
    lp = m["loop"]
    print(f"loop: {lp['rate_hz']:.0f} Hz, {lp['deadline_misses']} deadline misses, jitter p99 "
          f"{lp['jitter_us']['p99']:.0f} µs, step p99 {lp['step_us']['p99']:.0f} µs, "
          f"{lp.get('kernels', 'python')} kernels, {m.get('can', {}).get('codec', 'python')} codec")
    print(f"max |x2|/kc2 (estimated): {', '.join(f'{v:.2f}' for v in m['max_state_ratio']['x2'])}; "
          f"max |τ|: {', '.join(f'{v:.3f}' for v in m['max_abs_torque'])} N·m")
    print(f"safety: {s['state']} ({s['stop_reason']}){': ' + s['stop_detail'] if rc else ''}")
    log = "" if m["can"].get("log_error") else ", can.blf"
    print(f"results: {folder}/metrics.json, trace.csv{log}")


def cmd_run(a: argparse.Namespace) -> int:
    from firmware_py.config import load_config

    cfg = _with_bus(load_config(a.config), a)
    m, rc = _run_robot(cfg, a.controller, a.duration, a)
    _print_start_up(m, rc, a.out / a.controller)
    return rc


def cmd_spin(a: argparse.Namespace) -> int:
    from firmware_py.config import load_config
    from firmware_py.controllers.spin import WheelTorqueTest
    from firmware_py.runtime import robot_config

    _positive("--seconds", a.seconds, SPIN_MAX_S)
    cfg = _with_bus(load_config(a.config), a)
    if a.wheel not in (0, 1, 2):
        raise UsageError(f"--wheel: 0, 1 or 2 (the config's wheel order), got {a.wheel}")
    c = cfg.constraints
    lo, hi = -c.tau_min[a.wheel], c.tau_max[a.wheel]
    if not (math.isfinite(a.torque) and lo <= a.torque <= hi):
        raise UsageError(f"--torque: {a.torque:g} N·m is outside wheel {a.wheel}'s limits {lo:g} ≤ τ ≤ {hi:g} N·m "
                         "(constraints.tau_min / tau_max)")
    cfg = replace(robot_config(cfg), sim=replace(cfg.sim, horizon=max(cfg.sim.horizon, a.seconds)))
    ctrl = WheelTorqueTest(cfg, a.wheel, a.torque)
    node = cfg.motors.drives().node_ids[a.wheel]
    print(f"omr spin: wheel {a.wheel} (node {node}) at {a.torque:g} N·m for {a.seconds:g} s; the other wheels "
          "at zero torque; the safety supervisor stops it at its limits", file=sys.stderr)
    m, rc = _run_robot(cfg, ctrl, a.seconds, a)
    _print_start_up(m, rc, a.out / ctrl.name)
    return rc


def cmd_probe(a: argparse.Namespace) -> int:
    from drivers.bus import open_bus
    from drivers.probe import compare, probe
    from drivers.protocol import protocol_class
    from firmware_py.config import load_config
    from firmware_py.runtime import bus_options

    _positive("--seconds", a.seconds, PROBE_MAX_S)
    cfg = load_config(a.config)
    interface = a.bus or cfg.bus.interface
    channel = a.channel or cfg.bus.channel
    protocol_name = a.protocol or cfg.motors.protocol
    section = getattr(cfg.motors, protocol_name)
    node_ids = list(section.node_ids)
    kw = bus_options(replace(cfg, bus=replace(cfg.bus, interface=interface)))
    print(f"omr probe: listening on {interface} {channel} for {a.seconds:g} s ({protocol_name} drives; "
          f"configured node ids {node_ids}) …", file=sys.stderr)
    with open_bus(interface, channel, **kw) as bus:
        res = probe(bus, protocol_class(protocol_name)(), a.seconds)
    found, missing, unexpected = compare(res, node_ids)
    for wheel, n in enumerate(node_ids):
        seen = res.nodes.get(n)
        if seen is None:
            print(f"wheel {wheel} (node {n}): MISSING — nothing heard from it")
        else:
            flag = f"  [reports error 0x{seen.error:x}]" if seen.error else ""
            print(f"wheel {wheel} (node {n}): found — {seen.describe(a.seconds)}{flag}")
    for n in unexpected:
        print(f"node {n}: not in the config — {res.nodes[n].describe(a.seconds)}")
    if res.other:
        ids = ", ".join(f"0x{i:03X}×{c}" for i, c in sorted(res.other.items())[:12])
        print(f"other frames ({sum(res.other.values())}): {ids}{' …' if len(res.other) > 12 else ''}")
    print(json.dumps({"found": found, "missing": missing, "unexpected": unexpected, "frames": res.total}))
    if not res.total:
        print("omr probe: no frame at all on the bus: check the link is up (`ip -details link show "
              f"{channel}`), the bit rate, the wiring and the termination", file=sys.stderr)
    return 1 if missing else 0


HANDLERS: dict[str, Any] = {"run": cmd_run, "probe": cmd_probe, "spin": cmd_spin}
