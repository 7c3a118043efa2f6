"""Realtime in-process HIL: the loop and the plant's thread on CPUs of their own (``hil.pin_threads``).

On the shared 2-core VM the in-process plant thread migrating onto the loop's CPU costs the loop its caches;
pinning both (the loop to the last CPU, the plant to the others) took the step's p99 from 258–473 µs to
255–320 µs in six 15 s runs each (README "Real-time budget"). These tests check the placement, not the timing.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest

import hil.runner as runner
from firmware_py.config import load_config
from hil.plant_sim import PlantSimulator
from hil.runner import HILOptions, run_hil

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                                reason="needs a process allowed on two CPUs or more")


def _placement(monkeypatch, tmp_path, **hil_kw) -> tuple[set[int], set[int], set[int]]:
    """(the process's CPUs before, the loop's CPUs as configured for the run, the plant thread's CPUs)."""
    seen: dict[str, set[int]] = {}
    original_run, original_runtime = PlantSimulator.run_realtime, runner.Runtime

    def run_realtime(self, *a, **kw):
        try:
            return original_run(self, *a, **kw)
        finally:
            seen["plant"] = set(os.sched_getaffinity(0))  # this thread's, as the plant left it

    def runtime(cfg, *a, **kw):
        seen["loop"] = set(cfg.loop.cpus)
        return original_runtime(cfg, *a, **kw)

    monkeypatch.setattr(PlantSimulator, "run_realtime", run_realtime)
    monkeypatch.setattr(runner, "Runtime", runtime)
    cfg = load_config(Path(__file__).resolve().parents[1] / "config" / "hil-dji-1khz.yaml")
    cfg = replace(cfg, hil=replace(cfg.hil, **hil_kw))
    before = set(os.sched_getaffinity(0))
    run_hil(cfg, HILOptions(bus="virtual", clock="realtime", duration=0.3, out=tmp_path, figures=False))
    assert set(os.sched_getaffinity(0)) == before  # the run gives the process its CPUs back
    return before, seen["loop"], seen["plant"]


def test_the_loop_and_the_plant_get_cpus_of_their_own(monkeypatch, tmp_path) -> None:
    before, loop, plant = _placement(monkeypatch, tmp_path)
    assert loop == {max(before)}
    assert plant == before - loop and plant


def test_pin_threads_false_leaves_both_where_they_were(monkeypatch, tmp_path) -> None:
    before, loop, plant = _placement(monkeypatch, tmp_path, pin_threads=False)
    assert loop == set() and plant == before


def test_plant_with_loop_shares_the_loops_cpu(monkeypatch, tmp_path) -> None:
    before, loop, plant = _placement(monkeypatch, tmp_path, plant_with_loop=True)
    assert loop == plant == {max(before)}
