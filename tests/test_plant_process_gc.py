"""``omr plant`` in realtime runs without a pass of the cyclic garbage collector (hil/plant_process.py).

Why: a generation-2 collection of the plant process's ≈ 37 000 tracked objects took 18.5 ms on this project's VM
(measured with gc.callbacks in the plant process of ``omr hil --config config/hil-dji-1khz.yaml --bus socketcand
--duration 20``): the emulated drives answered nothing for that long and the loop stopped on ``stale_feedback``
(20 ms timeout) at t ≈ 13.7 s, where the first full collection fell, in 2 of 4 runs.
"""

from __future__ import annotations

import gc
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_py.config import load_config
from hil import plant_process
from hil.plant_sim import PlantSimulator

ROOT = Path(__file__).resolve().parents[1]


def _garbage_cycles(n: int) -> None:
    """n reference cycles that only the cyclic collector frees (enough to trigger generation-0 passes)."""
    for _ in range(n):
        a: list = []
        a.append(a)


def _collections_while(fn) -> int:
    """How many collector passes ran while ``fn()`` ran (gc.callbacks, 'start' phase)."""
    seen = []

    def cb(phase: str, info: dict) -> None:
        if phase == "start":
            seen.append(info["generation"])

    gc.callbacks.append(cb)
    try:
        fn()
    finally:
        gc.callbacks.remove(cb)
    return len(seen)


def test_no_gc_pass_inside_and_restored_after() -> None:
    assert gc.isenabled()
    # the negative control: without the guard, 20 000 cycles trigger passes (threshold 700 allocations)
    assert _collections_while(lambda: _garbage_cycles(20_000)) > 0
    with plant_process._no_gc_pass(True):
        assert not gc.isenabled()
        assert _collections_while(lambda: _garbage_cycles(20_000)) == 0
    assert gc.isenabled()  # restored
    with plant_process._no_gc_pass(False):  # loop.gc_freeze: false leaves the collector alone
        assert gc.isenabled()
    gc.collect()


@pytest.mark.parametrize("gc_freeze", [True, False])
def test_omr_plant_realtime_runs_without_collector(monkeypatch, gc_freeze: bool) -> None:
    """run_plant (``omr plant --clock realtime``) on the virtual bus: the collector is off while the plant runs."""
    states: list[bool] = []

    def fake_run_realtime(self, stop, duration, fifo_priority=None, **kw) -> None:
        states.append(gc.isenabled())

    monkeypatch.setattr(PlantSimulator, "run_realtime", fake_run_realtime)
    cfg = load_config(ROOT / "config" / "paper.yaml")
    cfg = replace(cfg, loop=replace(cfg.loop, gc_freeze=gc_freeze))
    rc = plant_process.run_plant(cfg, "virtual", "omr-test-plant-gc", "odrive", "realtime", 0.2, None, None, None)
    assert rc == 0
    assert states == [not gc_freeze]
    assert gc.isenabled()
