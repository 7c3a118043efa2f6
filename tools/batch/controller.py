"""K dynamic surface controllers side by side: eq. 26 (BLF) or eq. 47 (quadratic), one row per candidate.

The batched twin of :class:`firmware_py.controllers.dsc.DSCController`: the same steps in the same order with the
same floating-point operations, on arrays of shape (K, 3) (axes or wheels) instead of three floats. Per candidate
every gain may differ; structure (number of RBF nodes, differentiator sub-steps, reference, Ts) is shared.
A candidate that reaches a barrier (or a non-finite value) is latched in :attr:`breach` with zero torque, as the
scalar controller's safe state.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from firmware_py.blocks.rbf import diagonal_centres
from firmware_py.config import Config
from firmware_py.model import WHEEL_ANGLES
from firmware_py.noise import dead_zone_width
from firmware_py.reference import make_reference

_CA = np.cos(np.array(WHEEL_ANGLES))
_SA = np.sin(np.array(WHEEL_ANGLES))


def _col(values: Sequence[float]) -> np.ndarray:
    """Per-candidate scalars as a (K, 1) column (broadcasts against (K, 3))."""
    return np.asarray(values, float).reshape(-1, 1)


def shared(cfgs: Sequence[Config], what: str, get: object) -> object:
    """A setting every candidate of a batch must share (structure, scenario); AssertionError otherwise."""
    vals = [get(c) for c in cfgs]  # type: ignore[operator]
    assert all(v == vals[0] for v in vals), f"a batch needs one {what} for all candidates"
    return vals[0]


class BatchDSC:
    """K copies of eq. 26 (``barrier=True``, saturated) or eq. 47 (``barrier=False``, unsaturated).

    Parameters
    ----------
    cfgs : sequence of Config
        One configuration per candidate (``robot``, ``constraints``, ``dsc``, ``estimator``/``motors`` for the
        dead zone's noise level); ``reference``, ``sim.Ts``, ``dsc.network.n_centres`` and
        ``dsc.differentiator.substeps`` must be the same in all.
    barrier : bool
        True: eq. 26 (BLF, −½ s, k3 λ, saturation); False: eq. 47.
    """

    def __init__(self, cfgs: Sequence[Config], barrier: bool = True) -> None:
        self.K = K = len(cfgs)
        self.barrier = barrier
        self.Ts = float(shared(cfgs, "sim.Ts", lambda c: c.sim.Ts))  # type: ignore[arg-type]
        self.ref = make_reference(shared(cfgs, "reference", lambda c: c.reference))  # type: ignore[arg-type]
        N = int(shared(cfgs, "dsc.network.n_centres", lambda c: c.dsc.network.n_centres))  # type: ignore[call-overload]
        self.m = int(shared(cfgs, "dsc.differentiator.substeps",  # type: ignore[call-overload]
                            lambda c: c.dsc.differentiator.substeps))
        d = [c.dsc for c in cfgs]
        a = np.asarray
        self.k1 = a([x.k1 for x in d], float)
        self.k2 = a([x.k2 for x in d], float)
        self.k3 = a([x.k3 for x in d], float) if barrier else np.zeros((K, 3))
        self.half_s = _col([x.half_s_gain for x in d]) if barrier else np.zeros((K, 1))
        self.eps = _col([x.eps for x in d])
        kb1 = a([x.kb1 for x in d], float)
        kb2 = a([x.kb2 for x in d], float)
        self.kb1sq, self.kb2sq = kb1 * kb1, kb2 * kb2
        self.Gamma = _col([x.network.Gamma for x in d])
        self.sigma = _col([x.network.sigma for x in d])
        self.GT = (self.Ts * self.Gamma)[:, :, None]  # dt Γ of RBFNetwork.adapt
        self.keep = 1.0 - self.Ts * self.Gamma * self.sigma  # 1 − dt Γ σ
        self.gamma_rho = np.array([x.robust.gamma_rho for x in d], float)
        self.sigma_rho = np.array([x.robust.sigma_rho for x in d], float)
        self.rho0 = np.array([x.robust.rho0 for x in d], float)
        self.no_dz = ~_col([x.adaptation.dead_zone for x in d]).astype(bool)
        self.delta = a([dead_zone_width(c) for c in cfgs], float)
        rmax = [x.adaptation.rho_max for x in d]
        self.proj = np.array([r is not None for r in rmax])
        self.rho_max = np.array([np.inf if r is None else r for r in rmax], float)
        # Levant differentiator (eq. 19): h = Ts/m, h·λ1, h·λ2 as the scalar block computes them
        h = self.Ts / self.m
        self.h = h
        self.hl1 = _col([h * float(x.differentiator.lambda1) for x in d])
        self.hl2 = _col([h * float(x.differentiator.lambda2) for x in d])
        # RBF network (eq. 16–18): μ_j = c_j [1, 1, 1]; centres (K, N, 3)
        self.centres = np.stack([diagonal_centres(N, x.network.centre_min, x.network.centre_max) for x in d])
        self.neg_inv_eta2 = np.array([-1.0 / (x.network.eta * x.network.eta) for x in d]).reshape(K, 1)
        self.N = N
        # saturation (eq. 7–8), nominal model (eq. 6) for G⁻¹ and G, auxiliary system (eq. 23)
        self.lo = -a([c.constraints.tau_min for c in cfgs], float)
        self.hi = a([c.constraints.tau_max for c in cfgs], float)
        p = [c.robot.params() for c in cfgs]
        self.gi_xy = _col([2.0 / (3.0 * q.b1) for q in p])
        self.gi_w = _col([1.0 / (3.0 * q.b2) for q in p])
        self.b1 = _col([q.b1 for q in p])
        self.b2 = np.array([q.b2 for q in p], float)
        self.K_lambda = _col([float(x.K_lambda) for x in d])
        # state
        self.W = np.zeros((K, 3, N))
        self.S = np.zeros((K, N))
        self.zeta1 = np.zeros((K, 3))
        self.zeta2 = np.zeros((K, 3))
        self.lam = np.zeros((K, 3))
        self.rho = self.rho0.copy()
        self.breach = np.zeros(K, bool)
        self._first = True
        # outputs of the last step (read by the evaluator)
        self.tau = np.zeros((K, 3))
        self.v = np.zeros((K, 3))
        self.s = np.zeros((K, 3))
        self.z1 = np.zeros((K, 3))
        self.z2 = np.zeros((K, 3))
        self.x1d = np.zeros(3)
        self.F_hat = np.zeros((K, 3))

    def reset(self) -> None:
        self.W.fill(0.0)
        self.zeta1.fill(0.0)
        self.zeta2.fill(0.0)
        self.lam.fill(0.0)
        self.rho[:] = self.rho0
        self.breach.fill(False)
        self._first = True

    def step(self, t: float, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        """One control period for all candidates: x1, x2 of shape (K, 3) → τ (K, 3); see DSCController.step."""
        xd, vd = self.ref.evaluate(t)
        xd_a, vd_a = np.array(xd), np.array(vd)
        self.x1d = xd_a
        # Step 1
        z1 = x1 - xd_a  # z1 = x1 − x1d
        alpha = vd_a - self.k1 * z1  # eq. 11: α = ẋ1d − K1 z1
        # Step 2
        z2 = x2 - alpha  # z2 = x2 − α
        if self.barrier:
            d1 = self.kb1sq - z1 * z1
            d2 = self.kb2sq - z2 * z2
            ok = (d1 > 0.0) & (d2 > 0.0)  # |z| ≥ kb (or NaN): constraint breach
            new = ~ok.all(axis=1) & ~self.breach
            s = z2 / d2  # s_i = z2 / (kb2² − z2²)
            psi = d2 * z1 / d1  # Ψ_i = (kb2² − z2²) z1 / (kb1² − z1²)
        else:
            new = ~np.isfinite(z1).all(axis=1) & ~self.breach
            s = z2  # eq. 47: s → z2
            psi = z1  # eq. 47: Ψ → z1
        if self._first:
            self.zeta1[:] = alpha  # ζ1(0) = α(0), ζ2(0) = 0
            self.zeta2.fill(0.0)
            self._first = False
        zeta2 = self.zeta2  # ζ2 ≈ α̇ (eq. 19)
        # RBF network (eq. 16–18), Z = x2
        D = self.centres - x2[:, None, :]
        np.square(D, out=D)
        q = np.add.reduce(D, axis=2)
        q *= self.neg_inv_eta2
        S = np.exp(q, out=self.S)
        Fh = np.matmul(self.W, S[:, :, None])[:, :, 0]
        # Control law
        rho = self.rho
        th = np.tanh(s / self.eps)
        # eq. 26: u = ζ2 − k2 z2 − ½ s − Ψ − Ŵᵀ S − ρ̂ tanh(s/ε) + k3 λ   (eq. 47: hs = k3 = 0, s = z2)
        u = zeta2 - self.k2 * z2 - self.half_s * s - psi - Fh - rho[:, None] * th + self.k3 * self.lam
        theta = x1[:, 2]
        new |= ~np.isfinite(theta) & ~self.breach
        # v = G⁻¹(θ) u: v_i = 2/(3 b1) (−sin(θ+α_i) u0 + cos(θ+α_i) u1) + u2 / (3 b2)
        st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
        sw = st * _CA + ct * _SA  # sin(θ + α_i) = sθ cα + cθ sα (wheel 0: α = 0 → sθ exactly, as the scalar code)
        cw = ct * _CA - st * _SA
        sw[:, 0:1], cw[:, 0:1] = st, ct
        v = self.gi_xy * (-sw * u[:, 0:1] + cw * u[:, 1:2]) + self.gi_w * u[:, 2:3]
        new |= ~np.isfinite(v).all(axis=1) & ~self.breach
        if self.barrier:
            tau = np.minimum(np.maximum(v, self.lo), self.hi)  # eq. 7–8: τ = sat(v)
            tau[np.isnan(v)] = 0.0
        else:
            tau = v.copy()
        # Adaptive laws (eq. 29), explicit Euler; with the dead zone (CONTROL.md §7) Ŵ_i is frozen and ρ̂ driven by
        # s̃ = s − δ sat(s/δ) in the band |s_i| ≤ δ_i
        Ts = self.Ts
        delta = self.delta  # 0 for the candidates without the dead zone: s̃ = s
        active = (np.abs(s) > delta) | self.no_dz
        sd = s - np.clip(s, -delta, delta)  # s − δ sat(s/δ): s − δ above the band, s + δ below, 0 inside
        terms = sd * np.tanh(sd / self.eps)
        st_sum = (terms[:, 0] + terms[:, 1]) + terms[:, 2]
        keep = np.where(active, self.keep, 1.0)  # 1 − Ts Γ σ, or 1: frozen in the band
        dW = ((s * active)[:, :, None] * S[:, None, :]) * self.GT
        self.W *= keep[:, :, None]
        self.W += dW
        rho_new = rho + Ts * self.gamma_rho * (st_sum - self.sigma_rho * rho)  # dρ̂/dt = γ_ρ (Σ s tanh − σ_ρ ρ̂)
        rho_new = np.where(self.proj, np.minimum(np.maximum(rho_new, 0.0), self.rho_max), rho_new)
        # Auxiliary system (eq. 23), Δτ = τ − v: λ += Ts (−K_λ λ + G(θ) Δτ)
        if self.barrier:
            dt_ = tau - v
            g0 = -self.b1[:, 0] * ((st[:, 0] * dt_[:, 0] + sw[:, 1] * dt_[:, 1]) + sw[:, 2] * dt_[:, 2])
            g1 = self.b1[:, 0] * ((ct[:, 0] * dt_[:, 0] + cw[:, 1] * dt_[:, 1]) + cw[:, 2] * dt_[:, 2])
            g2 = self.b2 * ((dt_[:, 0] + dt_[:, 1]) + dt_[:, 2])
            g = np.stack([g0, g1, g2], axis=1)
            self.lam += Ts * (-self.K_lambda * self.lam + g)
        # Dynamic surface: advance the differentiator with this period's α (eq. 19), explicit Euler sub-steps
        self._differentiate(alpha)
        # a candidate at a barrier or with a non-finite value: safe state (zero torque, latched); its internal
        # state is no longer used
        self.breach |= new
        tau[self.breach] = 0.0
        self.rho = rho_new
        self.tau, self.v, self.s, self.z1, self.z2, self.F_hat = tau, v, s, z1, z2, Fh
        return tau

    def _differentiate(self, alpha: np.ndarray) -> None:
        """Eq. 19 over one period, α held: e = ζ1 − α; ζ1 += h ζ2 − h λ1 |e|^½ sign(e); ζ2 −= h λ2 sign(e)."""
        z1, z2 = self.zeta1, self.zeta2
        h, hl1, hl2 = self.h, self.hl1, self.hl2
        e = np.empty_like(z1)
        r = np.empty_like(z1)
        sg = np.empty_like(z1)
        w = np.empty_like(z1)
        for _ in range(self.m):
            np.subtract(z1, alpha, out=e)  # eq. 19
            np.abs(e, out=r)
            np.sqrt(r, out=r)
            np.copysign(r, e, out=r)  # |e|^½ sign(e) (0 at e = 0)
            np.multiply(r, hl1, out=r)
            np.multiply(z2, h, out=w)
            np.subtract(w, r, out=w)  # h ζ2 − h λ1 |e|^½ sign(e), the scalar code's one increment
            np.add(z1, w, out=z1)
            np.sign(e, out=sg)
            np.multiply(sg, hl2, out=sg)
            np.subtract(z2, sg, out=z2)  # ζ̇2 = −λ2 sign(e)
