"""Auxiliary anti-windup system, eq. 23: λ̇ = −K_λ λ + G(θ) Δτ, λ(0) = 0."""

from __future__ import annotations

from firmware_py.model import ReducedModel


class AuxiliarySystem:
    """λ ∈ R³ driven by the saturation excess Δτ = τ − v; zero unless saturation acts.

    Parameters
    ----------
    K_lambda : float
        Decay rate K_λ [1/s]; stability needs K_λ > ½ + k3² (CONTROL.md §3).
    model : ReducedModel
        Nominal model providing G(θ).
    """

    __slots__ = ("K_lambda", "lam", "model")

    def __init__(self, K_lambda: float, model: ReducedModel) -> None:
        self.K_lambda = float(K_lambda)
        self.model = model
        self.lam = [0.0, 0.0, 0.0]

    def reset(self) -> None:
        self.lam[0] = self.lam[1] = self.lam[2] = 0.0

    def update(self, theta: float, d0: float, d1: float, d2: float, Ts: float) -> None:
        """One explicit Euler step of eq. 23 with Δτ = (d0, d1, d2)."""
        g0, g1, g2 = self.model.g_apply(theta, d0, d1, d2)
        lam, K = self.lam, self.K_lambda
        lam[0] += Ts * (-K * lam[0] + g0)  # eq. 23
        lam[1] += Ts * (-K * lam[1] + g1)
        lam[2] += Ts * (-K * lam[2] + g2)
