"""Dynamic surface controllers: BLF neural adaptive DSC (eq. 26) and its quadratic comparison (eq. 47).

Both follow the paper's derivation order in :meth:`DSCController.step`: step 1 (z1, α, eq. 11) → the
differentiator (eq. 19) → step 2 (z2, s, Ψ) → network (eq. 16–18) → law (eq. 26 / eq. 47) → saturation
(eq. 7–8) → adaptation (eq. 29) → auxiliary system (eq. 23). They differ only where the paper says they do:
the quadratic one uses s → z2, Ψ → z1, has no −½ s and no k3 λ terms and is unsaturated.

A departure from the paper, off unless configured (``dsc.adaptation``, CONTROL.md §7): a dead zone on s in the
adaptive laws of eq. 29 and a projection of ρ̂ (:meth:`DSCController._adapt_dead_zone`), for measured signals.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from firmware_py import breach, kernels
from firmware_py.blocks.antiwindup import AuxiliarySystem
from firmware_py.blocks.differentiator import LevantDifferentiator
from firmware_py.blocks.rbf import RBFNetwork, diagonal_centres
from firmware_py.blocks.saturation import Saturation
from firmware_py.config import Config
from firmware_py.controllers.base import SIGNALS, Controller
from firmware_py.model import _CA1, _CA2, _SA1, _SA2
from firmware_py.noise import dead_zone_width

_O = {k: v[0] for k, v in SIGNALS.items()}


class DSCController(Controller):
    """Shared machinery of eq. 26 and eq. 47; see the subclasses."""

    #: barrier Lyapunov functions (s, Ψ of CONTROL.md §3) or quadratic (s → z2, Ψ → z1)
    barrier: ClassVar[bool] = True

    def __init__(self, cfg: Config, compiled: bool = True) -> None:
        super().__init__(cfg)
        d = cfg.dsc
        self.k1, self.k2 = d.k1, d.k2
        self.k3 = d.k3 if self.barrier else (0.0, 0.0, 0.0)
        self.half_s = d.half_s_gain if self.barrier else 0.0
        self.eps = d.eps
        self.kb1sq = tuple(k * k for k in d.kb1)
        self.kb2sq = tuple(k * k for k in d.kb2)
        self.Gamma, self.sigma = d.network.Gamma, d.network.sigma
        self.gamma_rho, self.sigma_rho, self.rho0 = d.robust.gamma_rho, d.robust.sigma_rho, d.robust.rho0
        # noise-robust adaptation (CONTROL.md §7), a departure from the paper's eq. 29: a dead zone of half-width δ
        # on s, a projection of ρ̂ onto [0, rho_max]; both off in the paper's law
        self.dead_zone = d.adaptation.dead_zone
        self.delta = dead_zone_width(cfg)
        self.rho_max = d.adaptation.rho_max
        self.diff = LevantDifferentiator(d.differentiator.lambda1, d.differentiator.lambda2,
                                         d.differentiator.substeps)
        self.net = RBFNetwork(
            diagonal_centres(d.network.n_centres, d.network.centre_min, d.network.centre_max), d.network.eta
        )
        self.sat = Saturation(cfg.constraints.tau_min, cfg.constraints.tau_max)
        self.aux = AuxiliarySystem(d.K_lambda, self.model)
        # per-step scratch on plain floats (lists are allocated once here)
        self._z1 = [0.0] * 3
        self._z2 = [0.0] * 3
        self._alpha = [0.0] * 3
        self._s = [0.0] * 3
        self._psi = [0.0] * 3
        self._u = [0.0] * 3
        self._q = [0.0] * 3  # x1 as floats
        self._qd = [0.0] * 3  # x2 as floats (the network's input Z)
        self._Fh = [0.0] * 3  # F̂ as floats
        o = _O["s"]
        self._s_arr = self.signals[o : o + 3]  # s in the signals (written once per step)
        self._s_dz = [0.0] * 3  # dead zone: s_i where |s_i| > δ_i, else 0
        self._leak = [1.0] * 3  # dead zone: per channel 1 − Ts Γ σ where |s_i| > δ_i, else 1 (frozen)
        self.rho = self.rho0
        self._first = True
        #: the step's arithmetic in the compiled kernel (firmware_py/kernels.py), when built and ``compiled``:
        #: the expressions of :meth:`step` below in the same order on the same state (the differentiator's and
        #: the auxiliary system's lists, the network's arrays, ``signals``); tests/test_kernels.py holds it to
        #: the Python. None: the Python runs.
        self._core = (kernels.c.DSCCore(self.net._core, self.signals, self._core_params(), self.diff.zeta1,
                                        self.diff.zeta2, self.aux.lam)
                      if compiled and kernels.c is not None and self.net._core is not None else None)

    def _core_params(self) -> tuple[float, ...]:
        """The parameters of the compiled step, in the order of ``_kernels.c`` (enum P_*), as floats."""
        m = self.model
        return tuple(float(v) for v in (
            self.barrier, self.saturating, self.dead_zone, self.rho_max is not None,
            0.0 if self.rho_max is None else self.rho_max,
            *self.k1, *self.k2, *self.k3, *self.kb1sq, *self.kb2sq, *self.delta, *self.sat.lo, *self.sat.hi,
            self.half_s, self.eps, self.Gamma, self.sigma, self.gamma_rho, self.sigma_rho, self.aux.K_lambda,
            m._gi_xy, m._gi_w, m.b1, m.b2, _CA1, _SA1, _CA2, _SA2, self.Ts,
            self.diff.lambda1, self.diff.lambda2, self.diff.substeps,
        ))

    def reset(self) -> None:
        super().reset()
        self.net.reset()
        self.aux.reset()
        self.diff.reset((0.0, 0.0, 0.0))
        self.rho = self.rho0
        self._first = True

    def step(self, t: float, x1: Sequence[float], x2: Sequence[float], dt: float | None = None) -> np.ndarray:
        """One control step (CONTROL.md §3) at time t; the integrators advance by ``dt`` (default Ts).

        ``dt`` is the period this step stands for: the time since the previous step as the loop measured it,
        so that a skipped period is a longer step for the differentiator (eq. 19), the adaptive laws (eq. 29)
        and the auxiliary system (eq. 23) instead of silently slowing their clocks. The caller bounds it.
        Allocates nothing when x1, x2 are lists (numpy arrays work too: their elements become numpy scalars).
        """
        if self.breach:
            return self.tau
        xd, vd = self.ref.evaluate(t)
        core = self._core
        if core is not None:  # the same step, in C
            code = core.step(x1, x2, xd, vd, dt, self.rho, self._first)
            if code == 0:
                self._first = False
                self.rho = self.signals.item(_O["rho_hat"])
                return self.tau
            return self._core_breach(code)
        q, qd = self._q, self._qd
        q[0], q[1], q[2] = x1[0], x1[1], x1[2]
        qd[0], qd[1], qd[2] = x2[0], x2[1], x2[2]
        k1, kb1sq, kb2sq = self.k1, self.kb1sq, self.kb2sq
        z1, z2, alpha, s, psi = self._z1, self._z2, self._alpha, self._s, self._psi
        barrier = self.barrier
        i = 0
        while i < 3:  # (while, not for-range: no iterator object per step)
            # Step 1
            e1 = q[i] - xd[i]  # z1 = x1 − x1d
            a = vd[i] - k1[i] * e1  # eq. 11: α = ẋ1d − K1 z1
            # Step 2
            e2 = qd[i] - a  # z2 = x2 − α
            z1[i], alpha[i], z2[i] = e1, a, e2
            if barrier:
                d1 = kb1sq[i] - e1 * e1
                d2 = kb2sq[i] - e2 * e2
                if not (d1 > 0.0 and d2 > 0.0):  # |z| ≥ kb (or NaN): constraint breach
                    self._log(xd, vd)
                    return self._safe(breach.BARRIER,
                                      f"barrier reached on axis {i}: |z1| = {abs(e1):.4g}, |z2| = {abs(e2):.4g}")
                s[i] = e2 / d2  # s_i = z2 / (kb2² − z2²)
                psi[i] = d2 * e1 / d1  # Ψ_i = (kb2² − z2²) z1 / (kb1² − z1²)
            else:
                s[i] = e2  # eq. 47: s → z2
                psi[i] = e1  # eq. 47: Ψ → z1
            i += 1
        if self._first:
            self.diff.reset(alpha)  # ζ1(0) = α(0), ζ2(0) = 0
            self._first = False
        zeta2 = self.diff.zeta2  # ζ2 ≈ α̇ (eq. 19)
        # RBF network (eq. 16–18), Z = x2
        self.net.basis(qd)
        Fh_arr = self.net.output()
        Fh = self._Fh
        Fh[0], Fh[1], Fh[2] = Fh_arr.item(0), Fh_arr.item(1), Fh_arr.item(2)
        # Control law
        rho, eps, k2, k3, hs = self.rho, self.eps, self.k2, self.k3, self.half_s
        lam = self.aux.lam
        u = self._u
        tanh = math.tanh
        st = 0.0
        i = 0
        while i < 3:
            si = s[i]
            th = tanh(si / eps)
            st += si * th
            # eq. 26: u = ζ2 − k2 z2 − ½ s − Ψ − Ŵᵀ S − ρ̂ tanh(s/ε) + k3 λ   (eq. 47: hs = k3 = 0, s = z2)
            u[i] = zeta2[i] - k2[i] * z2[i] - hs * si - psi[i] - Fh[i] - rho * th + k3[i] * lam[i]
            i += 1
        theta = q[2]
        if not theta - theta == 0.0:  # θ NaN/±Inf (eq. 47 has no barrier to catch it): G⁻¹(θ) is undefined
            self._log(xd, vd)
            return self._safe(breach.NON_FINITE_STATE, "non-finite state")
        v0, v1, v2 = self.model.g_inv_apply(theta, u[0], u[1], u[2])  # v = G⁻¹(θ) u
        if not (v0 - v0 == 0.0 and v1 - v1 == 0.0 and v2 - v2 == 0.0):  # NaN or ±Inf
            self._log(xd, vd)
            return self._safe(breach.NON_FINITE_DEMAND, "non-finite torque demand")
        sig, tau = self.signals, self.tau
        if self.saturating:
            sat = self.sat  # (a bound method kept in a local would be an allocation)
            t0, t1, t2 = sat.clip(0, v0), sat.clip(1, v1), sat.clip(2, v2)  # eq. 7–8: τ = sat(v)
        else:
            t0, t1, t2 = v0, v1, v2
        tau[0], tau[1], tau[2] = t0, t1, t2
        o = _O["v"]
        sig[o], sig[o + 1], sig[o + 2] = v0, v1, v2
        # Adaptive laws (eq. 29), explicit Euler
        self._s_arr[0], self._s_arr[1], self._s_arr[2] = s[0], s[1], s[2]
        Ts = self.Ts if dt is None else dt  # the period this step integrates over
        if self.dead_zone:
            st = self._adapt_dead_zone(s, eps, Ts)
        else:
            self.net.adapt3(s, self.Gamma, self.sigma, Ts)  # dŴ_i/dt = Γ (S s_i − σ Ŵ_i)
        rho = rho + Ts * self.gamma_rho * (st - self.sigma_rho * rho)  # dρ̂/dt = γ_ρ (Σ s tanh(s/ε) − σ_ρ ρ̂)
        rmax = self.rho_max
        if rmax is not None:  # projection of ρ̂ onto [0, rho_max] (CONTROL.md §7; not in the paper)
            rho = 0.0 if rho < 0.0 else (rmax if rho > rmax else rho)
        self.rho = rho
        # Auxiliary system (eq. 23), Δτ = τ − v
        if self.saturating:
            self.aux.update(theta, t0 - v0, t1 - v1, t2 - v2, Ts)
        # Dynamic surface: advance the differentiator with this period's α (eq. 19); a longer period keeps
        # the sub-step length (up to 4× the sub-steps, then longer sub-steps)
        if dt is None:
            self.diff.update(alpha, Ts)
        else:
            self.diff.update(alpha, Ts, self._diff_substeps(Ts))
        self._log(xd, vd)
        return tau

    def _core_breach(self, code: int) -> np.ndarray:
        """The safe state after the compiled step reported a breach (its codes: see ``DSCCore.step``)."""
        if code >= 4:
            self._first = False  # (the differentiator was reset before the check, as in the Python)
            if code == 4:
                return self._safe(breach.NON_FINITE_STATE, "non-finite state")
            return self._safe(breach.NON_FINITE_DEMAND, "non-finite torque demand")
        i = code - 1
        e1, e2 = self.signals.item(_O["z1"] + i), self.signals.item(_O["z2"] + i)
        return self._safe(breach.BARRIER, f"barrier reached on axis {i}: |z1| = {abs(e1):.4g}, |z2| = {abs(e2):.4g}")

    def _diff_substeps(self, dt: float) -> int:
        """Sub-steps of the differentiator for a period dt: the configured number per Ts, at most 4× that."""
        n = self.diff.substeps
        r = dt / self.Ts
        if r <= 1.5:
            return n
        return n * (2 if r <= 2.5 else (3 if r <= 3.5 else 4))

    def _adapt_dead_zone(self, s: list[float], eps: float, Ts: float) -> float:
        """Eq. 29 with a dead zone on s — a departure from the paper (CONTROL.md §7, README "Noise-robust adaptation").

            dŴ_i/dt = Γ (S(Z) s_i − σ Ŵ_i)   while |s_i| > δ_i;   0 in the band (Ŵ_i frozen: no learning, no leakage)
            dρ̂/dt  = γ_ρ (Σ_i s̃_i tanh(s̃_i/ε) − σ_ρ ρ̂),   s̃_i = s_i − δ_i sat(s_i/δ_i)

        The network weights are updated here; returns Σ s̃ tanh(s̃/ε) for the ρ̂ law.
        """
        delta, sw, leak = self.delta, self._s_dz, self._leak
        keep = 1.0 - Ts * self.Gamma * self.sigma
        tanh = math.tanh
        st = 0.0
        i = 0
        while i < 3:  # (while, not for-range: no iterator object per step)
            si, di = s[i], delta[i]
            i += 1
            if si > di:
                sd = si - di
            elif si < -di:
                sd = si + di
            else:
                sw[i - 1] = 0.0
                leak[i - 1] = 1.0
                continue
            st += sd * tanh(sd / eps)
            sw[i - 1] = si
            leak[i - 1] = keep
        self.net.adapt_rows3(sw, leak, self.Gamma, Ts)
        return st

    def _log(self, xd: tuple[float, ...], vd: tuple[float, ...]) -> None:
        """Copy this step's internals into ``signals`` (3 floats per write; no allocation)."""
        sig = self.signals
        lam, zeta2, Fh = self.aux.lam, self.diff.zeta2, self._Fh
        z1, z2, alpha = self._z1, self._z2, self._alpha
        sig[0], sig[1], sig[2] = xd
        sig[3], sig[4], sig[5] = vd
        sig[6], sig[7], sig[8] = z1[0], z1[1], z1[2]
        sig[9], sig[10], sig[11] = z2[0], z2[1], z2[2]
        sig[12], sig[13], sig[14] = alpha[0], alpha[1], alpha[2]
        sig[15], sig[16], sig[17] = zeta2[0], zeta2[1], zeta2[2]
        sig[21], sig[22], sig[23] = Fh[0], Fh[1], Fh[2]
        sig[24], sig[25], sig[26] = lam[0], lam[1], lam[2]
        sig[33] = self.rho


assert (_O["x1d"], _O["x1d_dot"], _O["z1"], _O["z2"], _O["alpha"], _O["zeta2"], _O["s"], _O["F_hat"],
        _O["lam"], _O["v"], _O["tau"], _O["rho_hat"]) == (0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33)


class BLFDSC(DSCController):
    """Neural adaptive dynamic surface control with barrier Lyapunov functions and anti-windup (eq. 26)."""

    name = "blf-dsc"
    barrier = True
    saturating = True


class QuadraticDSC(DSCController):
    """The paper's comparison: quadratic Lyapunov functions, no compensator, unsaturated (eq. 47)."""

    name = "quadratic-dsc"
    barrier = False
    saturating = False
