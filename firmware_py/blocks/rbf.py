"""RBF network F̂_i = Ŵ_iᵀ S(Z) (eq. 16–18) and its σ-modified adaptive law (eq. 29).

S_j(Z) = exp(−‖Z − μ_j‖² / η²), one weight vector Ŵ_i ∈ R^N per output channel, Z = x2.
All arrays are allocated in the constructor; :meth:`basis`, :meth:`output` and :meth:`adapt` write in place.
"""

from __future__ import annotations

import numpy as np


def diagonal_centres(n: int, lo: float, hi: float, dim: int = 3) -> np.ndarray:
    """μ_j = c_j [1, …, 1]ᵀ with c_j evenly spaced on [lo, hi] (CONTROL.md §3, [chosen])."""
    c = np.linspace(lo, hi, n) if n > 1 else np.array([(lo + hi) / 2.0])
    return np.repeat(c[:, None], dim, axis=1)


class RBFNetwork:
    """Gaussian RBF network with n_out output channels.

    Parameters
    ----------
    centres : ndarray, shape (N, dim)
        Node centres μ_j.
    eta : float
        Width η of every node.
    n_out : int
        Output channels (3: one per axis).
    """

    def __init__(self, centres: np.ndarray, eta: float, n_out: int = 3) -> None:
        self.centres = np.ascontiguousarray(centres, dtype=float)
        N, dim = self.centres.shape
        self.N, self.dim, self.n_out = N, dim, n_out
        self.neg_inv_eta2 = -1.0 / (eta * eta)
        self.W = np.zeros((n_out, N))  # Ŵ, row i = Ŵ_iᵀ
        self.S = np.zeros(N)  # S(Z)
        self.F_hat = np.zeros(n_out)  # Ŵᵀ S
        self._D = np.empty((N, dim))
        self._q = np.empty(N)
        self._dW = np.empty((n_out, N))

    def reset(self, W0: float = 0.0) -> None:
        self.W.fill(W0)
        self.S.fill(0.0)
        self.F_hat.fill(0.0)

    def basis(self, Z: np.ndarray) -> np.ndarray:
        """S(Z) into ``self.S`` (eq. 17)."""
        np.subtract(self.centres, Z, out=self._D)
        np.square(self._D, out=self._D)
        np.add.reduce(self._D, axis=1, out=self._q)
        np.multiply(self._q, self.neg_inv_eta2, out=self._q)
        np.exp(self._q, out=self.S)
        return self.S

    def output(self) -> np.ndarray:
        """F̂ = Ŵᵀ S into ``self.F_hat`` (eq. 18); call :meth:`basis` first."""
        np.dot(self.W, self.S, out=self.F_hat)
        return self.F_hat

    def adapt(self, s: np.ndarray, Gamma: float, sigma: float, dt: float) -> None:
        """One Euler step of dŴ_i/dt = Γ (S(Z) s_i − σ Ŵ_i) (eq. 29), for all channels i at once."""
        np.multiply.outer(s, self.S, out=self._dW)
        np.multiply(self._dW, dt * Gamma, out=self._dW)
        np.multiply(self.W, 1.0 - dt * Gamma * sigma, out=self.W)
        np.add(self.W, self._dW, out=self.W)

    def adapt_rows(self, s: np.ndarray, keep: np.ndarray, Gamma: float, dt: float) -> None:
        """One Euler step with a leakage factor per channel: Ŵ_i ← keep_i Ŵ_i + dt Γ S(Z) s_i.

        ``keep`` has shape (n_out, 1): 1 − dt Γ σ for the σ-modified law of eq. 29, 1 with s_i = 0 to freeze a
        channel (the dead zone of CONTROL.md §7); the arithmetic is that of :meth:`adapt`.
        """
        np.multiply.outer(s, self.S, out=self._dW)
        np.multiply(self._dW, dt * Gamma, out=self._dW)
        np.multiply(self.W, keep, out=self.W)
        np.add(self.W, self._dW, out=self.W)
