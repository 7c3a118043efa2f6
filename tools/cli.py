"""The ``omr`` command line (SYSTEM.md contracts): exit 0 success, 1 run failed, 2 bad input; no tracebacks
for user mistakes."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from tools.errors import UsageError  # a leaf module (figures and the subcommands raise it too)

# everything of the project is imported lazily: main() installs its signal handlers within moments of the
# start (drivers/ alone imports python-can, ~0.15 s); the parser, built after, reads the registries
if TYPE_CHECKING:
    from drivers.bus import BusOpenError
    from firmware_py.config import Config

__all__ = ["UsageError", "controller_names", "main", "summary_table"]


def controller_names() -> tuple[str, ...]:
    """The controllers, in the registry's order (the paper's: eq. 26, eq. 47, PD)."""
    from firmware_py.controllers import CONTROLLERS

    return tuple(CONTROLLERS)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omr", description="omni-dsc: BLF neural adaptive DSC for omni robots")
    p.add_argument("--version", action="version", version=f"%(prog)s (omni-dsc) {version()}")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="log more (-v: info, -vv: debug, python-can's included); default: warnings only")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    s = sub.add_parser("sim", help="closed-loop numerical simulation (no CAN)")
    s.add_argument("--config", type=Path, default=None, help="YAML config (default: embedded paper scenario)")
    s.add_argument("--controller", choices=(*controller_names(), "all"), default="all")
    s.add_argument("--out", type=Path, default=Path("out/sim"), help="output folder (default out/sim)")
    s.add_argument("--duration", type=float, default=None, help="run length [s] (default: sim.horizon)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress line (there is none when not on a terminal)")

    c = sub.add_parser("check-config", help="validate a config file; exit 0 or 2")
    c.add_argument("file", type=Path)

    d = sub.add_parser("describe-config", help="print the configuration reference (Markdown), or its JSON Schema")
    d.add_argument("--json-schema", action="store_true",
                   help="print a JSON Schema of config files instead (for editors: yaml-language-server)")

    pl = sub.add_parser("plot", help="redraw the figures of a run folder from its trace.csv files")
    pl.add_argument("dir", type=Path, help="DIR/<controller>/trace.csv (as written by omr sim), or one run folder")
    pl.add_argument("--config", type=Path, default=None,
                    help="bounds from this config (default: bounds.json beside each trace, else embedded paper)")

    from tools import cli_hil, cli_replay, cli_robot, cli_tune

    cli_hil.add_parsers(sub)
    cli_replay.add_parsers(sub)
    cli_robot.add_parsers(sub)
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


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to ``sys.stderr`` as it is when a record is emitted, not the stream of when logging was set up.

    ``basicConfig(stream=sys.stderr)`` keeps the stream object of that moment: when ``main()`` runs where
    sys.stderr is replaced for a while (pytest's capture, a caller redirecting it), a record logged later — by a
    daemon thread, at interpreter exit (the socketcand hub's session threads) — went to that stream, closed by
    then, and logging printed "--- Logging error --- ValueError: I/O operation on closed file" instead.
    (As the stdlib's own last-resort handler does.)
    """

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self):  # type: ignore[no-untyped-def]
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # type: ignore[no-untyped-def]
        pass  # (StreamHandler.__init__ and setStream assign it; the current sys.stderr is always used)


def setup_logging(verbosity: int = 0) -> None:
    """stdlib logging for the ``omr`` process (library modules only ever call ``logging.getLogger``)."""
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="omr: %(levelname)s: %(name)s: %(message)s",
                        handlers=[_StderrHandler()], force=True)
    if verbosity < 2:
        for name, lvl in _QUIET_LOGGERS.items():
            logging.getLogger(name).setLevel(lvl)


def _load(path: Path | None):  # -> Config
    from firmware_py.config import load_config

    return load_config(path)


def cmd_sim(a: argparse.Namespace) -> int:
    from firmware_py.resources import output_bytes
    from firmware_py.results import OutputFolder, clear_outputs
    from firmware_py.status import Progress, StatusLine, progress_mode
    from hil.sim import simulate, write_run

    cfg = _load(a.config)
    names = controller_names() if a.controller == "all" else (a.controller,)
    figures_on = not a.no_figures
    check_run(cfg, "sim", a.duration, controllers=len(names), figures=figures_on)
    if figures_on:
        from tools import figures

        figures._figure_class()  # matplotlib missing: say so now, not after the simulation
    need = output_bytes(cfg, "sim", a.duration, controllers=len(names), figures=figures_on)
    results = []
    stop = threading.Event()
    progress = Progress()
    monitor = StatusLine(progress, mode=progress_mode(quiet=a.quiet), period_s=0.5, prefix="omr sim: ")
    with OutputFolder(a.out, need), stop_on_signals(stop) as caught:
        for j, name in enumerate(names):
            if stop.is_set():
                break
            progress.start(0, f"{name} ({j + 1}/{len(names)})")
            with monitor:
                res = simulate(cfg, name, a.duration, stop=stop, progress=progress)
            if res.stop_reason == "signal":
                res.metrics["stop_detail"] = caught[0] if caught else "signal"
            clear_outputs(a.out / res.controller)  # the earlier run's files never sit beside this one's
            clear_outputs(a.out, ("compare_*.png",))
            folder = write_run(res, a.out, cfg.sim.trace_every)
            results.append((res, folder))
        drawn = []
        if figures_on:
            from tools import effort_figures, figures

            for res, folder in results:
                if stop.is_set():
                    break
                figures.run_figures(cfg, res, folder)
                effort_figures.from_sim(folder, cfg, res)  # torque at full rate: zoom + spectrum (issue 7)
                drawn.append(folder)
            if len(results) > 1 and not stop.is_set():
                figures.comparison_figures(cfg, [r for r, _ in results], a.out)
    print(summary_table([r.metrics for r, _ in results]))
    print(effort_table([r.metrics for r, _ in results]))
    for res, folder in results:
        print(f"{res.controller}: {folder}/metrics.json, trace.csv" + (", *.png" if folder in drawn else ""))
    if figures_on and len(results) > 1 and not stop.is_set():
        print(f"comparison figures: {a.out}/compare_*.png")
    if caught:
        done = ", ".join(r.controller for r, _ in results) or "none"
        print(f"omr sim: interrupted by {caught[0]}: results written so far ({done}) are complete; "
              "the rest was not run", file=sys.stderr)
        return 1
    failed = [r for r, _ in results if r.stopped]
    for r in failed:
        print(f"{r.controller}: SAFE STOP at t = {r.t[-1]:.3f} s: {r.stop_reason}", file=sys.stderr)
    return 1 if failed else 0


#: the signals that end a run in order (results so far written, exit 1); SIGHUP: the terminal went away
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[list[str]]:
    """While the block runs, SIGINT/SIGTERM/SIGHUP set ``stop`` (the run ends at its next step) instead of
    killing the process; yields the list of signal names caught. The previous handlers are restored after."""
    caught: list[str] = []

    def handler(signum: int, _frame: object) -> None:
        caught.append(signal.Signals(signum).name)
        stop.set()

    previous = []
    try:
        for s_ in STOP_SIGNALS:
            if signal.getsignal(s_) is not signal.SIG_IGN:  # ignored by the parent (nohup, `&`): stays so
                previous.append((s_, signal.signal(s_, handler)))
        yield caught
    finally:
        for s_, old in reversed(previous):
            signal.signal(s_, old if old is not None else signal.SIG_DFL)


def check_run(cfg: Config, command: str, duration: float | None, *, controllers: int = 1, figures: bool = True,
              option: str = "--duration") -> None:
    """Before a run allocates anything: ``--duration`` is a sane run length and the memory the run needs
    fits ``limits.memory_mb`` and this machine (UsageError naming the argument, or ConfigError naming the
    config keys, both exit 2)."""
    from firmware_py.resources import duration_problem, memory_estimate, memory_problems
    from firmware_py.schema import ConfigError

    if duration is not None:
        problem = duration_problem(duration, cfg.sim.Ts, option)
        if problem:
            raise UsageError(problem)
    est = memory_estimate(cfg, command, duration, controllers=controllers, figures=figures)
    if duration is not None:
        problems = memory_problems(est, cfg, f"{option} {duration:g} s at sim.Ts = {cfg.sim.Ts:g} s")
        if problems:
            raise UsageError("; ".join(problems))
    else:
        problems = memory_problems(est, cfg)
        if problems:
            raise ConfigError(problems, source=cfg.source)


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
    from firmware_py.resources import memory_estimate, memory_problems
    from firmware_py.schema import ConfigError

    cfg = _load(a.file)
    # what sim / hil / run would fail on before they start: the memory of a run of sim.horizon
    problems = memory_problems(memory_estimate(cfg, "sim", controllers=len(controller_names())), cfg)
    problems += memory_problems(memory_estimate(cfg, "hil"), cfg)
    if problems:
        raise ConfigError(problems, source=str(a.file))
    for w in warnings_for(cfg):
        print(f"warning: {w}")
    print(f"{a.file}: ok")
    return 0


def cmd_plot(a: argparse.Namespace) -> int:
    from firmware_py.results import OutputFolder
    from tools import figures

    cfg = _load(a.config) if a.config is not None else None
    figures._figure_class()  # matplotlib missing: say what to install, first
    runs = figures.find_runs(a.dir)  # (a clear error for a folder without traces, before anything is locked)
    # the lock omr sim/hil hold while they write there: on --out, the parent of each run folder
    folder = a.dir.parent if runs == [a.dir] else a.dir
    with OutputFolder(folder, option="omr plot: folder"):  # figures are written atomically (tools/figures.py)
        written = figures.plot_dir(a.dir, cfg)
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


#: what to do without kernel SocketCAN, by command (drivers.bus gives the cause; the advice depends on where)
_NO_SOCKETCAN_ADVICE = {
    "run": "omr run drives the robot's CAN interface (bus.interface: socketcan, bus.channel e.g. can0): run it on "
           "the robot computer, whose kernel has CAN support (CONFIG_CAN) and the CAN adapter's driver; to try "
           "the controller without the robot, use `omr hil` (virtual bus), or `omr run` against `omr plant` on "
           "vcan0 (README, \"Try it without a robot\")",
    "hil": "use --bus virtual or socketcand here, or run the command inside ../shared/tools/vcan-uml/vcan-uml-run "
           "(a kernel with vcan0)",
    "plant": "use --bus virtual or socketcand here, or run the command inside ../shared/tools/vcan-uml/vcan-uml-run "
             "(a kernel with vcan0)",
}


def bus_error_text(cmd: str, e: BusOpenError) -> str:
    """The bus-open error with advice that fits the command (where the robot is, or how to play one)."""
    advice = _NO_SOCKETCAN_ADVICE.get(cmd) if getattr(e, "kind", "") == "no_socketcan" else None
    return f"{e.problem}: {advice}" if advice else str(e)


class Interrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM/SIGHUP outside a run's own handlers. A subclass, not KeyboardInterrupt itself: CPython
    marks an *exactly* KeyboardInterrupt exception that crosses C-level code run during an import as unhandled,
    and then ends the process with SIGINT (exit −2) even after it was caught and reported."""


#: signals that interrupted the command (an exception they caused, e.g. numpy turning an interrupted import into
#: ImportError, is then reported as the interruption it is)
_interrupted_by: list[str] = []


def _interrupt(signum: int, _frame: object) -> None:
    _interrupted_by.append(signal.Signals(signum).name)
    raise Interrupted(_interrupted_by[-1])


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``omr`` console script."""
    # outside a run's own handlers (set-up, printing), SIGTERM and SIGHUP end the command as Ctrl-C does: the
    # stack unwinds (partial files removed, buses closed) and the exit code is 1, not death by the signal
    _interrupted_by.clear()
    # a signal the parent ignores (SIGHUP under nohup, SIGINT for a background job) stays ignored
    previous = [(s_, signal.signal(s_, _interrupt)) for s_ in STOP_SIGNALS
                if signal.getsignal(s_) is not signal.SIG_IGN]
    logging_was = _logging_state()
    try:
        return _main(argv)
    except KeyboardInterrupt as e:  # while the command line was being read
        print(f"omr: interrupted{f' by {e}' if str(e) else ''}", file=sys.stderr)
        return 1
    except Exception:
        if _interrupted_by:  # an exception the interruption caused (e.g. during an import)
            print(f"omr: interrupted by {_interrupted_by[0]}", file=sys.stderr)
            return 1
        raise
    finally:
        if argv is None:
            # the process's own command: the outcome is decided and written, so a signal from here to the exit
            # is ignored (it would only turn exit 0/1 into death by signal, e.g. -2 from Python's SIGINT exit)
            for s_, _old in previous:
                signal.signal(s_, signal.SIG_IGN)
        else:
            for s_, old in reversed(previous):
                signal.signal(s_, old if old is not None else signal.SIG_DFL)
            # called from Python (tests, a caller's script): its logging as it was, not `omr -vv`'s debug level
            # left on for every thread that logs later (the socketcand hub's session threads, at exit)
            _restore_logging(logging_was)


def _logging_state() -> tuple[list[logging.Handler], int, dict[str, int]]:
    root = logging.getLogger()
    return root.handlers[:], root.level, {n: logging.getLogger(n).level for n in _QUIET_LOGGERS}


def _restore_logging(state: tuple[list[logging.Handler], int, dict[str, int]]) -> None:
    handlers, level, quiet = state
    root = logging.getLogger()
    root.handlers[:] = handlers
    root.setLevel(level)
    for name, lvl in quiet.items():
        logging.getLogger(name).setLevel(lvl)


def _main(argv: Sequence[str] | None) -> int:
    parser = _parser()
    a = parser.parse_args(argv)  # bad arguments: argparse prints usage and exits 2
    setup_logging(a.verbose)
    from tools import cli_hil, cli_replay, cli_robot, cli_tune

    handlers = {"sim": cmd_sim, "check-config": cmd_check_config, "describe-config": cmd_describe_config,
                "plot": cmd_plot, **cli_hil.HANDLERS, **cli_replay.HANDLERS, **cli_robot.HANDLERS,
                **cli_tune.HANDLERS}
    from drivers.bringup import StartupError
    from drivers.bus import BusOpenError
    from firmware_py.results import OutputError
    from firmware_py.schema import ConfigError
    from hil.errors import HILSetupError

    try:
        return handlers[a.cmd](a)
    except ConfigError as e:
        src = e.source or getattr(a, "config", None) or getattr(a, "file", None) or "the embedded default"
        print(f"omr: invalid {e.kind} ({src}):", file=sys.stderr)
        for line in e.problems:
            print(f"  {line}", file=sys.stderr)
        return 2
    except UsageError as e:
        print(f"omr: {e}", file=sys.stderr)
        return 2
    except OutputError as e:  # --out unusable (2, before the run) or results not written (1: full disk…)
        print(f"omr {a.cmd}: {e}", file=sys.stderr)
        return e.exit_code
    except BusOpenError as e:  # the bus named by config/arguments cannot be opened: say how to fix it
        print(f"omr {a.cmd}: {bus_error_text(a.cmd, e)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"omr {a.cmd}: out of memory (the estimate of firmware_py.resources was too low: please report "
              "it with the config)", file=sys.stderr)
        return 1
    except StartupError as e:  # the drives could not be brought up: the run did not start
        print(f"omr {a.cmd}: the drives could not be brought up ({len(e.problems)} problem"
              f"{'s' if len(e.problems) != 1 else ''}); nothing was left armed:", file=sys.stderr)
        for line in e.problems:
            print(f"  {line}", file=sys.stderr)
        return 1
    except HILSetupError as e:  # the plant side of a HIL run could not be set up (hub, plant process)
        print(f"omr {a.cmd}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        print(f"omr: interrupted{f' by {e}' if str(e) else ''}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
