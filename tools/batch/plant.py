"""K true robots side by side (``hil/plant.py`` with wheel angles) and the drives' quantisation (``hil/*_emulator.py``,
``drivers/odrive.py``, ``drivers/dji.py``, ``drivers/motor_group.py``) as lockstep ``omr hil`` sees them.

The plant integrates eq. 5–6 with each candidate's *true* parameters and disturbance, RK4 over the nine states
[x, y, θ, vx, vy, ω, φ0, φ1, φ2] as :meth:`hil.plant.RigidBodyPlant.step` does with ``wheels=True``.

What the drives do to the signals, per protocol (the emulators' and codecs' arithmetic):

* ODrive: torque command float32(τ / (gear·dir)) [N·m motor], applied × gear·dir; feedback position
  round(φ·gear·dir/2π · cpr + noise)/cpr and velocity ω·gear·dir/2π + noise [rev, rev/s] as float32, read back
  × 2π × dir/gear;
* DJI C620: current command round(τ/(gear·dir) / (A_per_raw·k_t)) clamped to ±16384, applied × A_per_raw·k_t·gear·dir;
  feedback 13-bit rotor angle floor(φ·gear·dir/2π · 8192) mod 8192, unwrapped the shortest way (lockstep), and
  round(ω·gear·dir/2π · 60) rpm clamped to int16, read back × 2π/8192 (or 2π/60) × dir/gear.

Noise (``hil.pos_noise_counts``, ``hil.vel_noise``; ODrive only, as the emulators) is drawn from one numpy generator
for the batch, seeded with the candidates' seeds: the emulator's distribution, not its sequence.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers import dji
from firmware_py.config import Config
from firmware_py.model import WHEEL_ANGLES
from tools.batch.controller import shared

TWO_PI = 2.0 * math.pi
_CA = np.cos(np.array(WHEEL_ANGLES))
_SA = np.sin(np.array(WHEEL_ANGLES))


class BatchPlant:
    """True dynamics of K robots (eq. 5–6) with wheel angles, RK4 with the torque held over each period."""

    def __init__(self, cfgs: Sequence[Config]) -> None:
        K = len(cfgs)
        self.K = K
        self.substeps = int(shared(cfgs, "plant.substeps", lambda c: c.plant.substeps))  # type: ignore[call-overload]
        p = [c.plant.params() for c in cfgs]
        col = np.array
        self.a1 = col([q.a1 for q in p])
        self.a2 = col([q.a2 for q in p])
        self.a3 = col([q.a3 for q in p])
        self.b1 = col([q.b1 for q in p])
        self.b2 = col([q.b2 for q in p])
        self.ir = col([1.0 / q.r for q in p])
        self.L = col([q.L for q in p])
        d = [c.plant.disturbance for c in cfgs]
        self.d_amp = col([x.amplitude for x in d], float)
        self.d_w = col([x.frequency for x in d], float)
        self.d_ph = col([x.phase for x in d], float)
        self.t = 0.0
        self.s = np.zeros((9, K))  # x, y, θ, vx, vy, ω, φ0, φ1, φ2

    def reset(self, x1: np.ndarray, x2: np.ndarray) -> None:
        self.t = 0.0
        self.s.fill(0.0)
        self.s[0:3] = x1.T
        self.s[3:6] = x2.T

    @property
    def x1(self) -> np.ndarray:
        return self.s[0:3].T

    @property
    def x2(self) -> np.ndarray:
        return self.s[3:6].T

    def disturbance(self, t: float) -> np.ndarray:
        """τ_d(t) per wheel (K, 3)."""
        return self.d_amp * np.sin(self.d_w * t + self.d_ph)

    def _deriv(self, s: np.ndarray, T: np.ndarray) -> np.ndarray:
        """ṡ for torques + disturbance T (3, K) (eq. 5 and eq. 2 for the wheel angles)."""
        th, vx, vy, w = s[2], s[3], s[4], s[5]
        st, ct = np.sin(th), np.cos(th)
        sw = st[None, :] * _CA[:, None] + ct[None, :] * _SA[:, None]  # sin(θ + α_i), (3, K)
        cw = ct[None, :] * _CA[:, None] - st[None, :] * _SA[:, None]
        sw[0], cw[0] = st, ct
        a2w = self.a2 * w
        out = np.empty_like(s)
        out[0], out[1], out[2] = vx, vy, w
        # ẋ2 = F(x2) + G(θ)(τ + τ_d) (eq. 5–6)
        out[3] = (self.a1 * vx - a2w * vy) + -self.b1 * ((st * T[0] + sw[1] * T[1]) + sw[2] * T[2])
        out[4] = (a2w * vx + self.a1 * vy) + self.b1 * ((ct * T[0] + cw[1] * T[1]) + cw[2] * T[2])
        out[5] = self.a3 * w + self.b2 * ((T[0] + T[1]) + T[2])
        # φ̇ = (1/r) P(θ) q̇ (eq. 2)
        Lw = self.L * w
        out[6:9] = self.ir * ((-sw * vx + cw * vy) + Lw)
        return out

    def step(self, tau: np.ndarray, dt: float) -> None:
        """Advance by dt with τ (K, 3) held, in ``substeps`` RK4 steps (τ_d at the stage times)."""
        h = dt / self.substeps
        tauT = tau.T
        s, t = self.s, self.t
        f = self._deriv
        hh, h6 = 0.5 * h, h / 6.0
        for _ in range(self.substeps):
            T0 = tauT + self.disturbance(t).T
            Th = tauT + self.disturbance(t + hh).T
            T1 = tauT + self.disturbance(t + h).T
            k1 = f(s, T0)
            k2 = f(s + hh * k1, Th)
            k3 = f(s + hh * k2, Th)
            k4 = f(s + h * k3, T1)
            s = s + h6 * (((k1 + 2.0 * k2) + 2.0 * k3) + k4)
            t += h
        self.s, self.t = s, t


class BatchDrives:
    """The three drives of each candidate as the motor group sees them (one protocol per batch)."""

    def __init__(self, cfgs: Sequence[Config], seed: Sequence[int] | None = None) -> None:
        self.protocol = str(shared(cfgs, "motors.protocol", lambda c: c.motors.protocol))
        K = len(cfgs)
        self.K = K
        drv = [c.motors.drives() for c in cfgs]
        gear = np.array([d.gear_ratio for d in drv], float)
        direc = np.array([d.direction for d in drv], float)
        self.scale = gear * direc  # wheel torque per motor torque (WheelConfig.torque_scale)
        self.inv_scale = 1.0 / self.scale
        self.speed_scale = direc / gear  # wheel speed per motor speed
        self.rev_per_rad = gear * direc / TWO_PI  # emulators' _rev_per_rad
        if self.protocol == "odrive":
            self.cpr = np.array([c.estimator.encoder_cpr for c in cfgs], float).reshape(K, 1)
            self.pos_noise = np.array([c.hil.pos_noise_counts for c in cfgs], float).reshape(K, 1)
            self.vel_noise = np.array([c.hil.vel_noise for c in cfgs], float).reshape(K, 1)
            self.noisy = bool((self.pos_noise > 0).any() or (self.vel_noise > 0).any())
        else:
            kt = np.array([d.torque_constant for d in drv], float)  # type: ignore[attr-defined]
            A = dji.C620_FULL_SCALE_A / dji.C620_FULL_SCALE_RAW
            self.raw_per_Nm = 1.0 / (A * kt)
            self.raw_limit = min(dji.C620_FULL_SCALE_RAW, round(dji.C620_FULL_SCALE_A / A))
            self.wheel_Nm_per_raw = A * kt * self.scale
            self._count = np.zeros((K, 3), np.int64)
            self._prev_raw = np.full((K, 3), -1, np.int64)
            self.noisy = False
        seeds = list(seed) if seed is not None else [c.hil.seed for c in cfgs]
        self._rng = np.random.default_rng(seeds)  # one stream for the batch, from every candidate's seed

    def applied(self, tau_wheel: np.ndarray) -> np.ndarray:
        """Wheel torques the plant receives for the commanded wheel torques (K, 3)."""
        tm = tau_wheel * self.inv_scale
        tm = np.where(np.isfinite(tm), tm, 0.0)
        if self.protocol == "odrive":
            return tm.astype(np.float32).astype(float) * self.scale
        x = tm * self.raw_per_Nm
        lim = self.raw_limit
        raw = np.where(x >= lim, lim, np.where(x <= -lim, -lim, np.rint(x)))
        return raw * self.wheel_Nm_per_raw

    def feedback(self, phi: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Wheel angle [rad] and speed [rad/s] the motor group reports for true φ, ω_w (K, 3)."""
        k = self.rev_per_rad
        if self.protocol == "odrive":
            counts = phi * k * self.cpr
            vel = omega * k
            if self.noisy:
                counts = counts + self.pos_noise * self._rng.standard_normal((self.K, 3))
                vel = vel + self.vel_noise * self._rng.standard_normal((self.K, 3))
            pos = (np.rint(counts) / self.cpr).astype(np.float32).astype(float)
            vel32 = vel.astype(np.float32).astype(float)
            return pos * TWO_PI * self.speed_scale, vel32 * TWO_PI * self.speed_scale
        n = dji.ANGLE_COUNTS
        raw = np.floor(phi * k * n).astype(np.int64) % n
        rpm = np.clip(np.rint(omega * k * 60.0), -32767, 32767)
        first = self._prev_raw < 0
        d = raw - self._prev_raw
        d = np.where(d > n // 2, d - n, np.where(d <= -(n // 2), d + n, d))
        self._count = np.where(first, raw, self._count + d)
        self._prev_raw = raw
        pos = self._count * (TWO_PI / n)
        return pos * self.speed_scale, rpm * (TWO_PI / 60.0) * self.speed_scale
