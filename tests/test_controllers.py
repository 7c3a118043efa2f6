"""Controller interface, allocation-free step, safe state and hand-checked PD numbers."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from firmware_py import breach
from firmware_py.config import load_config
from firmware_py.controllers import CONTROLLERS, make_controller
from firmware_py.model import input_matrix_inv
from hil.sim import simulate

PAPER_YAML = Path(__file__).resolve().parents[1] / "config" / "paper.yaml"  # the paper's scenario and law


@pytest.fixture(scope="module")
def cfg():
    return load_config(PAPER_YAML)


@pytest.fixture(scope="module")
def recorded(cfg):
    """States of a short closed-loop run, replayed into the controllers under test."""
    r = simulate(cfg, "blf-dsc", duration=12.0)
    return r.t.copy(), r.x1.copy(), r.x2.copy()


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_step_does_not_allocate(cfg, recorded, name):
    t, X1, X2 = recorded
    c = make_controller(name, cfg)
    x1, x2 = np.empty(3), np.empty(3)
    for k in range(1000):  # warm-up (caches, first-step initialisation)
        x1[:] = X1[k]
        x2[:] = X2[k]
        c.step(t[k], x1, x2)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(1000, 11000):
            x1[:] = X1[k]
            x2[:] = X2[k]
            c.step(t[k], x1, x2)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert not c.breach
    # anything kept per step would grow by ≥ 10,000 × 24 bytes; allow interpreter noise only
    assert after - before < 1024, f"{name}: memory grew by {after - before} bytes over 10,000 steps"


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_step_writes_into_preallocated_output_and_internals_are_read_only(cfg, name):
    c = make_controller(name, cfg)
    x1, x2 = np.array(cfg.initial.x1), np.array(cfg.initial.x2)
    tau1 = c.step(0.0, x1, x2)
    tau2 = c.step(0.001, x1, x2)
    assert tau1 is tau2 is c.tau
    for name_ in ("z1", "z2", "alpha", "zeta2", "F_hat", "rho_hat", "lam", "v"):
        view = getattr(c, name_)
        with pytest.raises(ValueError):
            view[0] = 1.0
    np.testing.assert_allclose(c.z1, np.array(cfg.initial.x1) - [np.sin(0.2e-3), 1.5 * np.sin(0.1e-3),
                                                               0.5 * np.sin(0.1e-3)], atol=1e-12)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_reset_reproduces_the_same_run(cfg, recorded, name):
    t, X1, X2 = recorded
    c = make_controller(name, cfg)
    out1 = np.array([c.step(t[k], X1[k], X2[k]).copy() for k in range(300)])
    c.reset()
    out2 = np.array([c.step(t[k], X1[k], X2[k]).copy() for k in range(300)])
    np.testing.assert_array_equal(out1, out2)


def test_blf_initial_step_numbers(cfg):
    """z1(0), α(0), z2(0) of CONTROL.md §5 and the saturated first torque."""
    c = make_controller("blf-dsc", cfg)
    tau = c.step(0.0, np.array(cfg.initial.x1), np.array(cfg.initial.x2))
    np.testing.assert_allclose(c.z1, [0.3, 0.45, -0.4], atol=1e-15)
    np.testing.assert_allclose(c.alpha, [0.2 - 0.03, 0.15 - 0.045, 0.05 + 0.04], atol=1e-15)
    np.testing.assert_allclose(c.z2, [-0.02, 0.045, 0.01], atol=1e-15)
    assert np.all(np.abs(tau) <= 1.0) and np.any(np.abs(c.v) > 1.0)  # saturation binds at t = 0


def test_blf_barrier_breach_goes_to_safe_state(cfg):
    c = make_controller("blf-dsc", cfg)
    x1 = np.array([0.6, 0.0, 0.0])  # |z1_x| = 0.6 ≥ kb1 = 0.5
    tau = c.step(0.0, x1, np.array([0.2, 0.15, 0.05]))
    assert c.breach == breach.BARRIER and "barrier" in c.breach_reason
    np.testing.assert_array_equal(tau, 0.0)
    # latched: a good state afterwards still gives zero torque until reset
    tau = c.step(0.001, np.array(cfg.initial.x1), np.array(cfg.initial.x2))
    np.testing.assert_array_equal(tau, 0.0)
    c.reset()
    c.step(0.0, np.array(cfg.initial.x1), np.array(cfg.initial.x2))
    assert not c.breach


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_non_finite_state_goes_to_safe_state(cfg, name):
    c = make_controller(name, cfg)
    tau = c.step(0.0, np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    assert c.breach
    np.testing.assert_array_equal(tau, 0.0)


def test_pd_matches_hand_computation(cfg):
    c = make_controller("pd", cfg)
    x1, x2 = np.array([0.1, -0.2, 0.3]), np.array([0.05, 0.0, -0.02])
    t = 2.0
    xd = np.array([np.sin(0.4), 1.5 * np.sin(0.2), 0.5 * np.sin(0.2)])
    vd = np.array([0.2 * np.cos(0.4), 0.15 * np.cos(0.2), 0.05 * np.cos(0.2)])
    u = 20.0 * (xd - x1) + 6.0 * (vd - x2)
    expected = input_matrix_inv(0.3, cfg.robot.params()) @ u
    np.testing.assert_allclose(c.step(t, x1, x2), expected, rtol=1e-12)
