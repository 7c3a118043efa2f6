"""The true robot: reduced dynamics (eq. 5–6) with the *plant's* parameters, integrated by RK4.

The model code is the controller's (:class:`firmware_py.model.ReducedModel`), built here from the ``plant``
config section — the true friction, masses and disturbance the controller does not know. The torque is held
over each step (zero-order hold); the disturbance τ_d(t) is evaluated at the RK4 stage times.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_py.config import PlantConfig
from firmware_py.model import WHEEL_ANGLES, ReducedModel

_COS_A = tuple(math.cos(a) for a in WHEEL_ANGLES)
_SIN_A = tuple(math.sin(a) for a in WHEEL_ANGLES)


class RigidBodyPlant:
    """State q = [x, y, θ], q̇ = [vx, vy, ω] and (optionally) the three wheel angles φ [rad].

    Parameters
    ----------
    cfg : PlantConfig
        True parameters and disturbance.
    wheels : bool
        Also integrate the wheel angles φ̇ = (1/r) P(θ) q̇ (eq. 2), for encoder emulation.
    """

    def __init__(self, cfg: PlantConfig, wheels: bool = False) -> None:
        self.cfg = cfg
        self.p = cfg.params()
        self.model = ReducedModel(self.p)
        d = cfg.disturbance
        self.d_amp, self.d_w, self.d_ph = d.amplitude, d.frequency, d.phase
        self.wheels = wheels
        self.t = 0.0
        self.s = [0.0] * 9  # x, y, θ, vx, vy, ω, φ0, φ1, φ2
        self.x1 = np.zeros(3)
        self.x2 = np.zeros(3)

    def reset(self, x1: tuple[float, ...], x2: tuple[float, ...], t: float = 0.0) -> None:
        self.t = t
        self.s[:] = [*map(float, x1), *map(float, x2), 0.0, 0.0, 0.0]
        self._publish()

    def set_params(self, cfg: PlantConfig) -> None:
        """Change the true parameters mid-run (fault injection: friction ×5, mass +20 %…)."""
        self.cfg = cfg
        self.p = cfg.params()
        self.model = ReducedModel(self.p)

    def disturbance(self, t: float) -> tuple[float, float, float]:
        """τ_d(t) per wheel [N·m] (CONTROL.md §5)."""
        a, w, ph = self.d_amp, self.d_w, self.d_ph
        sin = math.sin
        return a[0] * sin(w[0] * t + ph[0]), a[1] * sin(w[1] * t + ph[1]), a[2] * sin(w[2] * t + ph[2])

    def _deriv(self, t: float, s: list[float], t0: float, t1: float, t2: float) -> list[float]:
        d0, d1, d2 = self.disturbance(t)
        th, vx, vy, w = s[2], s[3], s[4], s[5]
        ax, ay, aw = self.model.accel(th, vx, vy, w, t0 + d0, t1 + d1, t2 + d2)  # eq. 5
        if not self.wheels:
            return [vx, vy, w, ax, ay, aw, 0.0, 0.0, 0.0]
        st, ct = math.sin(th), math.cos(th)
        ir, Lw = 1.0 / self.p.r, self.p.L * w
        out = [vx, vy, w, ax, ay, aw, 0.0, 0.0, 0.0]
        for i in range(3):
            si = st * _COS_A[i] + ct * _SIN_A[i]
            ci = ct * _COS_A[i] - st * _SIN_A[i]
            out[6 + i] = ir * (-si * vx + ci * vy + Lw)  # eq. 2
        return out

    def step(self, tau: np.ndarray | tuple[float, ...], dt: float, substeps: int = 1) -> None:
        """Advance by dt with τ held (zero-order hold), in ``substeps`` RK4 steps."""
        t0, t1, t2 = float(tau[0]), float(tau[1]), float(tau[2])
        h = dt / substeps
        if not self.wheels:
            self._step_body(t0, t1, t2, h, substeps)
            return
        s, t = self.s, self.t
        f = self._deriv
        for _ in range(substeps):
            k1 = f(t, s, t0, t1, t2)
            k2 = f(t + 0.5 * h, [a + 0.5 * h * b for a, b in zip(s, k1)], t0, t1, t2)
            k3 = f(t + 0.5 * h, [a + 0.5 * h * b for a, b in zip(s, k2)], t0, t1, t2)
            k4 = f(t + h, [a + h * b for a, b in zip(s, k3)], t0, t1, t2)
            h6 = h / 6.0
            s = [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
            t += h
        self.s, self.t = s, t
        self._publish()

    def _step_body(self, t0: float, t1: float, t2: float, h: float, substeps: int) -> None:
        """RK4 of the six body states only, unrolled on floats (the simulator's hot path)."""
        s, t = self.s, self.t
        x, y, th, vx, vy, w = s[0], s[1], s[2], s[3], s[4], s[5]
        acc, dist = self.model.accel, self.disturbance
        hh, h6 = 0.5 * h, h / 6.0
        for _ in range(substeps):
            d0, d1, d2 = dist(t)
            a1 = acc(th, vx, vy, w, t0 + d0, t1 + d1, t2 + d2)  # eq. 5 at the stage states
            v2 = (vx + hh * a1[0], vy + hh * a1[1], w + hh * a1[2])
            d0, d1, d2 = dist(t + hh)
            a2 = acc(th + hh * w, v2[0], v2[1], v2[2], t0 + d0, t1 + d1, t2 + d2)
            v3 = (vx + hh * a2[0], vy + hh * a2[1], w + hh * a2[2])
            a3 = acc(th + hh * v2[2], v3[0], v3[1], v3[2], t0 + d0, t1 + d1, t2 + d2)
            v4 = (vx + h * a3[0], vy + h * a3[1], w + h * a3[2])
            d0, d1, d2 = dist(t + h)
            a4 = acc(th + h * v3[2], v4[0], v4[1], v4[2], t0 + d0, t1 + d1, t2 + d2)
            x += h6 * (vx + 2.0 * v2[0] + 2.0 * v3[0] + v4[0])
            y += h6 * (vy + 2.0 * v2[1] + 2.0 * v3[1] + v4[1])
            th += h6 * (w + 2.0 * v2[2] + 2.0 * v3[2] + v4[2])
            vx += h6 * (a1[0] + 2.0 * a2[0] + 2.0 * a3[0] + a4[0])
            vy += h6 * (a1[1] + 2.0 * a2[1] + 2.0 * a3[1] + a4[1])
            w += h6 * (a1[2] + 2.0 * a2[2] + 2.0 * a3[2] + a4[2])
            t += h
        s[0], s[1], s[2], s[3], s[4], s[5] = x, y, th, vx, vy, w
        self.t = t
        x1, x2 = self.x1, self.x2
        x1[0], x1[1], x1[2] = x, y, th
        x2[0], x2[1], x2[2] = vx, vy, w

    def _publish(self) -> None:
        s = self.s
        self.x1[0], self.x1[1], self.x1[2] = s[0], s[1], s[2]
        self.x2[0], self.x2[1], self.x2[2] = s[3], s[4], s[5]

    def wheel_angles(self) -> tuple[float, float, float]:
        """Wheel angles φ [rad] (integrated only with ``wheels=True``)."""
        return self.s[6], self.s[7], self.s[8]

    def wheel_speeds(self) -> tuple[float, float, float]:
        """Wheel speeds ω_w = (1/r) P(θ) q̇ [rad/s] (eq. 2)."""
        s = self.s
        th, vx, vy, w = s[2], s[3], s[4], s[5]
        st, ct = math.sin(th), math.cos(th)
        ir, Lw = 1.0 / self.p.r, self.p.L * w
        out = []
        for i in range(3):
            si = st * _COS_A[i] + ct * _SIN_A[i]
            ci = ct * _COS_A[i] - st * _SIN_A[i]
            out.append(ir * (-si * vx + ci * vy + Lw))
        return out[0], out[1], out[2]
