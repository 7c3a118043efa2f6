"""Model identities of CONTROL.md §1, with the numbers the spec states."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.model import (
    ReducedModel,
    RobotParams,
    body_velocity_from_wheels,
    drift,
    full_dynamics,
    input_matrix,
    input_matrix_inv,
    reduced_dynamics,
    wheel_matrix,
    wheel_speeds,
)

PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.10, r=0.10, L=0.50, c=0.01, k=1.0)


def test_coefficients_match_the_spec_numbers():
    # CONTROL.md §1: a1 = −0.06, a2 = 0.6, a3 = −0.027273, b1 = 0.4, b2 = 0.18182
    assert PAPER.a1 == pytest.approx(-0.06)
    assert PAPER.a2 == pytest.approx(0.6)
    assert PAPER.a3 == pytest.approx(-0.027273, abs=1e-6)
    assert PAPER.b1 == pytest.approx(0.4)
    assert PAPER.b2 == pytest.approx(0.18182, abs=1e-5)


@pytest.mark.parametrize("theta", np.linspace(-4, 4, 17))
def test_PtP_identity(theta):
    P = wheel_matrix(theta, PAPER.L)
    np.testing.assert_allclose(P.T @ P, np.diag([1.5, 1.5, 3 * PAPER.L**2]), atol=1e-14)


def test_wheel_matrix_hand_values():
    # θ = 0: rows [−sin α_i, cos α_i, L] with α = 0, 120°, 240°
    P = wheel_matrix(0.0, 0.5)
    s3 = math.sqrt(3) / 2
    np.testing.assert_allclose(P, [[0, 1, 0.5], [-s3, -0.5, 0.5], [s3, -0.5, 0.5]], atol=1e-15)
    out = np.empty((3, 3))
    assert wheel_matrix(0.3, 0.5, out=out) is out


def test_G_Ginv_identity_and_third_row():
    rng = np.random.default_rng(1)
    for theta in rng.uniform(-10, 10, 50):
        G = input_matrix(theta, PAPER)
        Gi = input_matrix_inv(theta, PAPER)
        np.testing.assert_allclose(G @ Gi, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(G[2], [PAPER.b2] * 3, atol=1e-15)


def test_reduced_matches_full_wheel_level_solve():
    rng = np.random.default_rng(2)
    for _ in range(200):
        theta = rng.uniform(-np.pi, np.pi)
        x2 = rng.uniform(-1, 1, 3)
        tau = rng.uniform(-2, 2, 3)
        tau_d = rng.uniform(-0.5, 0.5, 3)
        qdd_full, f = full_dynamics(theta, x2, tau, tau_d, PAPER)
        qdd_red = reduced_dynamics(theta, x2, tau, tau_d, PAPER)
        np.testing.assert_allclose(qdd_red, qdd_full, rtol=0, atol=1e-12)
        # the body equation holds with the returned traction forces
        P = wheel_matrix(theta, PAPER.L)
        np.testing.assert_allclose(np.diag([PAPER.m, PAPER.m, PAPER.Iv]) @ qdd_full, P.T @ f, atol=1e-12)


def test_scalar_model_agrees_with_array_form():
    rng = np.random.default_rng(3)
    m = ReducedModel(PAPER)
    for _ in range(100):
        theta = rng.uniform(-7, 7)
        x2 = rng.uniform(-1, 1, 3)
        tau = rng.uniform(-2, 2, 3)
        u = rng.uniform(-3, 3, 3)
        np.testing.assert_allclose(m.accel(theta, *x2, *tau), reduced_dynamics(theta, x2, tau, np.zeros(3), PAPER),
                                   atol=1e-13)
        np.testing.assert_allclose(m.g_inv_apply(theta, *u), input_matrix_inv(theta, PAPER) @ u, atol=1e-13)
        np.testing.assert_allclose(m.g_apply(theta, *tau), input_matrix(theta, PAPER) @ tau, atol=1e-13)
        np.testing.assert_allclose(m.drift(*x2), drift(x2, PAPER), atol=1e-15)


def test_wheel_speed_round_trip_and_pure_motions():
    # pure rotation ω = 1 rad/s: every wheel turns at L ω / r = 5 rad/s
    np.testing.assert_allclose(wheel_speeds(0.7, np.array([0, 0, 1.0]), PAPER), [5.0, 5.0, 5.0], atol=1e-12)
    # pure translation along world y at θ = 0: wheel 1 (α = 0, tangent +y) at v/r, the others at −v/(2r)
    np.testing.assert_allclose(wheel_speeds(0.0, np.array([0, 0.1, 0]), PAPER), [1.0, -0.5, -0.5], atol=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(20):
        th, x2 = rng.uniform(-3, 3), rng.uniform(-1, 1, 3)
        np.testing.assert_allclose(body_velocity_from_wheels(th, wheel_speeds(th, x2, PAPER), PAPER), x2, atol=1e-12)
