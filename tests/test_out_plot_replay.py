"""``omr plot`` and ``omr replay`` write their folders as ``omr sim``/``omr hil`` do (firmware_py/results.py).

* the folder is locked while they write (``.omr.lock``, flock): a second writer — a run still writing its results
  there, another replay — is refused with exit 2, before anything is written; ``omr plot`` takes the lock that
  ``omr sim --out DIR`` holds (DIR for DIR/<controller>/, the parent of one run folder);
* every file (replay.csv, replay.json, the figures, replay.mcap) is written under its partial name and renamed
  when complete: a failing write (ENOSPC injected at fsync) names the file, exit 1, and leaves no file that
  looks complete;
* an earlier replay's files never sit beside a new one's.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from firmware_py.config import load_config
from firmware_py.results import OutputFolder
from hil.runner import HILOptions, run_hil
from tools.cli import main

LOCKED = "another omr run is writing its results here"


@pytest.fixture(scope="module")
def hil_run(tmp_path_factory) -> Path:
    """A short lockstep HIL run (ODrive, 0.2 s): out/blf-dsc/{trace.csv, bounds?, can.blf}."""
    out = tmp_path_factory.mktemp("hil")
    m, rc = run_hil(load_config(), HILOptions(protocol="odrive", bus="virtual", clock="lockstep", duration=0.2,
                                              out=out, figures=False, log_format="blf"))
    assert rc == 0, m["safety"]
    return out


def test_replay_into_a_locked_folder_is_exit_2_and_writes_nothing(hil_run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rp"
    with OutputFolder(out):  # another writer holds it (flock: a second open file conflicts in one process too)
        rc = main(["replay", str(hil_run / "blf-dsc" / "can.blf"), "--out", str(out), "--no-figures"])
    assert rc == 2
    assert LOCKED in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".omr.lock"]


def test_replay_writes_complete_files_and_replaces_an_earlier_replays(hil_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "rp"
    assert main(["replay", str(hil_run / "blf-dsc" / "can.blf"), "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"replay.csv", "replay.json", "wheels.png", "estimate.png", "xy.png"} <= names
    assert not [n for n in names if ".partial" in n]
    # a second replay without figures: the first one's figures are not left beside it
    assert main(["replay", str(hil_run / "blf-dsc" / "can.blf"), "--out", str(out), "--no-figures"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [".omr.lock", "replay.csv", "replay.json"]


def test_replay_on_a_full_disk_names_the_file_and_leaves_nothing_half_written(hil_run: Path, tmp_path: Path,
                                                                              capsys, monkeypatch) -> None:
    out = tmp_path / "rp"
    real_fsync = os.fsync
    folder = out.resolve()

    def full(fd: int) -> None:  # a delayed-allocation file system reports ENOSPC only at fsync
        f = Path(os.readlink(f"/proc/self/fd/{fd}"))
        if f.parent == folder and f.name.startswith("replay"):  # the results, not the lock file
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    rc = main(["replay", str(hil_run / "blf-dsc" / "can.blf"), "--out", str(out), "--no-figures"])
    assert rc == 1
    assert f"{out / 'replay.csv'}: no space left on the device" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [".omr.lock"]  # no replay.csv, no partial file


def test_plot_takes_the_lock_of_the_run_writing_there(hil_run: Path, capsys) -> None:
    run = hil_run / "blf-dsc"
    with OutputFolder(hil_run):  # `omr hil --out <hil_run>` still writing its results
        assert main(["plot", str(run)]) == 2  # one run folder: its parent's lock
        assert main(["plot", str(hil_run)]) == 2  # the --out folder itself
    assert LOCKED in capsys.readouterr().err
    assert not list(run.glob("*.png"))  # nothing drawn while locked
    assert main(["plot", str(run)]) == 0  # released: drawn, complete files only
    pngs = [p.name for p in run.glob("*.png")]
    assert pngs and not [n for n in pngs if ".partial" in n]


def test_plot_of_a_folder_without_traces_is_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["plot", str(tmp_path / "nothing")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert not (tmp_path / "nothing").exists()  # not created by the lock
