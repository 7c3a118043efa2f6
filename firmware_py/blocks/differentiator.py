"""Levant second-order sliding-mode (robust exact) differentiator, eq. 19.

    e = ζ1 − α,   ν = −λ1 |e|^½ sign(e) + ζ2,   ζ̇1 = ν,   ζ̇2 = −λ2 sign(e)

ζ1 → α and ζ2 → α̇ in finite time when |α̈| ≤ C, λ2 > C and λ1² ≥ 4C(λ2 + C)/(λ2 − C).
Integrated with explicit Euler sub-steps holding α fixed over the control period.
"""

from __future__ import annotations

import math

from firmware_py import kernels


def gain_condition_ok(lambda1: float, lambda2: float, C: float) -> bool:
    """Levant's sufficient gain condition for |α̈| ≤ C (eq. 19)."""
    return lambda2 > C and lambda1 * lambda1 >= 4.0 * C * (lambda2 + C) / (lambda2 - C) * (1.0 - 1e-12)


def min_lambda1(lambda2: float, C: float) -> float:
    """Smallest λ1 meeting the gain condition for a given λ2 > C."""
    assert lambda2 > C
    return math.sqrt(4.0 * C * (lambda2 + C) / (lambda2 - C))


class LevantDifferentiator:
    """One differentiator per axis on plain floats (the hot path allocates nothing of its own).

    Parameters
    ----------
    lambda1, lambda2 : float
        Gains of eq. 19.
    substeps : int
        Euler sub-steps per call of :meth:`update`.
    n : int
        Number of channels (3 for x, y, θ).
    compiled : bool
        Run the three-channel sub-steps in the compiled kernel (``firmware_py/kernels.py``) when it was built:
        the same operations in the same order, the same bits (``tests/test_kernels.py``). False: always the
        Python below, the reference.
    """

    __slots__ = ("_levant3", "lambda1", "lambda2", "n", "substeps", "zeta1", "zeta2")

    def __init__(self, lambda1: float, lambda2: float, substeps: int = 10, n: int = 3, compiled: bool = True) -> None:
        self.lambda1, self.lambda2, self.substeps, self.n = float(lambda1), float(lambda2), int(substeps), n
        self.zeta1 = [0.0] * n
        self.zeta2 = [0.0] * n
        self._levant3 = kernels.c.levant3 if compiled and kernels.c is not None and n == 3 else None

    def reset(self, alpha0: list[float] | tuple[float, ...]) -> None:
        """ζ1(0) = α(0), ζ2(0) = 0 (CONTROL.md §5)."""
        for i in range(self.n):
            self.zeta1[i] = float(alpha0[i])
            self.zeta2[i] = 0.0

    def update(self, alpha: list[float] | tuple[float, ...], Ts: float, substeps: int | None = None) -> None:
        """Advance ζ over Ts with α held fixed (eq. 19, explicit Euler, ``substeps`` steps of Ts/substeps).

        ``substeps`` defaults to the configured number; a caller integrating a longer period than usual (a
        skipped control period) passes more, to keep the sub-step length. Allocates nothing.
        """
        l1, l2 = self.lambda1, self.lambda2
        m = self.substeps if substeps is None else substeps
        h = Ts / m
        hl1, hl2 = h * l1, h * l2
        sqrt = math.sqrt
        z1s, z2s = self.zeta1, self.zeta2
        n = self.n
        if n == 3:  # the controller's case: the three axes side by side in one sub-step loop (same arithmetic)
            if self._levant3 is not None:
                self._levant3(z1s, z2s, alpha, m, h, hl1, hl2)  # eq. 19, the loop of _update3 in C
            else:
                self._update3(alpha, m, h, hl1, hl2)
            return
        i = 0
        while i < n:  # while loops: a range object per loop would be allocated on every call
            z1 = z1s[i]
            z2 = z2s[i]
            a = alpha[i]
            j = 0
            while j < m:
                j += 1
                e = z1 - a  # eq. 19
                if e > 0.0:
                    z1 += h * z2 - hl1 * sqrt(e)  # ζ̇1 = ν = −λ1 |e|^½ sign(e) + ζ2
                    z2 -= hl2  # ζ̇2 = −λ2 sign(e)
                elif e < 0.0:
                    z1 += h * z2 + hl1 * sqrt(-e)
                    z2 += hl2
                else:
                    z1 += h * z2
            z1s[i] = z1
            z2s[i] = z2
            i += 1

    def _update3(self, alpha: list[float] | tuple[float, ...], m: int, h: float, hl1: float, hl2: float) -> None:
        """:meth:`update` for three channels: each sub-step advances x, y, θ in turn (each channel's operations and
        their order are those of the general loop, so the result is the same bits); a third of the loop overhead."""
        sqrt = math.sqrt
        z1s, z2s = self.zeta1, self.zeta2
        a0, a1, a2 = alpha[0], alpha[1], alpha[2]
        p0, p1, p2 = z1s[0], z1s[1], z1s[2]  # ζ1 per axis
        q0, q1, q2 = z2s[0], z2s[1], z2s[2]  # ζ2 per axis
        j = 0
        while j < m:
            j += 1
            e = p0 - a0  # eq. 19
            if e > 0.0:
                p0 += h * q0 - hl1 * sqrt(e)
                q0 -= hl2
            elif e < 0.0:
                p0 += h * q0 + hl1 * sqrt(-e)
                q0 += hl2
            else:
                p0 += h * q0
            e = p1 - a1
            if e > 0.0:
                p1 += h * q1 - hl1 * sqrt(e)
                q1 -= hl2
            elif e < 0.0:
                p1 += h * q1 + hl1 * sqrt(-e)
                q1 += hl2
            else:
                p1 += h * q1
            e = p2 - a2
            if e > 0.0:
                p2 += h * q2 - hl1 * sqrt(e)
                q2 -= hl2
            elif e < 0.0:
                p2 += h * q2 + hl1 * sqrt(-e)
                q2 += hl2
            else:
                p2 += h * q2
        z1s[0], z1s[1], z1s[2] = p0, p1, p2
        z2s[0], z2s[1], z2s[2] = q0, q1, q2
