"""One-step tests that pin every term of the BLF law (CONTROL.md §3), computed by hand (issue 7).

The numbers below were worked out from the equations of CONTROL.md alone (a scratch script of plain arithmetic,
not this code), for the paper robot (§5: b1 = 2kr/D1 = 0.4, b2 = krL/D2 = 0.181818…) and the inputs stated in
each test. Each expected value names the equation it comes from. Tolerances are 1e-12: only rounding.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from firmware_py.blocks.differentiator import LevantDifferentiator
from firmware_py.config import ConfigError, load_config, parse_config, to_dict
from firmware_py.controllers import make_controller
from firmware_py.estimator import StateEstimator, WheelStateEstimator
from firmware_py.model import input_matrix_inv
from firmware_py.noise import dead_zone_width, estimator_velocity_sigma, kalman_steady_state

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "config" / "paper.yaml"

# t = 0 of the paper reference: x1d = [sin 0, 1.5 sin 0, 0.5 sin 0] = 0, ẋ1d = [0.2, 0.15, 0.05]
X1 = np.array([0.1, -0.2, 0.3])


def _cfg(**dsc):
    d = to_dict(load_config(PAPER))
    d["dsc"]["k1"] = [0.1, 0.2, 0.3]
    d["dsc"]["k2"] = [0.5, 1.0, 1.5]
    d["dsc"]["eps"] = 2.0
    for k, v in dsc.items():
        sec = d["dsc"]
        *path, last = k.split(".")
        for p in path:
            sec = sec[p]
        sec[last] = v
    return parse_config(d)


def test_step1_z1_alpha_z2():
    """Step 1 and the start of step 2: z1 = x1 − x1d, α = ẋ1d − K1 z1 (eq. 11), z2 = x2 − α, per axis."""
    c = make_controller("blf-dsc", _cfg())
    x2 = np.array([0.15, 0.1, 0.02])
    c.step(0.0, X1, x2)
    np.testing.assert_allclose(c.z1, [0.1, -0.2, 0.3], atol=1e-15)
    # α = [0.2 − 0.1·0.1, 0.15 − 0.2·(−0.2), 0.05 − 0.3·0.3] = [0.19, 0.19, −0.04]
    np.testing.assert_allclose(c.alpha, [0.19, 0.19, -0.04], atol=1e-15)
    # z2 = x2 − α = [−0.04, −0.09, 0.06]
    np.testing.assert_allclose(c.z2, [-0.04, -0.09, 0.06], atol=1e-15)
    # s = z2/(kb2² − z2²), kb2 = 0.1: [−0.04/0.0084, −0.09/0.0019, 0.06/0.0064]
    np.testing.assert_allclose(c.signal("s"), [-4.761904761904762, -47.36842105263158, 9.375], rtol=1e-12)


def _prepared(**dsc):
    """A controller past its first step, then set to ζ2 = [0.03, −0.02, 0.01], λ = [0.2, −0.1, 0.05],
    ρ̂ = 0.3, Ŵ = 0 except the first node's weights Ŵ_{i,0} = [0.05, −0.04, 0.1]."""
    c = make_controller("blf-dsc", _cfg(**dsc))
    c.step(0.0, X1, np.array([0.194, 0.184, -0.038]))
    c.diff.zeta2[:] = [0.03, -0.02, 0.01]
    c.aux.lam[:] = [0.2, -0.1, 0.05]
    c.rho = 0.3
    c.net.W.fill(0.0)
    c.net.W[:, 0] = [0.05, -0.04, 0.1]
    return c


def test_step2_law_with_lambda_psi_network_and_robust_term():
    """Eq. 26 term by term, λ ≠ 0: u = ζ2 − k2 z2 − ½ s − Ψ − Ŵᵀ S − ρ̂ tanh(s/ε) + k3 λ, v = G⁻¹(θ) u.

    Inputs: x1 = [0.1, −0.2, 0.3] (θ = 0.3 rad), x2 = [0.194, 0.184, −0.038], so z2 = [0.004, −0.006, 0.002];
    k2 = [0.5, 1, 1.5], k3 = 0.5, ε = 2, kb1 = 0.5, kb2 = 0.1, ½-gain 0.5.
    """
    c = _prepared()
    x2 = np.array([0.194, 0.184, -0.038])
    tau = c.step(0.0, X1, x2)
    # s = z2/(kb2² − z2²) = [0.004/0.009984, −0.006/0.009964, 0.002/0.009996]
    np.testing.assert_allclose(c.signal("s"), [0.40064102564102594, -0.6021678040947415, 0.20008003201280528],
                               rtol=1e-12)
    # Ψ = (kb2² − z2²) z1/(kb1² − z1²) = [0.009984·0.1/0.24, 0.009964·(−0.2)/0.21, 0.009996·0.3/0.16]
    psi = np.array([0.004160000000000001, -0.009489523809523814, 0.0187425])
    # F̂_i = Ŵ_{i,0} S_0, S_0 = exp(−‖x2 − (−1, −1, −1)‖²/η²) = exp(−(1.194² + 1.184² + 0.962²)/16) = 0.79092
    np.testing.assert_allclose(c.F_hat, [0.03954599818600558, -0.03163679854880446, 0.07909199637201116],
                               rtol=1e-12)
    # tanh(s/ε) = [0.197683, −0.292304, 0.099708]; u = ζ2 − k2 z2 − ½ s − Ψ − F̂ − 0.3 tanh(s/2) + 0.5 λ
    u = np.array([-0.17533150920447624, 0.36590148974153724, -0.19578679626820114])
    # v_i = 2/(3 b1) (−sin(θ+α_i) u0 + cos(θ+α_i) u1) + u2/(3 b2), b1 = 0.4, b2 = 2/11
    v = np.array([0.31001262085806525, -0.6077277902283009, -0.7791122101048709])
    np.testing.assert_allclose(input_matrix_inv(0.3, c.cfg.robot.params()) @ u, v, rtol=1e-12)  # the two agree
    np.testing.assert_allclose(c.v, v, rtol=1e-12)
    np.testing.assert_allclose(tau, v, rtol=1e-12)  # |v| < 1 N·m: no saturation
    # the same v without the k3 λ term would be [0.39304, −0.60143, −1.00594] (a dropped k3 λ moves v by 0.08,
    # 0.006, 0.23 N·m); a sign flip of Ψ moves u by 2Ψ = [0.0083, −0.019, 0.037]
    assert np.abs(v - [0.3930440293954224, -0.6014298835645064, -1.0059415253060222]).max() > 0.2
    assert np.all(np.abs(2 * psi) > 0.008)


def test_euler_substep_of_the_differentiator():
    """One explicit Euler sub-step of eq. 19 (h = Ts = 1 ms, one sub-step), λ1 = 2, λ2 = 1.5.

    ζ1 = [0, 0, 0], ζ2 = [0.1, −0.05, 0.02], α = [−0.04, 0.09, 0]: e = ζ1 − α = [0.04, −0.09, 0],
    ζ1⁺ = ζ1 + h (−λ1 |e|^½ sign e + ζ2) = 1e-3·[−2·0.2 + 0.1, 2·0.3 − 0.05, 0.02] = [−3e-4, 5.5e-4, 2e-5],
    ζ2⁺ = ζ2 − h λ2 sign e = [0.1 − 1.5e-3, −0.05 + 1.5e-3, 0.02].
    With λ1 and λ2 swapped ζ1⁺ would be [−2e-4, 4e-4, 2e-5] and ζ2⁺ [0.098, −0.048, 0.02].
    """
    d = LevantDifferentiator(2.0, 1.5, substeps=1)
    d.reset([0.0, 0.0, 0.0])
    d.zeta2[:] = [0.1, -0.05, 0.02]
    d.update([-0.04, 0.09, 0.0], 1e-3)
    np.testing.assert_allclose(d.zeta1, [-3e-4, 5.5e-4, 2e-5], rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(d.zeta2, [0.0985, -0.0485, 0.02], rtol=1e-12)


def test_modified_adaptive_law_dead_zone_and_projection():
    """Eq. 29 with the dead zone (CONTROL.md §7): δ = n_sigma σ_v / kb2² = 2·0.0005/0.01 = 0.1 on every axis.

    z2 = [0.004, −0.006, 0.0005] → s = [0.400641, −0.602168, 0.0500013]: axis 2 is inside the band.
    Ŵ (Γ = 1, σ = 0.2, Ts = 1 ms): Ŵ_{i,0}⁺ = (1 − Ts Γ σ) Ŵ_{i,0} + Ts Γ S_0 s_i for the axes outside the band,
    S_0 = 0.7910625; axis 2 frozen. ρ̂ (γ_ρ = 1, σ_ρ = 0.2, ε = 2): ρ̂⁺ = ρ̂ + Ts (Σ s̃ tanh(s̃/ε) − σ_ρ ρ̂),
    s̃ = s − δ sat(s/δ) = [0.300641, −0.502168, 0]. The paper's law (dead zone off) for comparison.
    """
    x2 = np.array([0.194, 0.184, -0.0395])
    kw = {"adaptation.dead_zone": True, "adaptation.n_sigma": 2.0, "adaptation.velocity_sigma": [0.0005] * 3}
    assert dead_zone_width(_cfg(**kw)) == pytest.approx((0.1, 0.1, 0.1), rel=1e-12)
    c = _prepared(**kw)
    W2_before = c.net.W[2].copy()
    c.step(0.0, X1, x2)
    np.testing.assert_allclose(c.signal("s"), [0.40064102564102594, -0.6021678040947415, 0.05000125003125082],
                               rtol=1e-12)
    np.testing.assert_allclose(c.net.W[:, 0], [0.050306932102376814, -0.04046835238510589, 0.1], rtol=1e-12)
    np.testing.assert_array_equal(c.net.W[2], W2_before)  # frozen inside the band: no learning, no leakage
    assert c.rho_hat[0] == pytest.approx(0.3001083569496826, rel=1e-12)
    # the paper's law on the same inputs: axis 2 learns and leaks, ρ̂ integrates s tanh(s/ε) of all three
    p = _prepared()
    p.step(0.0, X1, x2)
    np.testing.assert_allclose(p.net.W[:, 0], [0.050306932102376814, -0.04046835238510589, 0.10001955411522952],
                               rtol=1e-12)
    assert p.rho_hat[0] == pytest.approx(0.3001964660420888, rel=1e-12)
    # projection onto [0, rho_max]: ρ̂ = 0.3 > rho_max = 0.2 is put back on the bound after the step
    q = _prepared(**{"adaptation.rho_max": 0.2})
    q.step(0.0, X1, x2)
    assert q.rho_hat[0] == 0.2


def test_dead_zone_from_the_estimator_is_the_kalman_filters_own_sigma():
    """δ from the estimator: the steady-state P of the Riccati recursion equals what the filterpy filter reaches,
    and σ_vx = r σ_w √(2/3), σ_ω = r σ_w/(√3 L) (odometry, eq. 2)."""
    cfg = load_config(PAPER)
    e = cfg.estimator
    w = WheelStateEstimator(cfg.robot.params(), encoder_cpr=e.encoder_cpr, speed_sigma=e.speed_sigma,
                            accel_psd=e.accel_psd)
    est = StateEstimator(cfg.robot.params(), w)
    est.reset(cfg.initial.x1, cfg.initial.x2)
    for k in range(3000):
        est.update(k * 1e-3, [0.0] * 3, [0.0] * 3, [0.0] * 3)
    p11 = w.P[0][1, 1]  # the loop's filter (held to filterpy's KalmanFilter within 1e-12: test_estimator_inplace)
    angle_sigma = 2 * math.pi / 8192 / math.sqrt(12)
    _, _, p11_ss = kalman_steady_state(1e-3, e.accel_psd, angle_sigma, e.speed_sigma)
    assert p11_ss == pytest.approx(p11, rel=1e-6)
    sv = estimator_velocity_sigma(cfg)
    assert sv[0] == pytest.approx(0.1 * math.sqrt(p11) * math.sqrt(2 / 3), rel=1e-6)
    assert sv[2] == pytest.approx(0.1 * math.sqrt(p11) / (math.sqrt(3) * 0.5), rel=1e-6)
    d = to_dict(cfg)
    d["dsc"]["adaptation"].update(dead_zone=True, n_sigma=1.0)
    assert dead_zone_width(parse_config(d)) == pytest.approx(tuple(x / 0.01 for x in sv), rel=1e-12)


def test_validation_rejects_a_negative_gain_element():
    """dsc.k1: [-0.1, 0.1, 0.1] — the schema's gt=0 bound names the element (issue 7)."""
    d = to_dict(load_config(PAPER))
    d["dsc"]["k1"] = [-0.1, 0.1, 0.1]
    with pytest.raises(ConfigError) as e:
        parse_config(d)
    assert "dsc.k1[0]: must be > 0, got -0.1" in e.value.problems
