"""The ``omr`` command line (SYSTEM.md contracts): exit 0 success, 1 run failed, 2 bad input; no tracebacks
for user mistakes."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from drivers.bringup import StartupError
from drivers.bus import BusOpenError
from firmware_py.controllers import CONTROLLERS
from firmware_py.schema import ConfigError
from hil.errors import HILSetupError
from tools.errors import UsageError

#: the controllers, in the registry's order (the paper's: eq. 26, eq. 47, PD)
CONTROLLER_NAMES = tuple(CONTROLLERS)

__all__ = ["UsageError", "main", "summary_table"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omr", description="omni-dsc: BLF neural adaptive DSC for omni robots")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="closed-loop numerical simulation (no CAN)")
    s.add_argument("--config", type=Path, default=None, help="YAML config (default: embedded paper scenario)")
    s.add_argument("--controller", choices=(*CONTROLLER_NAMES, "all"), default="all")
    s.add_argument("--out", type=Path, default=Path("out/sim"), help="output folder (default out/sim)")
    s.add_argument("--duration", type=float, default=None, help="run length [s] (default: sim.horizon)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress line (there is none when not on a terminal)")

    c = sub.add_parser("check-config", help="validate a config file; exit 0 or 2")
    c.add_argument("file", type=Path)

    d = sub.add_parser("describe-config", help="print the configuration reference (Markdown)")
    d.set_defaults()

    pl = sub.add_parser("plot", help="redraw the figures of a run folder from its trace.csv files")
    pl.add_argument("dir", type=Path, help="DIR/<controller>/trace.csv (as written by omr sim), or one run folder")
    pl.add_argument("--config", type=Path, default=None,
                    help="bounds from this config (default: bounds.json beside each trace, else embedded paper)")

    from tools import cli_hil, cli_robot

    cli_hil.add_parsers(sub)
    cli_robot.add_parsers(sub)
    return p


def _load(path: Path | None):  # -> Config
    from firmware_py.config import load_config

    return load_config(path)


def cmd_sim(a: argparse.Namespace) -> int:
    from hil.sim import simulate, write_run

    if a.duration is not None and not a.duration > 0:
        raise UsageError(f"--duration: must be > 0 s, got {a.duration:g}")
    from firmware_py.status import Progress, StatusLine, progress_mode

    cfg = _load(a.config)
    names = CONTROLLER_NAMES if a.controller == "all" else (a.controller,)
    results = []
    progress = Progress()
    with StatusLine(progress, mode=progress_mode(quiet=a.quiet), period_s=0.5, prefix="omr sim: "):
        for j, name in enumerate(names):
            progress.start(0, f"{name} ({j + 1}/{len(names)})")
            res = simulate(cfg, name, a.duration, progress=progress)
            folder = write_run(res, a.out, cfg.sim.trace_every)
            results.append((res, folder))
    if not a.no_figures:
        from tools import figures

        for res, folder in results:
            figures.run_figures(cfg, res, folder)
        if len(results) > 1:
            figures.comparison_figures(cfg, [r for r, _ in results], a.out)
    print(summary_table([r.metrics for r, _ in results]))
    for res, folder in results:
        print(f"{res.controller}: {folder}/metrics.json, trace.csv" + ("" if a.no_figures else ", *.png"))
    if not a.no_figures and len(results) > 1:
        print(f"comparison figures: {a.out}/compare_*.png")
    failed = [r for r, _ in results if r.stopped]
    for r in failed:
        print(f"{r.controller}: SAFE STOP at t = {r.t[-1]:.3f} s: {r.stop_reason}", file=sys.stderr)
    return 1 if failed else 0


def summary_table(ms: Sequence[dict]) -> str:
    """A short fixed-width summary of metrics dicts (one row per controller)."""

    def v3(x: Sequence[float | None], fmt: str) -> str:
        return " ".join(fmt % (float("nan") if e is None else e) for e in x)

    head = (
        f"{'controller':<14} {'max |x2|/kc2 (vx vy w)':<24} {'x2 viol s':>9} {'max|tau| N·m':<17} "
        f"{'max|v| N·m':<20} {'final rms err (mm/mrad)':<24}"
    )
    rows = [head, "-" * len(head)]
    for m in ms:
        fe = [1000 * (e or 0.0) for e in m["final_rms_error"]]
        rows.append(
            f"{m['controller']:<14} {v3(m['max_state_ratio']['x2'], '%6.2f'):<24} "
            f"{m['violation_time_s']['x2']:>9.3f} {v3(m['max_abs_torque'], '%5.2f'):<17} "
            f"{v3(m['max_abs_demand'], '%6.2f'):<20} {v3(fe, '%7.2f'):<24}"
        )
    return "\n".join(rows)


def cmd_check_config(a: argparse.Namespace) -> int:
    from firmware_py.config import warnings_for

    cfg = _load(a.file)
    for w in warnings_for(cfg):
        print(f"warning: {w}")
    print(f"{a.file}: ok")
    return 0


def cmd_plot(a: argparse.Namespace) -> int:
    from tools import figures

    written = figures.plot_dir(a.dir, _load(a.config) if a.config is not None else None)
    for folder, pngs in written.items():
        print(f"{folder}: " + ", ".join(p.name for p in pngs))
    return 0


def cmd_describe_config(a: argparse.Namespace) -> int:
    from firmware_py.config import Config
    from firmware_py.schema import describe

    print(describe(Config))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``omr`` console script."""
    parser = _parser()
    a = parser.parse_args(argv)  # bad arguments: argparse prints usage and exits 2
    from tools import cli_hil, cli_robot

    handlers = {"sim": cmd_sim, "check-config": cmd_check_config, "describe-config": cmd_describe_config,
                "plot": cmd_plot, **cli_hil.HANDLERS, **cli_robot.HANDLERS}
    try:
        return handlers[a.cmd](a)
    except ConfigError as e:
        src = getattr(a, "config", None) or getattr(a, "file", None) or "config"
        print(f"omr: invalid configuration ({src}):", file=sys.stderr)
        for line in e.problems:
            print(f"  {line}", file=sys.stderr)
        return 2
    except UsageError as e:
        print(f"omr: {e}", file=sys.stderr)
        return 2
    except BusOpenError as e:  # the bus named by config/arguments cannot be opened: say how to fix it
        print(f"omr {a.cmd}: {e}", file=sys.stderr)
        return 2
    except StartupError as e:  # the drives could not be brought up: the run did not start
        print(f"omr {a.cmd}: the drives could not be brought up ({len(e.problems)} problem"
              f"{'s' if len(e.problems) != 1 else ''}); nothing was left armed:", file=sys.stderr)
        for line in e.problems:
            print(f"  {line}", file=sys.stderr)
        return 1
    except HILSetupError as e:  # the plant side of a HIL run could not be set up (hub, plant process)
        print(f"omr {a.cmd}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("omr: interrupted", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
