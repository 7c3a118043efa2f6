"""``omr replay LOG``: decode a CAN log offline into wheel states and the estimator's output, and draw them."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_parsers(sub: Any) -> None:
    """Register ``omr replay`` on the ``omr`` parser."""
    from drivers.canlog import LOG_FORMATS

    r = sub.add_parser("replay", help="decode a CAN log (BLF, ASC, candump .log, …) into wheel states and the "
                                      "estimator's output")
    r.add_argument("log", type=Path, help=f"CAN log ({', '.join(LOG_FORMATS)}: python-can's formats, by suffix)")
    r.add_argument("--config", type=Path, default=None,
                   help="the run's config: motors (protocol, node ids, gears), estimator, sim.Ts, loop.clock "
                        "(default: the embedded default)")
    r.add_argument("--out", type=Path, default=None, help="output folder (default: out/replay/<log name>)")
    r.add_argument("--no-figures", action="store_true")
    r.add_argument("--mcap", action="store_true",
                   help="also write replay.mcap: the replay's rows and the log's frames (the mcap extra)")


def cmd_replay(a: argparse.Namespace) -> int:
    from drivers.canlog import CanLogError
    from firmware_py.config import load_config
    from tools.cli import UsageError
    from tools.replay import ReplayError, replay

    if a.mcap:
        from tools.cli_hil import _check_mcap

        _check_mcap()
    from firmware_py.results import OutputFolder, write_atomic

    cfg = load_config(a.config)
    out = a.out if a.out is not None else Path("out/replay") / a.log.stem
    try:
        with OutputFolder(out):  # checked and locked as omr sim/hil's; every file complete or absent
            res = replay(cfg, a.log, out, figures=not a.no_figures)
            if a.mcap:
                from drivers.canlog import read_can_log
                from tools.mcapfile import write_mcap
                from tools.replay import COLUMNS

                frames = list(read_can_log(a.log))
                write_atomic(out / "replay.mcap", lambda tmp: write_mcap(
                    tmp, frames, "/omr/replay", COLUMNS, res.table, res.summary["t0_log_s"], name="omni_dsc.Replay"))
    except (CanLogError, ReplayError) as e:
        raise UsageError(str(e)) from None
    s = res.summary
    fr = s["frames"]
    print(f"{a.log}: {fr['frames']} frames: {fr['commands']} torque commands, {fr['feedback']} feedback, "
          f"{fr['status']} status" + (f", not decoded: {s['rejected']}" if s["rejected"] else ""))
    rate = f"{s['rate_hz']:.0f} Hz" if s["rate_hz"] else "-"
    print(f"{s['cycles']} control cycles over {s['duration_s']:.3f} s ({rate}), {s['protocol']} nodes {s['node_ids']}")
    print("max |estimate|/bound: x1 " + ", ".join(f"{v:.2f}" for v in s["max_estimate_ratio"]["x1"])
          + "; x2 " + ", ".join(f"{v:.2f}" for v in s["max_estimate_ratio"]["x2"])
          + "; max |τ| " + ", ".join(f"{v:.3f}" for v in s["max_abs_torque"]) + " N·m")
    print(f"results: {out}/replay.csv, replay.json" + ("" if a.no_figures else ", wheels.png, estimate.png, xy.png")
          + (", replay.mcap" if a.mcap else ""))
    return 0


HANDLERS: dict[str, Any] = {"replay": cmd_replay}
