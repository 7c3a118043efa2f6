"""The command line against bad input and bad endings (issue 10): exit 2 with one clear message and no traceback
for a user mistake; exit 1 with the results so far, complete, for a run that did not complete.

The "before" of each case (main at e53f85d) is in the issue and the branch's report: tracebacks (OverflowError,
numpy's MemoryError, AssertionError, NotADirectoryError), exit 0 on a duplicated key, "use --bus virtual" for
``omr run``, "invalid configuration (config)" over a fault file's problems, ``omr sim`` killed by SIGTERM.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py.metrics import TRACE_COLUMNS
from firmware_py.results import LOCK_NAME, OutputFolder
from tools.cli import main

ROOT = Path(__file__).resolve().parents[1]


def as_from_a_terminal() -> None:
    """In the child: the default dispositions a command started from a terminal has (the test runner may have
    been started in the background, where SIGINT is ignored and stays ignored in children; omr respects that)."""
    for s_ in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s_, signal.SIG_DFL)
SHORT = "sim:\n  horizon: 0.3\n"


def _run(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err, out + err
    return rc, out, err


def _cfg(tmp_path: Path, text: str = SHORT, name: str = "c.yaml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# ---- durations, every command that takes one ------------------------------------------------------


@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "1e300", "1e-4", "0", "-2"])
@pytest.mark.parametrize("cmd", ["sim", "hil", "run", "plant"])
def test_bad_durations_are_exit_2_before_anything_runs(capsys, tmp_path: Path, cmd: str, value: str) -> None:
    cfg = _cfg(tmp_path, SHORT + "bus:\n  interface: socketcan\n  channel: can0\n" if cmd == "run" else SHORT)
    extra = {"sim": ["--controller", "pd", "--no-figures", "--out", str(tmp_path / "o")],
             "hil": ["--no-figures", "--out", str(tmp_path / "o")],
             "run": ["--out", str(tmp_path / "o")],
             "plant": ["--bus", "virtual", "--channel", "x"]}[cmd]
    if cmd == "plant" and value == "1e300":
        value = "1e10"  # over threading.TIMEOUT_MAX (9.2e9 s): the plant's stop timer could not wait that long
    t0 = time.monotonic()
    rc, _out, err = _run(capsys, [cmd, "--config", cfg, f"--duration={value}", *extra])
    assert rc == 2, err
    assert err.startswith("omr: --duration: ") and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()  # refused before the output folder or a bus was touched
    assert time.monotonic() - t0 < 10.0


# ---- configs that validate but cannot run ---------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [
    ("loop:\n  telemetry_rows: 9007199254740992\n", "loop.telemetry_rows: 9007199254740992 rows: omr hil would need"),
    ("sim:\n  horizon: 86400\n  Ts: 0.00001\n", "sim.horizon: 86400 s at sim.Ts = 1e-05 s: omr sim would need"),
    ("motors:\n  odrive:\n    node_ids: [62, 63, 64]\n", "motors.odrive.node_ids[2]: node id 64 cannot be addressed"),
    ("motors:\n  protocol: dji\n  dji:\n    node_ids: [7, 8, 9]\n", "motors.dji.node_ids[2]: ESC id 9 cannot be"),
    ("sim:\n  trace_every: 0\n", "sim.trace_every: must be >= 1, got 0\n"),
])
def test_check_config_rejects_what_a_run_would_fail_on(capsys, tmp_path: Path, text: str, expected: str) -> None:
    cfg = _cfg(tmp_path, text)
    rc, _out, err = _run(capsys, ["check-config", cfg])
    assert rc == 2 and err.startswith(f"omr: invalid configuration ({cfg}):\n  ") and expected in err, err


def test_sim_and_hil_refuse_the_same_configs_before_allocating(capsys, tmp_path: Path) -> None:
    rows = _cfg(tmp_path, "loop:\n  telemetry_rows: 9007199254740992\n")
    rc, _out, err = _run(capsys, ["hil", "--config", rows, "--out", str(tmp_path / "o"), "--duration", "0.2"])
    assert rc == 2 and "loop.telemetry_rows: 9007199254740992 rows: omr hil would need" in err, err
    huge = _cfg(tmp_path, "sim:\n  horizon: 86400\n  Ts: 0.00001\n", "h.yaml")
    rc, _out, err = _run(capsys, ["sim", "--config", huge, "--out", str(tmp_path / "o"), "--controller", "pd"])
    assert rc == 2 and "omr sim would need about" in err, err
    rc, _out, err = _run(capsys, ["sim", "--out", str(tmp_path / "o"), "--duration", "80000"])
    assert rc == 2 and err.startswith("omr: --duration 80000 s at sim.Ts = 0.001 s: omr sim would need"), err
    assert not (tmp_path / "o").exists()


# ---- YAML abuse at the command line (the reader itself: test_yaml_reader.py) -------------------------


def test_yaml_problems_are_exit_2(capsys, tmp_path: Path) -> None:
    for text, expected in (("sim:\n  Ts: 1e-3\n", "write 1.0e-3"), ("", "is empty"),
                           ("sim:\n  Ts: 0.002\n  Ts: 0.01\n", "sim.Ts: key given twice (line 2 and line 3)")):
        rc, _out, err = _run(capsys, ["check-config", _cfg(tmp_path, text)])
        assert rc == 2 and expected in err, err


def test_fault_file_problems_are_headed_as_such(capsys, tmp_path: Path) -> None:
    faults = _cfg(tmp_path, "loss:\n  rate: 2\n", "f.yaml")
    rc, _out, err = _run(capsys, ["hil", "--config", _cfg(tmp_path), "--faults", faults, "--out", str(tmp_path / "o")])
    assert rc == 2 and err.startswith(f"omr: invalid fault file ({faults}):\n"), err
    assert "invalid configuration" not in err


# ---- output folders -------------------------------------------------------------------------------------


@pytest.mark.parametrize("cmd", ["sim", "hil"])
def test_out_that_is_a_file_is_refused_before_the_run(capsys, tmp_path: Path, cmd: str) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    argv = [cmd, "--config", _cfg(tmp_path), "--out", str(f), "--no-figures"] + (
        ["--controller", "pd"] if cmd == "sim" else [])
    rc, out, err = _run(capsys, argv)
    assert rc == 2 and err == f"omr {cmd}: --out {f}: is a file, not a folder; choose a folder name\n", err
    assert out == ""  # nothing was simulated first


def test_a_second_run_into_a_locked_folder_is_refused(capsys, tmp_path: Path) -> None:
    out = tmp_path / "o"
    with OutputFolder(out):  # a run in progress (this process; a second process is in test_results)
        rc, _o, err = _run(capsys, ["sim", "--controller", "pd", "--no-figures", "--out", str(out),
                                    "--config", _cfg(tmp_path)])
    assert rc == 2 and "another omr run is writing its results here" in err, err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


def test_rerun_replaces_the_earlier_results_whole(capsys, tmp_path: Path) -> None:
    out = tmp_path / "o"
    cfg = _cfg(tmp_path)
    (out / "pd").mkdir(parents=True)
    (out / "pd" / "torque.png").write_bytes(b"an earlier run's figure")
    (out / "compare_xy.png").write_bytes(b"an earlier comparison")
    rc, _o, _e = _run(capsys, ["sim", "--controller", "pd", "--no-figures", "--out", str(out), "--config", cfg])
    assert rc == 0
    assert sorted(p.name for p in (out / "pd").iterdir()) == ["metrics.json", "trace.csv"]
    assert not (out / "compare_xy.png").exists()


# ---- full disk while the results are written -----------------------------------------------------------


def test_enospc_while_writing_names_the_file_and_leaves_no_partial(capsys, tmp_path: Path, monkeypatch) -> None:
    real = os.fsync

    def fsync(fd: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}").endswith("trace.partial.csv"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    out = tmp_path / "o"
    rc, _o, err = _run(capsys, ["sim", "--controller", "pd", "--no-figures", "--out", str(out),
                                "--config", _cfg(tmp_path)])
    assert rc == 1 and err.startswith(f"omr sim: {out / 'pd' / 'trace.csv'}: no space left on the device"), err
    assert sorted(p.name for p in (out / "pd").iterdir()) == ["metrics.json"]
    json.loads((out / "pd" / "metrics.json").read_text())


def _tmpfs(tmp_path: Path, size: str) -> Path:
    d = tmp_path / "mnt"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    return d


def _fill(d: Path, leave: int = 0) -> None:
    """Another process takes the free space of ``d``'s file system but ``leave`` bytes."""
    st = os.statvfs(d)
    left = st.f_bavail * st.f_frsize - leave
    with open(d / "filler", "wb", buffering=0) as fh:
        for chunk in (65536, 4096, 1):
            try:
                while left >= chunk:
                    fh.write(b"\0" * chunk)
                    left -= chunk
            except OSError:
                pass


def test_disk_filled_during_a_sim_on_a_real_tmpfs(capsys, tmp_path: Path, monkeypatch) -> None:
    import hil.sim

    d = _tmpfs(tmp_path, "4m")
    try:
        real = hil.sim.simulate

        def simulate_then_fill(*a, **k):
            res = real(*a, **k)
            _fill(d)
            return res

        monkeypatch.setattr(hil.sim, "simulate", simulate_then_fill)
        out = d / "o"
        rc, _o, err = _run(capsys, ["sim", "--controller", "pd", "--no-figures", "--out", str(out),
                                    "--duration", "5"])
        assert rc == 1 and f"{out / 'pd'}/" in err and "no space left on the device" in err, err
        left = sorted(p.name for p in (out / "pd").iterdir())
        assert all("partial" not in n for n in left) and "trace.csv" not in left, left
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def test_can_log_on_a_disk_filled_during_hil_leaves_complete_metrics(capsys, tmp_path: Path, monkeypatch) -> None:
    from firmware_py.loop import ControlLoop  # the loop of the runtime omr hil wraps

    d = _tmpfs(tmp_path, "4m")
    try:
        real = ControlLoop.run

        def fill_then_run(self, duration, *a, **kw):
            _fill(d, leave=200_000)  # the CAN log (ASC, ≈ 60 B × 6000 frames/s) takes the rest mid-run
            return real(self, duration, *a, **kw)

        monkeypatch.setattr(ControlLoop, "run", fill_then_run)
        out = d / "o"
        rc, _o, err = _run(capsys, ["hil", "--config", _cfg(tmp_path, "sim:\n  horizon: 1.0\n"), "--no-figures",
                                    "--out", str(out), "--log-format", "asc"])
        assert rc == 1, err
        assert f"omr hil: {out / 'blf-dsc' / 'can.asc'}: no space left on the device" in err, err
        folder = out / "blf-dsc"
        m = json.loads((folder / "metrics.json").read_text())  # complete: the failed log's space was freed
        assert m["steps"] == 1000 and m["can"]["log_error"].startswith(str(folder / "can.asc"))
        lines = (folder / "trace.csv").read_text().splitlines()
        assert len(lines) == 1 + 100 and all(len(x.split(",")) == len(lines[0].split(",")) for x in lines)
        assert sorted(p.name for p in folder.iterdir()) == ["metrics.json", "trace.csv"]
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


# ---- messages that mislead ---------------------------------------------------------------------------------


def test_run_without_socketcan_does_not_advise_an_option_it_lacks(capsys, tmp_path: Path, monkeypatch) -> None:
    import drivers.bus

    real = can.Bus

    def no_af_can(*a, **k):
        if k.get("interface") == "socketcan":
            raise OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
        return real(*a, **k)

    monkeypatch.setattr(drivers.bus.can, "Bus", no_af_can)
    robot = _cfg(tmp_path, SHORT + "bus:\n  interface: socketcan\n  channel: can0\n")
    rc, _o, err = _run(capsys, ["run", "--config", robot, "--out", str(tmp_path / "o"), "--duration", "0.2"])
    assert rc == 2 and err.startswith("omr run: this kernel has no SocketCAN"), err
    assert "--bus" not in err and "robot computer" in err
    rc, _o, err = _run(capsys, ["hil", "--config", _cfg(tmp_path), "--bus", "socketcan", "--channel", "vcan0",
                                "--out", str(tmp_path / "o2"), "--duration", "0.2"])
    assert rc == 2 and "use --bus virtual or socketcand here" in err, err


# ---- signals end omr sim in order --------------------------------------------------------------------------


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_sim_on_a_signal_exits_1_with_the_results_so_far(tmp_path: Path, sig: str) -> None:
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "firmware_py", "sim", "--controller", "blf-dsc", "--no-figures", "--out", str(out),
           "--duration", "600"]  # ≈ 20 s of work: the signal comes long before the end
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=as_from_a_terminal)
    try:
        t0 = time.monotonic()
        while not (out / LOCK_NAME).exists() and time.monotonic() - t0 < 30:  # the folder is locked: running
            time.sleep(0.05)
        time.sleep(1.0)
        proc.send_signal(getattr(signal, sig))
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = stderr.decode()
    assert proc.returncode == 1, err
    assert "Traceback" not in err and f"interrupted by {sig}" in err, err
    folder = out / "blf-dsc"
    m = json.loads((folder / "metrics.json").read_text())
    assert m["stopped"] is True and m["stop_reason"] == "signal" and m["stop_detail"] == sig
    assert 0 < m["steps"] < 600_000
    rows = np.loadtxt(folder / "trace.csv", delimiter=",", skiprows=1, ndmin=2)
    assert rows.shape == (-(-m["steps"] // 10), len(TRACE_COLUMNS) + 25)  # every 10th step, whole rows
    assert sorted(p.name for p in folder.iterdir()) == ["metrics.json", "trace.csv"]
    assert "blf-dsc" in stdout.decode()
