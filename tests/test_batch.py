"""The batched evaluator (tools/batch) against the scalar code the robot runs.

* controller: K candidates with random gains (dead zone and projection on for some) fed the same measured
  trajectory as K scalar controllers; every output within 1e-9 (issue 7);
* estimator: random filter parameters, the same encoder readings and torques; within 1e-9;
* closed loop: the batched lockstep run against ``omr hil`` (lockstep, virtual bus) on ODrive and DJI —
  the same metrics (they agree to rounding; 1e-9 relative is asked).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_py.config import load_config, parse_config, to_dict
from firmware_py.controllers import make_controller
from firmware_py.estimator import StateEstimator, WheelStateEstimator
from firmware_py.model import wheel_matrix
from hil.sim import simulate
from tools.batch.controller import BatchDSC
from tools.batch.estimator import BatchEstimator
from tools.batch.evaluate import evaluate

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"


@pytest.fixture(scope="module")
def paper():
    return load_config(PAPER)


def _random_configs(base, rng, k):
    """k feasible configs around the paper's gains (CONTROL.md §3 checks pass: parse_config validates)."""
    out = []
    for j in range(k):
        d = to_dict(base)
        s = d["dsc"]
        s["k1"] = rng.uniform(0.05, 0.2, 3).tolist()
        s["k2"] = rng.uniform(0.2, 2.0, 3).tolist()
        k3 = rng.uniform(0.0, 0.7, 3)
        s["k3"] = k3.tolist()
        s["K_lambda"] = float(0.5 + (k3**2).max() + rng.uniform(0.1, 1.0))
        s["half_s_gain"] = float(rng.uniform(0.1, 1.0))
        s["eps"] = float(rng.uniform(0.02, 0.5))
        s["kb2"] = rng.uniform(0.1, 0.2, 3).tolist()
        s["differentiator"]["lambda2"] = lam2 = float(rng.uniform(1.0, 3.0))
        C = s["differentiator"]["alpha_ddot_bound"]
        s["differentiator"]["lambda1"] = float(np.sqrt(4 * C * (lam2 + C) / (lam2 - C)) * rng.uniform(1.0, 1.5))
        s["network"]["Gamma"] = float(rng.uniform(0.2, 3.0))
        s["network"]["sigma"] = float(rng.uniform(0.05, 0.5))
        s["network"]["eta"] = float(rng.uniform(2.0, 6.0))
        s["robust"]["gamma_rho"] = float(rng.uniform(0.0, 2.0))
        s["robust"]["sigma_rho"] = float(rng.uniform(0.05, 0.5))
        s["adaptation"]["dead_zone"] = bool(j % 2)
        s["adaptation"]["n_sigma"] = float(rng.uniform(0.5, 4.0))
        if j % 3 == 0:
            s["adaptation"]["velocity_sigma"] = rng.uniform(2e-4, 1e-3, 3).tolist()
        s["adaptation"]["rho_max"] = float(rng.uniform(0.05, 0.5)) if j % 4 == 1 else None
        d["estimator"]["accel_psd"] = float(rng.uniform(0.05, 3.0))
        out.append(parse_config(d))
    return out


@pytest.fixture(scope="module")
def measured(paper):
    """A trajectory as the estimator hands it over: the sim's states plus 1 mm/s of velocity noise, 3000 steps
    (the first 0.1 s saturate the torque, so saturation and the auxiliary system are exercised)."""
    r = simulate(paper, "blf-dsc", duration=3.0)
    rng = np.random.default_rng(7)
    return r.t.copy(), r.x1 + rng.normal(0, 2e-5, r.x1.shape), r.x2 + rng.normal(0, 1e-3, r.x2.shape)


@pytest.mark.parametrize("name", ["blf-dsc", "quadratic-dsc"])
def test_batched_controller_equals_scalar_for_random_gains(paper, measured, name):
    t, X1, X2 = measured
    cfgs = _random_configs(paper, np.random.default_rng(3 if name == "blf-dsc" else 4), 6)
    batch = BatchDSC(cfgs, barrier=name == "blf-dsc")
    scalars = [make_controller(name, c) for c in cfgs]
    worst = 0.0
    saturated = 0
    for k in range(len(t)):
        X1k = np.repeat(X1[k][None, :], len(cfgs), axis=0)
        X2k = np.repeat(X2[k][None, :], len(cfgs), axis=0)
        tb = batch.step(t[k], X1k, X2k)
        for j, c in enumerate(scalars):
            ts = c.step(t[k], X1[k], X2[k])
            assert not c.breach and not batch.breach[j]
            for got, want in ((tb[j], ts), (batch.v[j], c.v), (batch.s[j], c.signal("s")),
                              (batch.F_hat[j], c.F_hat), (batch.zeta2[j], c.zeta2),
                              (batch.rho[j : j + 1], c.rho_hat), (batch.lam[j], c.lam)):
                worst = max(worst, float(np.max(np.abs(got - want))))
            saturated += int(np.any(np.abs(c.v) > 1.0))
    # issue 7: the batched path is held to the scalar controller within 1e-9 on the same inputs
    assert worst <= 1e-9, worst
    if name == "blf-dsc":
        assert saturated > 0  # saturation and λ were exercised


def test_batched_estimator_equals_scalar_for_random_parameters(paper):
    rng = np.random.default_rng(11)
    cfgs = []
    for _ in range(5):
        d = to_dict(paper)
        d["estimator"]["accel_psd"] = float(rng.uniform(0.01, 5.0))
        d["estimator"]["speed_sigma"] = float(rng.uniform(0.005, 0.2))
        d["estimator"]["encoder_cpr"] = int(rng.choice([2048, 8192, 16384]))
        cfgs.append(parse_config(d))
    n, Ts = 2000, 1e-3
    # wheel readings of a smooth motion, quantised to each encoder, with speed noise; torques random
    t = np.arange(n) * Ts
    phi_true = np.stack([3 * np.sin(0.7 * t + i) + 2.0 * t for i in range(3)], axis=1)
    w_true = np.stack([2.1 * np.cos(0.7 * t + i) + 2.0 for i in range(3)], axis=1)
    tau = rng.uniform(-1, 1, (n, 3))
    x1_0, x2_0 = np.array(paper.initial.x1), np.array(paper.initial.x2)
    ests, readings = [], []
    for c in cfgs:
        e = c.estimator
        w = WheelStateEstimator(c.robot.params(), encoder_cpr=e.encoder_cpr, gear_ratio=1.0,
                                speed_sigma=e.speed_sigma, accel_psd=e.accel_psd)
        est = StateEstimator(c.robot.params(), w)
        est.reset(x1_0, x2_0)
        ests.append(est)
        q = 2 * np.pi / e.encoder_cpr
        readings.append((np.round(phi_true / q) * q, w_true + rng.normal(0, 0.01, w_true.shape)))
    b = BatchEstimator(cfgs, dt_model=1e-3)
    A = np.stack([r[0] for r in readings], axis=1)  # (n, K, 3)
    W = np.stack([r[1] for r in readings], axis=1)
    worst = 0.0
    for k in range(n):
        if k == 0:
            b.start(np.repeat(x1_0[None], len(cfgs), 0), np.repeat(x2_0[None], len(cfgs), 0), A[0], W[0])
        else:
            b.update(A[k], W[k], np.repeat(tau[k - 1][None], len(cfgs), 0))
        for j, est in enumerate(ests):
            est.update(t[k], A[k, j], W[k, j], tau[k - 1] if k else np.zeros(3))
            worst = max(worst, float(np.abs(b.x1[j] - est.x1).max()), float(np.abs(b.x2[j] - est.x2).max()),
                        float(np.abs(b.omega[j] - est.wheels.omega).max()))
    assert worst <= 1e-9, worst
    # the odometry moved: this compared something (|Δθ| over 2 s of wheel motion ≈ r/(3L)·Σ Δφ ≈ 0.5 rad)
    assert abs(ests[0].x1[2] - x1_0[2]) > 0.1
    assert np.allclose(wheel_matrix(0.0, 0.5)[0], [0.0, 1.0, 0.5])


#: encoder noise of the noisy cases: the upper end of `omr robust`'s ranges (tools/robust.py), seeded
NOISE = {"pos_noise_counts": 1.0, "vel_noise": 0.01, "seed": 5}


@pytest.mark.parametrize(("protocol", "noisy"), [("odrive", False), ("dji", False), ("odrive", True), ("dji", True)])
def test_batched_loop_reproduces_lockstep_hil(paper, tmp_path, protocol, noisy):
    """The tuner's objective is what `omr hil` measures: same quantisation, noise, estimator, order (2 s, lockstep).

    With noise on, each candidate draws the emulator's very samples (hil/noise.py): the same metrics, not only the
    same distribution; a batch of two (the noisy candidate beside a noise-free one) gives the noisy one's figures.
    """
    from hil.runner import HILOptions, run_hil

    cfg = replace(paper, sim=replace(paper.sim, horizon=2.0))
    if noisy:
        cfg = replace(cfg, hil=replace(cfg.hil, **NOISE))
    m_hil, rc = run_hil(cfg, HILOptions(protocol=protocol, out=tmp_path, figures=False))
    assert rc == 0
    cfg_p = replace(cfg, motors=replace(cfg.motors, protocol=protocol))
    if noisy:
        quiet = replace(cfg_p, hil=replace(cfg_p.hil, pos_noise_counts=0.0, vel_noise=0.0))
        r_quiet, r_noisy = evaluate([quiet, cfg_p])
        m_b = r_noisy.metrics
        # the noise acted: the velocity estimate's rms error (paper.yaml, 2 s) is 0.5–1.4 mm/s without noise and
        # 3.3–5.1 mm/s with it, on either protocol (measured; ≥ 2.5× wheel by wheel)
        quiet_err = r_quiet.metrics["estimator"]["velocity_rms_error"]
        assert min(m_b["estimator"]["velocity_rms_error"]) > 2.0 * max(quiet_err)
    else:
        m_b = evaluate([cfg_p])[0].metrics
    for key in ("final_rms_error", "rms_error", "max_abs_torque", "max_abs_demand", "saturation_fraction"):
        np.testing.assert_allclose(m_b[key], m_hil[key], rtol=1e-9, atol=1e-12, err_msg=key)
    for key in ("x1", "x2"):
        np.testing.assert_allclose(m_b["max_state_ratio"][key], m_hil["max_state_ratio"][key], rtol=1e-9)
    np.testing.assert_allclose(m_b["estimator"]["velocity_rms_error"], m_hil["estimator"]["velocity_rms_error"],
                               rtol=1e-9)
    assert m_b["steps"] == m_hil["steps"] == 2000
