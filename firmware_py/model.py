"""Model of the three-wheeled omnidirectional robot (CONTROL.md §1).

Two forms of the same equations:

* array functions (``wheel_matrix``, ``input_matrix``, ``input_matrix_inv``, ``drift``,
  ``reduced_dynamics``, ``full_dynamics``) — readable, used by tests, estimator set-up and offline tools;
* :class:`ReducedModel`, the same reduced dynamics (eq. 5–6) on plain floats, for the hot paths: the
  controller's ``G⁻¹ u`` and the plant's RK4. Shared by controller (nominal parameters) and plant (true ones).

State: x1 = q = [x, y, θ], x2 = q̇ = [vx, vy, ω] (world frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Body angles α_i of the three wheels (eq. 2).
WHEEL_ANGLES = (0.0, 2.0 * math.pi / 3.0, 4.0 * math.pi / 3.0)
_COS_A = tuple(math.cos(a) for a in WHEEL_ANGLES)
_SIN_A = tuple(math.sin(a) for a in WHEEL_ANGLES)
# the same as module floats for the hot paths (a tuple subscript per use costs more)
_CA1, _SA1, _CA2, _SA2 = _COS_A[1], _SIN_A[1], _COS_A[2], _SIN_A[2]


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of the robot (eq. 3–4).

    Parameters
    ----------
    m : float
        Mass [kg].
    Iv : float
        Body moment of inertia about the vertical axis [kg·m²].
    Iw : float
        Wheel (+ rotor) moment of inertia [kg·m²].
    r : float
        Wheel radius [m].
    L : float
        Distance from the centre to each wheel [m].
    c : float
        Viscous friction of each wheel [N·m·s] (the uncertain part; the controller does not use it).
    k : float
        Torque gain of each wheel drive (dimensionless).
    """

    m: float
    Iv: float
    Iw: float
    r: float
    L: float
    c: float
    k: float

    @property
    def D1(self) -> float:
        """D1 = 3 I_w + 2 m r² (eq. 6)."""
        return 3.0 * self.Iw + 2.0 * self.m * self.r**2

    @property
    def D2(self) -> float:
        """D2 = 3 I_w L² + I_v r² (eq. 6)."""
        return 3.0 * self.Iw * self.L**2 + self.Iv * self.r**2

    @property
    def a1(self) -> float:
        return -3.0 * self.c / self.D1  # eq. 6

    @property
    def a2(self) -> float:
        return 3.0 * self.Iw / self.D1  # eq. 6

    @property
    def a3(self) -> float:
        return -3.0 * self.c * self.L**2 / self.D2  # eq. 6

    @property
    def b1(self) -> float:
        return 2.0 * self.k * self.r / self.D1  # eq. 6

    @property
    def b2(self) -> float:
        return self.k * self.r * self.L / self.D2  # eq. 6


# --------------------------------------------------------------------------------------------------
# Array forms
# --------------------------------------------------------------------------------------------------


def wheel_matrix(theta: float, L: float, out: np.ndarray | None = None) -> np.ndarray:
    """P(θ) of eq. 2: ω_w = (1/r) P(θ) q̇; rows i = [−sin(θ+α_i), cos(θ+α_i), L]."""
    if out is None:
        out = np.empty((3, 3))
    for i, a in enumerate(WHEEL_ANGLES):
        out[i, 0] = -math.sin(theta + a)
        out[i, 1] = math.cos(theta + a)
        out[i, 2] = L
    return out


def input_matrix(theta: float, p: RobotParams, out: np.ndarray | None = None) -> np.ndarray:
    """G(θ) = diag(b1, b1, b2/L) P(θ)ᵀ (eq. 6)."""
    P = wheel_matrix(theta, p.L)
    if out is None:
        out = np.empty((3, 3))
    np.multiply(np.array([[p.b1], [p.b1], [p.b2 / p.L]]), P.T, out=out)
    return out


def input_matrix_inv(theta: float, p: RobotParams, out: np.ndarray | None = None) -> np.ndarray:
    """G⁻¹(θ) = P(θ) diag(2/(3 b1), 2/(3 b1), 1/(3 L b2)) (eq. 6, from Pᵀ P = diag(3/2, 3/2, 3L²))."""
    P = wheel_matrix(theta, p.L)
    if out is None:
        out = np.empty((3, 3))
    np.multiply(P, np.array([2.0 / (3.0 * p.b1), 2.0 / (3.0 * p.b1), 1.0 / (3.0 * p.L * p.b2)]), out=out)
    return out


def drift(x2: np.ndarray, p: RobotParams, out: np.ndarray | None = None) -> np.ndarray:
    """F(x2) = A(ω) x2, A = [[a1, −a2 ω, 0], [a2 ω, a1, 0], [0, 0, a3]] (eq. 6)."""
    if out is None:
        out = np.empty(3)
    vx, vy, w = float(x2[0]), float(x2[1]), float(x2[2])
    out[0] = p.a1 * vx - p.a2 * w * vy
    out[1] = p.a2 * w * vx + p.a1 * vy
    out[2] = p.a3 * w
    return out


def reduced_dynamics(
    theta: float, x2: np.ndarray, tau: np.ndarray, tau_d: np.ndarray, p: RobotParams
) -> np.ndarray:
    """ẋ2 = F(x2) + G(θ) τ + G(θ) τ_d (eq. 5)."""
    G = input_matrix(theta, p)
    return drift(x2, p) + G @ (np.asarray(tau, float) + np.asarray(tau_d, float))


def full_dynamics(
    theta: float, x2: np.ndarray, tau: np.ndarray, tau_d: np.ndarray, p: RobotParams
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the wheel-level equations (eq. 3–4) for [q̈, f] directly (a 6×6 linear system).

    Rigid body:  diag(m, m, I_v) q̈ − Pᵀ f = 0                                     (eq. 4)
    Wheels:      (I_w/r) P q̈ + r f = k (τ + τ_d) − (c/r) P q̇ − (I_w/r) Ṗ q̇      (eq. 3, ω_w = P q̇ / r)

    Returns
    -------
    qdd, f : ndarray
        World-frame acceleration and the three traction forces [N].
    """
    x2 = np.asarray(x2, float)
    P = wheel_matrix(theta, p.L)
    w = x2[2]
    # dP/dt = ω dP/dθ, rows [−cos(θ+α_i), −sin(θ+α_i), 0]
    Pdot = np.array([[-math.cos(theta + a) * w, -math.sin(theta + a) * w, 0.0] for a in WHEEL_ANGLES])
    A = np.zeros((6, 6))
    A[:3, :3] = np.diag([p.m, p.m, p.Iv])
    A[:3, 3:] = -P.T
    A[3:, :3] = (p.Iw / p.r) * P
    A[3:, 3:] = p.r * np.eye(3)
    rhs = np.zeros(6)
    rhs[3:] = p.k * (np.asarray(tau, float) + np.asarray(tau_d, float)) - (p.c / p.r) * (P @ x2) - (
        p.Iw / p.r
    ) * (Pdot @ x2)
    sol = np.linalg.solve(A, rhs)
    return sol[:3], sol[3:]


def wheel_speeds(theta: float, x2: np.ndarray, p: RobotParams) -> np.ndarray:
    """Wheel angular speeds ω_w = (1/r) P(θ) q̇ [rad/s] (eq. 2)."""
    return wheel_matrix(theta, p.L) @ np.asarray(x2, float) / p.r


def body_velocity_from_wheels(theta: float, omega_w: np.ndarray, p: RobotParams) -> np.ndarray:
    """Inverse of eq. 2: q̇ = r (PᵀP)⁻¹ Pᵀ ω_w, exact since P is invertible."""
    P = wheel_matrix(theta, p.L)
    return p.r * np.linalg.solve(P, np.asarray(omega_w, float))


# --------------------------------------------------------------------------------------------------
# Scalar form for the hot paths
# --------------------------------------------------------------------------------------------------


class ReducedModel:
    """The reduced dynamics (eq. 5–6) on plain floats, with its coefficients computed once.

    Parameters
    ----------
    p : RobotParams
        Nominal parameters (controller) or true ones (plant). The controller only uses
        :meth:`g_inv_apply` and :meth:`g_apply`, which do not depend on the friction c.
    """

    __slots__ = ("L", "_gi_w", "_gi_xy", "a1", "a2", "a3", "b1", "b2")

    def __init__(self, p: RobotParams) -> None:
        self.L = p.L
        self.a1, self.a2, self.a3 = p.a1, p.a2, p.a3
        self.b1, self.b2 = p.b1, p.b2
        self._gi_xy = 2.0 / (3.0 * p.b1)  # eq. 6, G⁻¹
        self._gi_w = 1.0 / (3.0 * p.b2)  # eq. 6, G⁻¹: L · 1/(3 L b2)

    def g_inv_apply(self, theta: float, u0: float, u1: float, u2: float) -> tuple[float, float, float]:
        """v = G⁻¹(θ) u: v_i = 2/(3 b1) (−sin(θ+α_i) u0 + cos(θ+α_i) u1) + u2 / (3 b2)."""
        st, ct = math.sin(theta), math.cos(theta)
        gx = self._gi_xy
        c = self._gi_w * u2
        # sin(θ+α) = sθ cα + cθ sα ; cos(θ+α) = cθ cα − sθ sα
        s0, c0 = st, ct
        s1 = st * _CA1 + ct * _SA1
        c1 = ct * _CA1 - st * _SA1
        s2 = st * _CA2 + ct * _SA2
        c2 = ct * _CA2 - st * _SA2
        return (
            gx * (-s0 * u0 + c0 * u1) + c,
            gx * (-s1 * u0 + c1 * u1) + c,
            gx * (-s2 * u0 + c2 * u1) + c,
        )

    def g_apply(self, theta: float, t0: float, t1: float, t2: float) -> tuple[float, float, float]:
        """G(θ) τ = [−b1 Σ sin(θ+α_i) τ_i, b1 Σ cos(θ+α_i) τ_i, b2 Σ τ_i] (eq. 6)."""
        st, ct = math.sin(theta), math.cos(theta)
        s1 = st * _CA1 + ct * _SA1
        c1 = ct * _CA1 - st * _SA1
        s2 = st * _CA2 + ct * _SA2
        c2 = ct * _CA2 - st * _SA2
        b1 = self.b1
        return (
            -b1 * (st * t0 + s1 * t1 + s2 * t2),
            b1 * (ct * t0 + c1 * t1 + c2 * t2),
            self.b2 * (t0 + t1 + t2),
        )

    def drift(self, vx: float, vy: float, w: float) -> tuple[float, float, float]:
        """F(x2) = A(ω) x2 (eq. 6)."""
        a1, a2 = self.a1, self.a2
        return a1 * vx - a2 * w * vy, a2 * w * vx + a1 * vy, self.a3 * w

    def accel(
        self, theta: float, vx: float, vy: float, w: float, t0: float, t1: float, t2: float
    ) -> tuple[float, float, float]:
        """ẋ2 = F(x2) + G(θ) τ (eq. 5); pass τ + τ_d as the torques to include the disturbance."""
        f0, f1, f2 = self.drift(vx, vy, w)
        g0, g1, g2 = self.g_apply(theta, t0, t1, t2)
        return f0 + g0, f1 + g1, f2 + g2
