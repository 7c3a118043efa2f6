"""Results complete or clearly absent (issue 10): atomic files, the checked and locked output folder, full disks.

Before: a 64 KiB tmpfs left trace.csv cut mid-row beside a complete metrics.json; the CAN-log thread died of
ENOSPC mid-run and metrics.json was left empty; two runs into one --out mixed their files silently; --out that
is a file or on a read-only file system was a traceback after the simulation. The full-disk cases run on a real
tmpfs where this process may mount one (root, as on this project's machines and CI) and are skipped with the
reason elsewhere; the same paths are also exercised by injecting OSError(ENOSPC) at the write layer.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_py import results
from firmware_py.metrics import TRACE_COLUMNS, read_trace, write_metrics, write_trace
from firmware_py.results import CanLog, OutputError, OutputFolder, atomic_open, partial_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[callable]:
    """mount(size, ro=False) -> a fresh tmpfs folder of that size; unmounted after the test."""
    mounted: list[Path] = []

    def mount(size: str, ro: bool = False) -> Path:
        d = tmp_path / f"mnt{len(mounted)}"
        d.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}" + (",ro" if ro else ""), "tmpfs", str(d)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
        mounted.append(d)
        return d

    yield mount
    for d in reversed(mounted):
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(folder: Path) -> None:
    """Take every free byte of the file system of ``folder``."""
    with open(folder / "filler", "wb", buffering=0) as fh:
        for chunk in (65536, 4096, 1):
            try:
                while True:
                    fh.write(b"\0" * chunk)
            except OSError as e:
                assert e.errno == errno.ENOSPC


def _table(rows: int) -> np.ndarray:
    return np.arange(rows * len(TRACE_COLUMNS), dtype=float).reshape(rows, -1) / 7.0


def test_partial_names_keep_the_format_suffix() -> None:
    assert partial_path(Path("a/can.blf")) == Path("a/can.partial.blf")
    assert partial_path(Path("can.asc.gz")) == Path("can.partial.asc.gz")
    assert partial_path(Path("trace.csv")).name == "trace.partial.csv"
    assert partial_path(Path("LOG")).name == "LOG.partial"


def test_atomic_open_leaves_nothing_on_an_exception(tmp_path: Path) -> None:
    p = tmp_path / "metrics.json"
    p.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_open(p) as fh:
        fh.write("half of the new")
        raise RuntimeError("killed mid-write")
    assert p.read_text() == "old\n"  # the complete old file, untouched
    assert sorted(x.name for x in tmp_path.iterdir()) == ["metrics.json"]


def test_a_file_is_visible_only_once_complete(tmp_path: Path) -> None:
    p = tmp_path / "trace.csv"
    with atomic_open(p) as fh:
        fh.write("t\n")
        assert not p.exists() and partial_path(p).exists()
    assert p.read_text() == "t\n" and not partial_path(p).exists()


def test_enospc_injected_at_the_write_layer_names_the_file(tmp_path: Path, monkeypatch) -> None:
    p = tmp_path / "trace.csv"

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)  # a delayed-allocation file system reports ENOSPC only at fsync
    with pytest.raises(OutputError) as e:
        write_trace(p, TRACE_COLUMNS, _table(10))
    assert str(e.value).startswith(f"{p}: no space left on the device") and e.value.exit_code == 1
    assert list(tmp_path.iterdir()) == []  # no partial file, nothing that looks complete


def test_enospc_on_a_real_full_tmpfs(tmpfs) -> None:
    d = tmpfs("64k")
    write_metrics(d / "metrics.json", {"steps": 1})
    with pytest.raises(OutputError) as e:
        write_trace(d / "trace.csv", TRACE_COLUMNS, _table(5000))  # ≈ 1.3 MB: cannot fit in 64 KiB
    assert str(d / "trace.csv") in str(e.value) and "no space left" in str(e.value)
    assert sorted(x.name for x in d.iterdir()) == ["metrics.json"]
    assert json.loads((d / "metrics.json").read_text()) == {"steps": 1}


def test_a_trace_that_fits_reads_back_whole(tmp_path: Path) -> None:
    write_trace(tmp_path / "trace.csv", TRACE_COLUMNS, _table(50))
    cols, data = read_trace(tmp_path / "trace.csv")
    assert tuple(cols) == TRACE_COLUMNS and data.shape == (50, len(TRACE_COLUMNS))


# ---- the output folder ------------------------------------------------------------------------------


def test_out_that_is_a_file_is_refused_with_exit_2(tmp_path: Path) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    for path in (f, f / "sub"):
        with pytest.raises(OutputError) as e, OutputFolder(path):
            pass
        assert e.value.exit_code == 2 and "file, not a folder" in str(e.value)


def test_out_on_a_read_only_file_system_is_refused(tmpfs) -> None:
    d = tmpfs("1m", ro=True)
    with pytest.raises(OutputError) as e, OutputFolder(d / "o"):
        pass
    assert e.value.exit_code == 2 and "Read-only file system" in str(e.value)
    with pytest.raises(OutputError) as e, OutputFolder(d):
        pass
    assert "not writable (read-only file system)" in str(e.value)


def test_out_without_room_for_the_results_is_refused(tmpfs) -> None:
    d = tmpfs("256k")
    with pytest.raises(OutputError) as e, OutputFolder(d / "o", need_bytes=10 << 20):
        pass
    assert e.value.exit_code == 2 and "the results need about 11.0 MiB" in str(e.value)
    with pytest.raises(OutputError), OutputFolder(d / "o", need_bytes=1000):  # + the 1 MiB margin > 256 KiB
        pass


def test_out_on_a_full_disk_is_refused(tmpfs) -> None:
    d = tmpfs("128k")
    _fill(d)
    with pytest.raises(OutputError) as e, OutputFolder(d):
        pass
    assert e.value.exit_code == 2 and "full" in str(e.value)


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with OutputFolder(out):
        # another process, as a second `omr sim --out out` would be
        code = ("import sys; from firmware_py.results import OutputFolder, OutputError\n"
                f"try:\n    OutputFolder({str(out)!r}).__enter__()\nexcept OutputError as e:\n"
                "    print(e); sys.exit(e.exit_code)\n")
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r
        assert "another omr run is writing its results here (pid" in r.stdout and str(os.getpid()) in r.stdout
    with OutputFolder(out):  # released: the next run may go
        pass


def test_partial_files_of_a_killed_run_are_removed_by_the_next(tmp_path: Path) -> None:
    (tmp_path / "pd").mkdir()
    (tmp_path / "pd" / "trace.partial.csv").write_text("t,x\n1,")
    (tmp_path / "pd" / "trace.csv").write_text("t\n")
    with OutputFolder(tmp_path):
        pass
    assert sorted(p.name for p in (tmp_path / "pd").iterdir()) == ["trace.csv"]


def test_clear_outputs_removes_an_earlier_runs_files_only(tmp_path: Path) -> None:
    for n in ("metrics.json", "trace.csv", "q.png", "can.asc", "notes.txt", "can.blf"):
        (tmp_path / n).write_text("x")
    results.clear_outputs(tmp_path, keep=[tmp_path / "can.blf"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["can.blf", "notes.txt"]


# ---- the streamed CAN log ---------------------------------------------------------------------------


def _frames(n: int) -> list[can.Message]:
    return [can.Message(arbitration_id=0x009 + (i % 3 << 5), data=bytes([i % 256] * 8), timestamp=i * 1e-3,
                        is_extended_id=False, channel="omr-hil-12345") for i in range(n)]


@pytest.mark.parametrize("fmt", ["blf", "asc"])
def test_can_log_is_renamed_into_place_when_closed(tmp_path: Path, fmt: str) -> None:
    log = CanLog(tmp_path / f"can.{fmt}")
    assert log.partial.exists() and not log.path.exists()
    for m in _frames(500):
        log.on_message_received(m)
    assert log.close() is None
    assert not log.partial.exists()
    back = list(can.LogReader(str(tmp_path / f"can.{fmt}")))
    assert len(back) == 500 and bytes(back[-1].data) == bytes([499 % 256] * 8)


def test_can_log_on_a_full_disk_stops_cleanly_and_is_removed(tmpfs) -> None:
    d = tmpfs("256k")
    log = CanLog(d / "can.asc")  # ASC: ≈ 60 B per frame, 256 KiB hold ≈ 4000
    for m in _frames(20000):
        log.on_message_received(m)  # never raises into python-can's Notifier thread
    err = log.close()
    assert err is not None and err.startswith(f"{d / 'can.asc'}: no space left")
    assert not (d / "can.asc").exists() and not log.partial.exists()  # its space is free for metrics.json
    write_metrics(d / "metrics.json", {"can": {"log_error": err}})
    assert json.loads((d / "metrics.json").read_text())["can"]["log_error"] == err


def test_can_log_failing_on_a_notifier_thread_keeps_the_reason(tmp_path: Path, monkeypatch) -> None:
    log = CanLog(tmp_path / "can.blf")

    def broken(msg: can.Message) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(log.writer, "on_message_received", broken)
    bus = can.Bus(interface="virtual", channel="results-test-x", ignore_config=True)
    tx = can.Bus(interface="virtual", channel="results-test-x", ignore_config=True)
    notifier = can.Notifier(bus, [log], timeout=0.01)
    try:
        for m in _frames(5):
            tx.send(m)
        deadline = 50
        while log.error is None and deadline:
            import time

            time.sleep(0.02)
            deadline -= 1
        assert notifier._readers[0].is_alive()  # the thread goes on; the log stopped
    finally:
        notifier.stop()
        bus.shutdown()
        tx.shutdown()
    assert log.close().startswith(f"{tmp_path / 'can.blf'}: no space left")
    assert list(tmp_path.iterdir()) == []
