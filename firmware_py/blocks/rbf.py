"""RBF network F̂_i = Ŵ_iᵀ S(Z) (eq. 16–18) and its σ-modified adaptive law (eq. 29).

S_j(Z) = exp(−‖Z − μ_j‖² / η²), one weight vector Ŵ_i ∈ R^N per output channel, Z = x2.
With the compiled kernel (``firmware_py/kernels.py``), the same arithmetic runs in C on the same arrays (bound
once: ``W``, ``S``, ``F_hat`` are written in place, never rebound). All arrays are allocated in the constructor;
:meth:`basis`, :meth:`output` and :meth:`adapt` write in place and
allocate nothing: every numpy call has operands of one shape, or 0-d arrays, or is a matrix product (a
broadcast ufunc such as ``centres − Z`` would allocate an iterator on every call). The results are the same
bits as the direct broadcast expressions (``tests/test_blocks.py``).
"""

from __future__ import annotations

import numpy as np

from firmware_py import kernels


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
    compiled : bool
        Do the arithmetic of :meth:`basis`, :meth:`output`, :meth:`adapt` and :meth:`adapt_rows` in the compiled
        kernel (``firmware_py/kernels.py``) when it was built: the same operations on the same arrays, one loop
        instead of a numpy call per operation; within 1e-12 of the numpy path (``tests/test_kernels.py``: exp
        and the dot product's summation order differ by an ulp). False: always numpy, the reference.
    """

    def __init__(self, centres: np.ndarray, eta: float, n_out: int = 3, compiled: bool = True) -> None:
        self.centres = np.ascontiguousarray(centres, dtype=float)
        N, dim = self.centres.shape
        self.N, self.dim, self.n_out = N, dim, n_out
        self.neg_inv_eta2 = -1.0 / (eta * eta)
        self.W = np.zeros((n_out, N))  # Ŵ, row i = Ŵ_iᵀ
        self.S = np.zeros(N)  # S(Z)
        self.F_hat = np.zeros(n_out)  # Ŵᵀ S
        self._D = np.empty((N, dim))
        self._D_cols = [self._D[:, k] for k in range(dim)]
        self._q = np.empty(N)
        self._dW = np.empty((n_out, N))
        self._ones = np.ones((N, 1))
        self._Z = np.zeros((1, dim))  # the input, as a row
        self._z = self._Z[0]
        self._Zrep = np.empty((N, dim))  # every row = Z
        self._S_row = self.S.reshape(1, N)
        self._k_eta = np.array(self.neg_inv_eta2)  # 0-d: scalar operands without conversion
        self._one = np.array(1.0)
        self._k_gain = np.array(0.0)
        self._k_decay = np.array(0.0)
        self._s_src: np.ndarray | None = None
        self._s_col = np.zeros((n_out, 1))
        self._rows_src: np.ndarray | None = None
        self._rows_col = np.zeros((n_out, 1))
        self._ones_row = np.ones((1, N))
        self._keep = np.empty((n_out, N))
        self._s3 = np.zeros(n_out)  # adapt3 / adapt_rows3 on the numpy path: the floats, copied in
        self._keep3 = np.ones((n_out, 1))
        self._core = (kernels.c.RBFCore(self.centres, self.W, self.S, self.F_hat, self.neg_inv_eta2)
                      if compiled and kernels.c is not None and n_out == 3 and dim <= 16 else None)

    def reset(self, W0: float = 0.0) -> None:
        self.W.fill(W0)
        self.S.fill(0.0)
        self.F_hat.fill(0.0)

    def basis(self, Z: np.ndarray | list[float]) -> np.ndarray:
        """S(Z) into ``self.S`` (eq. 17): S_j = exp(−‖Z − μ_j‖² / η²)."""
        core = self._core
        if core is not None and type(Z) is list:
            core.basis(Z)  # the arithmetic below, in C
            return self.S
        z, dim = self._z, self.dim
        k = 0
        while k < dim:  # (no range object: nothing allocated)
            z[k] = Z[k]
            k += 1
        np.dot(self._ones, self._Z, out=self._Zrep)  # Zrep_j = 1 · Z (exact)
        D = self._D
        np.subtract(self.centres, self._Zrep, out=D)  # μ_j − Z
        np.square(D, out=D)
        cols, q = self._D_cols, self._q
        if dim == 1:
            np.multiply(cols[0], self._one, out=q)
        else:
            np.add(cols[0], cols[1], out=q)  # Σ_k (…)², in the order of np.add.reduce over a row
            k = 2
            while k < dim:
                np.add(q, cols[k], out=q)
                k += 1
        np.multiply(q, self._k_eta, out=q)
        np.exp(q, out=self.S)
        return self.S

    def output(self) -> np.ndarray:
        """F̂ = Ŵᵀ S into ``self.F_hat`` (eq. 18); call :meth:`basis` first."""
        core = self._core
        if core is not None:
            core.output()
            return self.F_hat
        np.dot(self.W, self.S, out=self.F_hat)
        return self.F_hat

    def adapt(self, s: np.ndarray, Gamma: float, sigma: float, dt: float) -> None:
        """One Euler step of dŴ_i/dt = Γ (S(Z) s_i − σ Ŵ_i) (eq. 29), for all channels i at once.

        ``s`` is an array of ``n_out`` values; pass the same array every call (its column view is kept).
        """
        if s is not self._s_src:
            self._s_src = s
            self._s_col = s.reshape(-1, 1)
        dW = self._dW
        np.dot(self._s_col, self._S_row, out=dW)  # s_i S_j: the outer product, exactly
        self._k_gain[()] = dt * Gamma
        self._k_decay[()] = 1.0 - dt * Gamma * sigma
        np.multiply(dW, self._k_gain, out=dW)
        np.multiply(self.W, self._k_decay, out=self.W)
        np.add(self.W, dW, out=self.W)

    def adapt_rows(self, s: np.ndarray, keep: np.ndarray, Gamma: float, dt: float) -> None:
        """One Euler step with a leakage factor per channel: Ŵ_i ← keep_i Ŵ_i + dt Γ S(Z) s_i.

        ``keep`` has shape (n_out, 1): 1 − dt Γ σ for the σ-modified law of eq. 29, 1 with s_i = 0 to freeze a
        channel (the dead zone of CONTROL.md §7); the arithmetic is that of :meth:`adapt`. Pass the same ``s``
        and ``keep`` arrays every call (their views are kept); allocates nothing.
        """
        if s is not self._rows_src:
            self._rows_src = s
            self._rows_col = s.reshape(-1, 1)
        dW = self._dW
        np.dot(self._rows_col, self._S_row, out=dW)  # s_i S_j, exactly
        self._k_gain[()] = dt * Gamma
        np.multiply(dW, self._k_gain, out=dW)
        np.dot(keep, self._ones_row, out=self._keep)  # keep_i in every column of row i (exact)
        np.multiply(self.W, self._keep, out=self.W)
        np.add(self.W, dW, out=self.W)

    def adapt3(self, s: list[float], Gamma: float, sigma: float, dt: float) -> None:
        """:meth:`adapt` for three channels, ``s`` as three floats (the controller's case); allocates nothing."""
        core = self._core
        if core is not None:
            keep = 1.0 - dt * Gamma * sigma  # the bits of the numpy path's _k_decay
            core.adapt(dt * Gamma, s[0], s[1], s[2], keep, keep, keep)  # eq. 29, in C
            return
        a = self._s3
        a[0], a[1], a[2] = s[0], s[1], s[2]
        self.adapt(a, Gamma, sigma, dt)

    def adapt_rows3(self, s: list[float], keep: list[float], Gamma: float, dt: float) -> None:
        """:meth:`adapt_rows` for three channels, ``s`` and ``keep`` as three floats each; allocates nothing."""
        core = self._core
        if core is not None:
            core.adapt(dt * Gamma, s[0], s[1], s[2], keep[0], keep[1], keep[2])  # eq. 29 per channel, in C
            return
        a, k = self._s3, self._keep3
        a[0], a[1], a[2] = s[0], s[1], s[2]
        k[0, 0], k[1, 0], k[2, 0] = keep[0], keep[1], keep[2]
        self.adapt_rows(a, k, Gamma, dt)
