"""What a run asks of the machine, known before it starts (issue 10, "configs that validate but cannot run").

Before: ``loop.telemetry_rows: 9007199254740992`` and ``sim.horizon: 86400`` at ``sim.Ts: 1e-5`` passed
check-config, then sim/hil died in numpy's allocator with a traceback; ODrive node id 64 and DJI ESC id 9
passed check-config too. The estimate of firmware_py.resources is held here against tracemalloc's peak of real
runs: above it (it must never let through a run that does not fit) and within a small factor (it must not
refuse runs that fit).
"""

from __future__ import annotations

import tracemalloc
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.dji import DJIProtocol
from drivers.odrive import ODriveProtocol
from firmware_py import resources
from firmware_py.config import load_config, parse_config
from firmware_py.loop import TELEMETRY_COLUMNS
from firmware_py.schema import ConfigError
from hil.runner import HILOptions, run_hil
from hil.sim import LOG_WIDTH, simulate, write_run

#: the estimate may exceed the measured peak by at most this factor (plus the fixed figures allowance)
OVER = 3.0


def test_the_estimate_uses_the_widths_the_code_allocates() -> None:
    assert resources.RING_COLUMNS == len(TELEMETRY_COLUMNS)
    assert resources.SIM_LOG_WIDTH == LOG_WIDTH


def _peak(fn) -> int:
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()


def test_sim_estimate_covers_a_measured_run(tmp_path: Path) -> None:
    cfg = load_config(None)
    duration = 8.0  # 8000 steps, 3 controllers kept as omr sim --controller all keeps them
    kept = []

    def run() -> None:
        for name in ("blf-dsc", "quadratic-dsc", "pd"):
            res = simulate(cfg, name, duration)
            write_run(res, tmp_path, cfg.sim.trace_every)
            kept.append(res)

    peak = _peak(run)
    est = resources.memory_estimate(cfg, "sim", duration, controllers=3, figures=False).total
    assert peak <= est <= OVER * peak, (peak, est)


@pytest.mark.parametrize("rows", [1000, 20000])
def test_hil_estimate_covers_a_measured_run(tmp_path: Path, rows: int) -> None:
    cfg = load_config(None)
    cfg = replace(cfg, loop=replace(cfg.loop, telemetry_rows=rows))
    duration = 3.0  # 3000 cycles: the 1000-row ring wraps, the 20000-row one does not
    peak = _peak(lambda: run_hil(cfg, HILOptions(duration=duration, out=tmp_path, figures=False)))
    est = resources.memory_estimate(cfg, "hil", duration, figures=False).total
    assert peak <= est <= OVER * peak + (2 << 20), (peak, est)


def test_check_config_numbers_for_the_issue_cases() -> None:
    cfg = parse_config({"loop": {"telemetry_rows": 9007199254740992}})  # 2^53: valid key by key
    est = resources.memory_estimate(cfg, "hil")
    # the ring alone: 2^53 rows × 55 columns × 8 B = 3.96e18 B
    assert est.parts["telemetry ring"] == 2**53 * len(TELEMETRY_COLUMNS) * 8
    problems = resources.memory_problems(est, cfg)
    assert len(problems) == 1 and problems[0].startswith("loop.telemetry_rows: 9007199254740992 rows: omr hil")
    assert "above limits.memory_mb = 4096 MiB" in problems[0]
    cfg = parse_config({"sim": {"horizon": 86400, "Ts": 1e-5}})
    est = resources.memory_estimate(cfg, "sim", controllers=3)
    assert est.steps == 8_640_000_000
    # 3 logs of (7 + 34 signals + 3) float64 per step: 8.64e9 × 3 × 352 B = 9.1e12 B
    assert est.parts["log"] == 8_640_000_000 * 3 * (LOG_WIDTH + 3) * 8
    assert resources.memory_problems(est, cfg)[0].startswith("sim.horizon: 86400 s at sim.Ts = 1e-05 s: omr sim")


def test_the_cap_is_a_config_key_and_the_machine_is_checked_too() -> None:
    cfg = load_config(None)  # the paper scenario: about 0.2 GiB for sim, 0.3 GiB for hil
    est = resources.memory_estimate(cfg, "hil")
    assert 100 << 20 < est.total < 1 << 30
    assert resources.memory_problems(est, cfg, available=64 << 30) == []
    small = replace(cfg, limits=replace(cfg.limits, memory_mb=64))
    assert "above limits.memory_mb = 64 MiB" in resources.memory_problems(est, small, available=64 << 30)[0]
    lean = resources.memory_problems(est, cfg, available=200 << 20)  # a machine with 200 MiB available
    assert lean and "this machine has 200.0 MiB available" in lean[0]


@pytest.mark.parametrize(("value", "match"), [
    (float("inf"), "must be a finite number"),
    (float("nan"), "must be a finite number"),
    (0.0, "must be > 0 s"),
    (-1.0, "must be > 0 s"),
    (1e-4, "shorter than one control period (sim.Ts = 0.001 s)"),
    (1e300, "longer than the longest run, 86400 s"),
])
def test_duration_problems(value: float, match: str) -> None:
    assert match in resources.duration_problem(value, 1e-3)


def test_durations_that_are_fine() -> None:
    assert resources.MAX_RUN_S == 86400  # sim.horizon's bound in the schema, declared once
    for v in (1e-3, 0.5, 50, 86400):
        assert resources.duration_problem(v, 1e-3) is None


def test_node_id_ranges_come_from_the_protocol_modules() -> None:
    assert ODriveProtocol.node_ids == range(0, 64) and DJIProtocol.node_ids == range(1, 9)
    for proto, key, bad in (("odrive", "odrive", 64), ("odrive", "odrive", -1), ("dji", "dji", 9), ("dji", "dji", 0)):
        ids = [1, 2, bad]
        with pytest.raises(ConfigError) as e:
            parse_config({"motors": {"protocol": proto, key: {"node_ids": ids}}})
        assert any(p.startswith(f"motors.{key}.node_ids[2]:") and str(bad) in p for p in e.value.problems), \
            e.value.problems
    # the edges of each range are accepted
    parse_config({"motors": {"odrive": {"node_ids": [0, 1, 63]}}})
    parse_config({"motors": {"protocol": "dji", "dji": {"node_ids": [1, 5, 8]}}})


def test_output_estimate_covers_what_a_sim_writes(tmp_path: Path) -> None:
    cfg = load_config(None)
    res = simulate(cfg, "pd", 5.0)
    folder = write_run(res, tmp_path, cfg.sim.trace_every)
    written = sum(f.stat().st_size for f in folder.iterdir())
    est = resources.output_bytes(cfg, "sim", 5.0, figures=False)
    assert written <= est <= 4 * written + 16384, (written, est)
