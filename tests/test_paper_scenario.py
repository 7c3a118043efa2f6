"""The paper's claims on its scenario (CONTROL.md §6), as regression facts on the run metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_py.config import load_config, parse_config, to_dict
from hil.sim import simulate

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law


@pytest.fixture(scope="module")
def cfg():
    return load_config(PAPER_YAML)


@pytest.fixture(scope="module")
def runs(cfg):
    return {name: simulate(cfg, name) for name in ("blf-dsc", "quadratic-dsc", "pd")}


def test_fact1_blf_keeps_every_state_and_torque_inside(runs):
    r = runs["blf-dsc"]
    m = r.metrics
    assert not r.stopped
    assert m["violation_time_s"] == {"x1": 0.0, "x2": 0.0}
    assert max(m["max_state_ratio"]["x1"]) < 1.0
    # CONTROL.md §6: max |x2_i| / kc2_i ≈ 0.6–0.7
    assert all(0.55 <= x <= 0.75 for x in m["max_state_ratio"]["x2"]), m["max_state_ratio"]["x2"]
    assert max(m["max_abs_torque"]) <= 1.0 + 1e-12
    # saturation is active only in the first ~0.1 s
    v, tau = r.sig("v"), r.sig("tau")
    saturated = np.any(np.abs(v - tau) > 1e-12, axis=1)
    assert saturated.any() and r.t[saturated].max() < 0.2
    # final-window errors of a few millimetres (mrad)
    assert max(m["final_rms_error"]) < 0.01, m["final_rms_error"]


def test_fact2_quadratic_breaks_turn_rate_bound_and_ends_worse(runs):
    q, b = runs["quadratic-dsc"].metrics, runs["blf-dsc"].metrics
    # |ω| exceeds 0.15 rad/s for about half a second
    assert 0.3 <= q["violation_time_s_axis"]["x2"][2] <= 0.8, q["violation_time_s_axis"]
    assert q["max_state_ratio"]["x2"][2] > 1.0
    # several times the steady-state error of eq. 26
    ratio = np.linalg.norm(q["final_rms_error"]) / np.linalg.norm(b["final_rms_error"])
    assert ratio >= 3.0, ratio
    assert max(q["max_abs_demand"]) > 1.0


def test_fact3_pd_breaks_all_velocity_bounds_with_huge_torques_but_converges(runs):
    r = runs["pd"]
    p = r.metrics
    assert all(x > 1.0 for x in p["max_state_ratio"]["x2"]), p["max_state_ratio"]["x2"]
    assert max(p["max_state_ratio"]["x2"]) >= 3.0  # up to several times the bound
    assert max(p["max_abs_demand"]) >= 10.0  # an order of magnitude above 1 N·m
    # converges fast: position error below 2 cm from t = 3 s on
    e = np.abs(r.x1 - r.sig("x1d"))
    assert e[r.t >= 3.0].max() < 0.02


def test_fact4_nn_differentiator_and_auxiliary_system(runs):
    r = runs["blf-dsc"]
    t = r.t
    # NN estimate F̂ follows the true F + d after the transient (within 10 % rms from t = 5 s)
    late = t > 5.0
    err = np.sqrt(np.mean((r.sig("F_hat")[late] - r.F_true[late]) ** 2, axis=0))
    size = np.sqrt(np.mean(r.F_true[late] ** 2, axis=0))
    assert np.all(err < 0.1 * size), (err, size)
    # ζ2 follows α̇ after ~0.5 s: rms error ≤ 1.5e-3 on every axis, and on x (where α̇ is largest) the two
    # signals are nearly the same curve
    adot = np.gradient(r.sig("alpha"), t, axis=0)
    z2 = r.sig("zeta2")
    m = t > 0.5
    assert np.all(np.sqrt(np.mean((z2[m] - adot[m]) ** 2, axis=0)) < 1.5e-3)
    assert np.corrcoef(z2[m, 0], adot[m, 0])[0, 1] > 0.99
    # λ is nonzero only while saturation acts: it has decayed to < 0.1 % of its peak 10 s later
    lam = np.abs(r.sig("lam"))
    assert lam.max() > 0.01
    assert lam[t > 10.0].max() < 1e-3 * lam.max()


def test_lambda_identically_zero_when_saturation_never_binds(cfg):
    d = to_dict(cfg)
    d["constraints"]["tau_max"] = [100.0] * 3
    d["constraints"]["tau_min"] = [100.0] * 3
    r = simulate(parse_config(d), "blf-dsc", duration=2.0)
    assert np.all(r.sig("lam") == 0.0)
    assert r.metrics["saturation_fraction"] == [0.0, 0.0, 0.0]
