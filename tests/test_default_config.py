"""config/default.yaml, the embedded default: the paper scenario tuned for measured signals (issue 7).

What it must show, lockstep ``omr hil`` on ODrive and DJI over 50 s (the figures in parentheses are the paper
config's on the same runs, CONTROL.md §7 / README "On measured signals"):

* every constraint kept (fact 1) in ``omr sim`` and in the HIL;
* after metrics.transient_s = 10 s: time at ±τ_max < 1 %; τ rms within 3× of ``omr sim``'s per wheel or
  ≤ 0.15 N·m; Σ|Δτ| per second ≤ 35 N·m/s per wheel on ODrive, ≤ 45 on DJI (paper: ≈ 800–1350);
* final tracking error no worse than the paper config's HIL run (ODrive 4.95, 4.15, 3.93 mm/mm/mrad;
  DJI 5.40, 3.47, 3.71).
"""

from __future__ import annotations

import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml

from firmware_py.config import default_config_path, load_config, to_dict
from firmware_py.controllers import make_controller
from hil.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "config" / "default.yaml"
PAPER = ROOT / "config" / "paper.yaml"
#: the paper config's lockstep HIL, 50 s (final rms error, m / rad): ODrive as in issue 7, DJI measured the same way
PAPER_HIL_FINAL = {"odrive": (4.95e-3, 4.15e-3, 3.93e-3), "dji": (5.40e-3, 3.47e-3, 3.71e-3)}
TV_LIMIT = {"odrive": 35.0, "dji": 45.0}


@pytest.fixture(scope="module")
def cfg():
    return load_config(DEFAULT)


@pytest.fixture(scope="module")
def sim(cfg):
    return simulate(cfg, "blf-dsc")


def _leaves(d, path=""):
    for k, v in d.items():
        p = f"{path}.{k}" if path else k
        if isinstance(v, dict):
            yield from _leaves(v, p)
        else:
            yield p, v


def test_default_is_the_embedded_default_and_differs_from_paper_only_where_tagged(cfg):
    assert default_config_path() == DEFAULT
    assert load_config(None).source == str(DEFAULT)
    paper = dict(_leaves(to_dict(load_config(PAPER))))
    ours = dict(_leaves(to_dict(cfg)))
    differ = {k for k in ours if ours[k] != paper[k]}
    assert "dsc.adaptation.dead_zone" in differ  # the modification is on
    assert paper["dsc.adaptation.dead_zone"] is False and paper["dsc.adaptation.rho_max"] is None  # paper's law
    # every key whose value differs from paper.yaml carries "[tuned]" on its line, and no other key does
    tagged, stack = set(), []
    for line in DEFAULT.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^( *)([A-Za-z_0-9]+):", line)
        if not m:
            continue
        depth = len(m.group(1)) // 2
        stack[depth:] = [m.group(2)]
        if "[tuned]" in line:
            tagged.add(".".join(stack))
    assert differ == tagged, (differ - tagged, tagged - differ)
    assert "omr tune" in DEFAULT.read_text(encoding="utf-8")  # says which command found them
    # the scenario is the paper's: plant, reference, constraints, start, horizon
    for sec in ("plant", "robot", "reference", "constraints", "initial"):
        assert to_dict(getattr(cfg, sec)) == to_dict(getattr(load_config(PAPER), sec)), sec
    assert cfg.sim.horizon == 50.0 and cfg.sim.Ts == 1e-3


def test_fact1_holds_in_sim_on_the_default(sim):
    m = sim.metrics
    assert not sim.stopped
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["max_state_ratio"]["x1"]) < 1.0 and max(m["max_state_ratio"]["x2"]) < 1.0
    assert max(m["max_abs_torque"]) <= 1.0 + 1e-12
    v, tau = sim.sig("v"), sim.sig("tau")
    saturated = np.any(np.abs(v - tau) > 1e-12, axis=1)
    assert not saturated.any() or sim.t[saturated].max() < 0.5  # at most in the start-up transient
    assert max(m["effort"]["saturation_fraction"]) == 0.0


def test_the_step_with_the_dead_zone_allocates_nothing(cfg, sim):
    c = make_controller("blf-dsc", cfg)
    x1, x2 = np.empty(3), np.empty(3)
    X1, X2, t = sim.x1 + 1e-5, sim.x2 + 5e-4 * np.sin(np.arange(len(sim.t)))[:, None], sim.t
    for k in range(1000):
        x1[:] = X1[k]
        x2[:] = X2[k]
        c.step(t[k], x1, x2)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(1000, 6000):
            x1[:] = X1[k]
            x2[:] = X2[k]
            c.step(t[k], x1, x2)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert c.dead_zone and not c.breach
    assert after - before < 1024


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_lockstep_hil_on_the_default_keeps_constraints_and_effort(cfg, sim, tmp_path, protocol):
    from hil.runner import HILOptions, run_hil

    m, rc = run_hil(cfg, HILOptions(protocol=protocol, out=tmp_path, figures=False))
    assert rc == 0 and m["safety"]["stop_reason"] == "completed"
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["max_state_ratio"]["x2"]) < 1.0 and max(m["max_abs_torque"]) <= 1.0 + 1e-12
    e, es = m["effort"], sim.metrics["effort"]
    assert e["transient_s"] == 10.0
    assert max(e["saturation_fraction"]) < 0.01, e
    for i in range(3):
        assert e["tau_rms"][i] <= max(3.0 * es["tau_rms"][i], 0.15), (i, e["tau_rms"], es["tau_rms"])
        assert e["tv_rate"][i] <= TV_LIMIT[protocol], e["tv_rate"]
        assert m["final_rms_error"][i] <= PAPER_HIL_FINAL[protocol][i], m["final_rms_error"]
    assert yaml.safe_load((tmp_path / "blf-dsc" / "metrics.json").read_text())["effort"] == e
