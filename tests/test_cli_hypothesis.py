"""Property: whatever config, arguments and signal a user throws at ``omr``, it ends with exit 0, 1 or 2, prints
no traceback, and leaves its results either complete or absent (issue 10, "Must show").

Generated: configs mixing valid values with the classes of bad ones the issue lists (YAML-1.1 strings, huge
rings and horizons, unaddressable node ids, duplicated keys, empty files), the commands check-config / sim / hil
with good and bad ``--duration`` and ``--out`` (a file, under a file); in-process through ``tools.cli.main``,
and a few as processes that get SIGINT/SIGTERM/SIGHUP at a random moment. Runs are kept short (horizons under
a second, --no-figures) so that the whole file takes well under a minute.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def as_from_a_terminal() -> None:
    """In the child: the default dispositions a command started from a terminal has (the test runner may have
    been started in the background, where SIGINT is ignored and stays ignored in children; omr respects that)."""
    for s_ in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s_, signal.SIG_DFL)
#: a signal later than this after the start reaches omr's own handlers (Python starts in ≈ 30 ms; loose for a
#: loaded machine)
STARTUP_S = 0.5
METRICS_KEYS = {"controller", "duration_s", "steps", "max_state_ratio", "violation_time_s", "max_abs_torque",
                "max_abs_demand", "rms_error", "final_rms_error", "saturation_fraction"}

_bad_number = st.sampled_from(["1e-3", float("inf"), float("nan"), -1, 0, 2**53, "x"])
_sim = st.fixed_dictionaries({}, optional={
    "horizon": st.one_of(st.sampled_from([0.05, 0.2, 0.4]), _bad_number),
    "Ts": st.one_of(st.sampled_from([0.001, 0.002, 0.01]), _bad_number),
    "trace_every": st.one_of(st.sampled_from([1, 3, 10]), st.sampled_from([0, -1, 2**60])),
})
_loop = st.fixed_dictionaries({}, optional={
    "telemetry_rows": st.sampled_from([100, 1000, 50, 2**53, 9007199254740992]),
})
_motors = st.fixed_dictionaries({}, optional={
    "protocol": st.sampled_from(["odrive", "dji", "canopen"]),
    "odrive": st.fixed_dictionaries({"node_ids": st.sampled_from([[0, 1, 2], [61, 62, 63], [62, 63, 64], [1, 1, 2]])}),
    "dji": st.fixed_dictionaries({"node_ids": st.sampled_from([[1, 2, 3], [6, 7, 8], [7, 8, 9], [0, 1, 2]])}),
    "max_wheel_speed": st.sampled_from([50.0, 0.5, -1.0]),
})
_config = st.fixed_dictionaries({}, optional={"sim": _sim, "loop": _loop, "motors": _motors,
                                               "limits": st.fixed_dictionaries({"memory_mb": st.sampled_from(
                                                   [16, 4096])})})
_text_tweak = st.sampled_from(["", "empty", "duplicate", "alias", "garbage"])
_duration = st.one_of(st.none(), st.sampled_from(["0.1", "0.25", "inf", "nan", "0", "1e-5", "1e300", "-1"]))
_out = st.sampled_from(["fresh", "fresh", "fresh", "file", "under-file"])


def _write_config(d: Path, data: dict, tweak: str) -> Path:
    text = yaml.safe_dump(data, sort_keys=False) if data else "{}\n"
    if tweak == "empty":
        text = "# nothing\n"
    elif tweak == "duplicate":
        text = "sim:\n  horizon: 0.2\n  horizon: 0.3\n" + text
    elif tweak == "alias":
        text = "constraints:\n  tau_max: &t [1.0, 1.0, 1.0]\n  tau_min: *t\n" + (text if "constraints" not in text
                                                                                   else "")
    elif tweak == "garbage":
        text += "\n  : [\n"
    p = d / "cfg.yaml"
    p.write_text(text, encoding="utf-8")
    return p


def _out_path(d: Path, kind: str) -> Path:
    if kind == "fresh":
        return d / "out"
    f = d / "afile"
    f.write_text("not a folder")
    return f if kind == "file" else f / "out"


def _check_outputs(root: Path, rc: int) -> None:
    """Every result file present is complete; nothing half-written; nothing at all after a refusal."""
    if not root.is_dir():
        return
    files = [p for p in root.rglob("*") if p.is_file() and p.name != ".omr.lock"]
    assert not [p for p in files if "partial" in p.name], files
    if rc == 2:
        assert files == [], files  # bad input is found before anything is written
    for p in files:
        if p.name == "metrics.json":
            m = json.loads(p.read_text())
            assert METRICS_KEYS <= set(m), sorted(m)
        elif p.name == "trace.csv":
            raw = p.read_bytes()
            assert raw.endswith(b"\n")
            lines = raw.decode().splitlines()
            width = len(lines[0].split(","))
            assert len(lines) >= 2 and all(len(x.split(",")) == width for x in lines), p
    for folder in {p.parent for p in files if p.name in ("metrics.json", "trace.csv")}:
        # a run folder has both, or (a full disk, not generated here) neither
        assert (folder / "metrics.json").is_file() and (folder / "trace.csv").is_file(), folder


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                  HealthCheck.too_slow])
@given(data=_config, tweak=_text_tweak, cmd=st.sampled_from(["check-config", "sim", "sim", "hil"]),
       controller=st.sampled_from(["pd", "blf-dsc", "all"]), duration=_duration, out_kind=_out)
def test_cli_in_process_exits_0_1_2_without_traceback(tmp_path_factory, capsys, data: dict, tweak: str, cmd: str,
                                                      controller: str, duration: str | None, out_kind: str) -> None:
    d = tmp_path_factory.mktemp("cli")
    cfg = _write_config(d, data, tweak)
    out = _out_path(d, out_kind)
    if cmd == "check-config":
        argv = ["check-config", str(cfg)]
    else:
        argv = [cmd, "--config", str(cfg), "--out", str(out), "--no-figures"]
        argv += ["--controller", controller if cmd == "sim" else "pd" if controller == "all" else controller]
        if duration is not None:
            argv.append(f"--duration={duration}")
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own exit for a malformed command line
        rc = e.code
    stdout, stderr = capsys.readouterr()
    assert rc in (0, 1, 2), (argv, rc, stderr)
    assert "Traceback" not in stdout + stderr, stderr
    if rc == 2:
        assert stderr.strip(), "a refusal says why"
    if cmd != "check-config" and out_kind == "fresh":
        _check_outputs(out, rc)


@pytest.mark.slow
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sig=st.sampled_from(["SIGINT", "SIGTERM", "SIGHUP"]), delay=st.floats(0.0, 2.5),
       cmd=st.sampled_from(["sim", "hil"]), controller=st.sampled_from(["pd", "blf-dsc", "all"]))
def test_cli_signalled_at_any_moment_leaves_results_complete_or_absent(tmp_path_factory, sig: str, delay: float,
                                                                       cmd: str, controller: str) -> None:
    d = tmp_path_factory.mktemp("sig")
    out = d / "out"
    argv = [cmd, "--out", str(out), "--no-figures", "--duration", "20" if cmd == "sim" else "3"]
    argv += ["--controller", controller if cmd == "sim" else ("pd" if controller == "all" else controller)]
    proc = subprocess.Popen([sys.executable, "-m", "firmware_py", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, preexec_fn=as_from_a_terminal)
    try:
        time.sleep(delay)  # anywhere: during the imports, the checks, the run or the writing of the results
        proc.send_signal(getattr(signal, sig))
        _stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = stderr.decode()
    # a signal in the first moments, before the interpreter has installed any handler, ends the process by the
    # signal itself (nothing can catch it there); results are then absent. Once omr's main runs, never.
    if proc.returncode < 0:
        assert delay < STARTUP_S, (proc.returncode, delay, err)
        assert not out.exists() or not [p for p in out.rglob("*") if p.is_file() and p.name != ".omr.lock"]
        return
    assert proc.returncode in (0, 1, 2), (proc.returncode, err)
    assert "Traceback" not in err, err
    _check_outputs(out, proc.returncode)
