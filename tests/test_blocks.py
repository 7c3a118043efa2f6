"""The controller's building blocks, each against a known answer."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.blocks.antiwindup import AuxiliarySystem
from firmware_py.blocks.differentiator import LevantDifferentiator, gain_condition_ok, min_lambda1
from firmware_py.blocks.rbf import RBFNetwork, diagonal_centres
from firmware_py.blocks.saturation import Saturation
from firmware_py.model import ReducedModel, RobotParams

PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.10, r=0.10, L=0.50, c=0.01, k=1.0)


def test_gain_condition():
    # λ2 = 1.5, C = 0.5: λ1² ≥ 4·0.5·2/1 = 4 → λ1 = 2 is exactly the minimum (the paper config)
    assert min_lambda1(1.5, 0.5) == pytest.approx(2.0)
    assert gain_condition_ok(2.0, 1.5, 0.5)
    assert not gain_condition_ok(1.9, 1.5, 0.5)
    assert not gain_condition_ok(5.0, 0.5, 0.5)  # λ2 must exceed C


def test_differentiator_converges_to_derivative_of_a_sine():
    # α(t) = 0.5 sin(t): |α̈| ≤ 0.5 = C, the paper gains satisfy the condition; α̇ = 0.5 cos t
    Ts = 1e-3
    d = LevantDifferentiator(2.0, 1.5, substeps=10)
    d.reset([0.0, 0.3, -0.2])  # wrong initial ζ1 on two channels: finite-time convergence must fix it
    errs = []
    for k in range(10000):
        t = k * Ts
        a = 0.5 * math.sin(t)
        d.update([a, a + 0.3, a - 0.2], Ts)
        if t > 3.0:
            errs.append([z - 0.5 * math.cos(t + Ts) for z in d.zeta2])
    errs = np.array(errs)
    # after the transient ζ2 tracks α̇ = 0.5 cos t within 3 % of its amplitude (measured: max 0.0092, a lag of
    # the sampled, held input plus Euler chatter), on every channel, whatever ζ1(0) was
    assert np.abs(errs).max() < 0.015
    assert np.sqrt((errs**2).mean()) < 0.006
    np.testing.assert_allclose(errs[:, 1], errs[:, 0], atol=1e-9)
    assert abs(d.zeta1[0] - 0.5 * math.sin(10.0 - Ts)) < 1e-3


def test_differentiator_constant_input_gives_zero_derivative():
    d = LevantDifferentiator(2.0, 1.5, substeps=10)
    d.reset([1.0, 1.0, 1.0])
    for _ in range(1000):
        d.update([1.0, 1.0, 1.0], 1e-3)
    assert d.zeta2 == [0.0, 0.0, 0.0] and d.zeta1 == [1.0, 1.0, 1.0]


def test_differentiator_three_axes_are_three_independent_channels_bit_for_bit():
    # the three-channel fast path (all axes in one sub-step loop) gives the bits of three one-channel
    # differentiators, for the configured sub-steps and for the longer ones of a skipped period
    rng = np.random.default_rng(3)
    d = LevantDifferentiator(2.0, 1.5, substeps=10)
    ones = [LevantDifferentiator(2.0, 1.5, substeps=10, n=1) for _ in range(3)]
    alpha = [0.1, 0.2, 0.3]
    d.reset(alpha)
    for i in range(3):
        ones[i].reset([alpha[i]])
    for k in range(3000):
        alpha = [a + float(rng.normal(0.0, 0.01)) for a in alpha]
        if k % 500 == 7:
            alpha[1] = d.zeta1[1]  # e = 0 exactly: the third branch
        m = (None, 10, 20, 40)[k % 4]
        d.update(alpha, 1e-3, m)
        for i in range(3):
            ones[i].update([alpha[i]], 1e-3, m)
        assert d.zeta1 == [o.zeta1[0] for o in ones] and d.zeta2 == [o.zeta2[0] for o in ones], k


def test_rbf_basis_values():
    net = RBFNetwork(diagonal_centres(10, -1, 1), eta=4.0)
    S = net.basis(np.array([0.0, 0.0, 0.0]))
    c = np.linspace(-1, 1, 10)
    np.testing.assert_allclose(S, np.exp(-3 * c**2 / 16.0), rtol=1e-14)


def test_rbf_adaptive_law_learns_a_static_function():
    # Learn F(Z) = [0.3 + 0.2 z0, −0.1, 0.5 z2²] on Z ∈ [−1, 1]³ with the gradient law dŴ = Γ (S e − σ Ŵ):
    # with e = F − F̂ the law is a least-mean-squares filter; the residual must shrink by > 10×.
    rng = np.random.default_rng(0)
    net = RBFNetwork(diagonal_centres(10, -1, 1), eta=1.0)

    def F(Z):
        return np.array([0.3 + 0.2 * Z[0], -0.1, 0.5 * Z[2] ** 2])

    Zs = rng.uniform(-1, 1, (400, 3))
    Zs[:, 1] = Zs[:, 0]
    Zs[:, 2] = Zs[:, 0]  # the diagonal centres span functions of the diagonal direction

    def rms():
        e = [F(Z) - (net.basis(Z), net.output())[1] for Z in Zs]
        return float(np.sqrt(np.mean(np.square(e))))

    before = rms()
    for _ in range(60):
        for Z in Zs:
            net.basis(Z)
            e = F(Z) - net.output()
            net.adapt(e, Gamma=5.0, sigma=1e-4, dt=0.01)
    after = rms()
    assert after < before / 10, (before, after)


def test_sigma_modification_leaks_weights_to_zero():
    net = RBFNetwork(diagonal_centres(4, -1, 1), eta=1.0)
    net.W.fill(1.0)
    net.basis(np.zeros(3))
    for _ in range(1000):
        net.adapt(np.zeros(3), Gamma=1.0, sigma=0.5, dt=0.01)
    np.testing.assert_allclose(net.W, (1 - 0.005) ** 1000, rtol=1e-12)  # Euler of Ŵ' = −Γσ Ŵ


def test_saturation_clips_and_passes():
    sat = Saturation((1.0, 2.0, 0.5), (1.0, 1.0, 3.0))
    assert [sat.clip(0, v) for v in (-5.0, -1.0, 0.3, 1.0, 7.0)] == [-1.0, -1.0, 0.3, 1.0, 1.0]
    assert sat.clip(1, -1.5) == -1.5 and sat.clip(1, -3.0) == -2.0 and sat.clip(2, 2.5) == 2.5
    assert sat.clip(2, -0.7) == -0.5
    assert sat.clip(0, float("nan")) == 0.0 and sat.clip(0, float("inf")) == 1.0


def test_antiwindup_is_zero_without_saturation_and_decays_after():
    aux = AuxiliarySystem(1.0, ReducedModel(PAPER))
    for _ in range(100):
        aux.update(0.3, 0.0, 0.0, 0.0, 1e-3)
    assert aux.lam == [0.0, 0.0, 0.0]
    # a saturation excess Δτ = −1 on wheel 1 for 0.1 s drives λ along −G[:,0]; then it decays as e^{−K_λ t}
    for _ in range(100):
        aux.update(0.0, -1.0, 0.0, 0.0, 1e-3)
    lam_sat = list(aux.lam)
    # G(0) column 0 = [−b1 sin 0, b1 cos 0, b2] = [0, 0.4, 0.18182]; λ(0.1) ≈ G Δτ (1 − e^{−0.1})
    assert lam_sat[0] == pytest.approx(0.0, abs=1e-15)
    assert lam_sat[1] == pytest.approx(-0.4 * (1 - math.exp(-0.1)), rel=1e-3)
    assert lam_sat[2] == pytest.approx(-PAPER.b2 * (1 - math.exp(-0.1)), rel=1e-3)
    for _ in range(2000):
        aux.update(0.0, 0.0, 0.0, 0.0, 1e-3)
    assert aux.lam[1] == pytest.approx(lam_sat[1] * math.exp(-2.0), rel=2e-3)
