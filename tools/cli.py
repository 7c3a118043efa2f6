"""The ``omr`` command line (SYSTEM.md contracts): exit 0 success, 1 run failed, 2 bad input; no tracebacks
for user mistakes."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from drivers.bus import BusOpenError
from firmware_py.schema import ConfigError
from hil.errors import HILSetupError

CONTROLLER_NAMES = ("blf-dsc", "quadratic-dsc", "pd")


class UsageError(Exception):
    """A bad argument or input file (exit 2)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omr", description="omni-dsc: BLF neural adaptive DSC for omni robots")
    p.add_argument("--version", action="version", version=f"%(prog)s (omni-dsc) {version()}")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log more (-v: info, -vv: debug, python-can's included); default: warnings only")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="closed-loop numerical simulation (no CAN)")
    s.add_argument("--config", type=Path, default=None, help="YAML config (default: embedded paper scenario)")
    s.add_argument("--controller", choices=(*CONTROLLER_NAMES, "all"), default="all")
    s.add_argument("--out", type=Path, default=Path("out/sim"), help="output folder (default out/sim)")
    s.add_argument("--duration", type=float, default=None, help="run length [s] (default: sim.horizon)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")

    c = sub.add_parser("check-config", help="validate a config file; exit 0 or 2")
    c.add_argument("file", type=Path)

    d = sub.add_parser("describe-config", help="print the configuration reference (Markdown), or its JSON Schema")
    d.add_argument("--json-schema", action="store_true",
                   help="print a JSON Schema of config files instead (for editors: yaml-language-server)")

    pl = sub.add_parser("plot", help="redraw the figures of a run folder from its trace.csv files")
    pl.add_argument("dir", type=Path, help="DIR/<controller>/trace.csv (as written by omr sim), or one run folder")
    pl.add_argument("--config", type=Path, default=None,
                    help="bounds from this config (default: bounds.json beside each trace, else embedded paper)")

    from tools import cli_hil, cli_replay, cli_tune

    cli_hil.add_parsers(sub)
    cli_replay.add_parsers(sub)
    cli_tune.add_parsers(sub)
    return p


def version() -> str:
    """The installed distribution's version (pyproject.toml is the one owner)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("omni-dsc")
    except PackageNotFoundError:
        return "unknown (not installed: run `pip install -e .`)"


#: loggers quieter than the rest: python-can's socketcand client warns on every TCP read that splits a frame
#: ("Got incomplete message"), normal on a stream socket and noise on a user's console
_QUIET_LOGGERS = {"can.interfaces.socketcand.socketcand": logging.ERROR}


def setup_logging(verbosity: int = 0) -> None:
    """stdlib logging for the ``omr`` process (library modules only ever call ``logging.getLogger``)."""
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="omr: %(levelname)s: %(name)s: %(message)s", stream=sys.stderr,
                        force=True)
    if verbosity < 2:
        for name, lvl in _QUIET_LOGGERS.items():
            logging.getLogger(name).setLevel(lvl)


def _load(path: Path | None):  # -> Config
    from firmware_py.config import load_config

    return load_config(path)


def cmd_sim(a: argparse.Namespace) -> int:
    from hil.sim import simulate, write_run

    if a.duration is not None and not a.duration > 0:
        raise UsageError(f"--duration: must be > 0 s, got {a.duration:g}")
    cfg = _load(a.config)
    names = CONTROLLER_NAMES if a.controller == "all" else (a.controller,)
    results = []
    for name in names:
        res = simulate(cfg, name, a.duration)
        folder = write_run(res, a.out, cfg.sim.trace_every)
        results.append((res, folder))
    if not a.no_figures:
        from tools import effort_figures, figures

        for res, folder in results:
            figures.run_figures(cfg, res, folder)
            effort_figures.from_sim(folder, cfg, res)
        if len(results) > 1:
            figures.comparison_figures(cfg, [r for r, _ in results], a.out)
    print(summary_table([r.metrics for r, _ in results]))
    print(effort_table([r.metrics for r, _ in results]))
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


def effort_table(ms: Sequence[dict]) -> str:
    """The ``effort`` blocks of metrics dicts, one row per run (after ``metrics.transient_s``)."""

    def v3(x: Sequence[float | None] | None, fmt: str, k: float = 1.0) -> str:
        return " ".join("   —  " if e is None else fmt % (k * e) for e in (x or [None] * 3))

    if not ms or "effort" not in ms[0]:
        return ""
    tr = ms[0]["effort"]["transient_s"]
    head = (f"{'effort t>' + format(tr, 'g') + ' s':<14} {'tau rms N·m (wheels)':<24} {'Σ|Δτ| per s N·m/s':<26} "
            f"{'at ±tau_max %':<23} {'rho_hat end':>11}")
    rows = [head, "-" * len(head)]
    for m in ms:
        e = m["effort"]
        rho = e.get("rho_hat_final")
        rows.append(f"{m['controller']:<14} {v3(e['tau_rms'], '%6.3f'):<24} {v3(e['tv_rate'], '%8.2f'):<26} "
                    f"{v3(e['saturation_fraction'], '%6.2f', 100.0):<23} "
                    f"{'—' if rho is None else format(rho, '.4g'):>11}")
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
    from firmware_py.schema import describe, json_schema

    if a.json_schema:
        import json

        print(json.dumps(json_schema(Config, "omni-dsc configuration"), indent=2, ensure_ascii=False))
        return 0
    print(describe(Config))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``omr`` console script."""
    parser = _parser()
    a = parser.parse_args(argv)  # bad arguments: argparse prints usage and exits 2
    setup_logging(a.verbose)
    from tools import cli_hil, cli_replay, cli_tune

    handlers = {"sim": cmd_sim, "check-config": cmd_check_config, "describe-config": cmd_describe_config,
                "plot": cmd_plot, **cli_hil.HANDLERS, **cli_replay.HANDLERS, **cli_tune.HANDLERS}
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
    except HILSetupError as e:  # drives absent / not ready: the run could not start
        print(f"omr {a.cmd}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("omr: interrupted", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
