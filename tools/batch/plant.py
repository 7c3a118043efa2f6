"""K true robots side by side (``hil/plant.py`` with wheel angles) and the drives' quantisation (``hil/*_emulator.py``,
``drivers/odrive.py``, ``drivers/dji.py``, ``drivers/motor_group.py``) as lockstep ``omr hil`` sees them.

The plant integrates eq. 5–6 with each candidate's *true* parameters and disturbance, RK4 over the nine states
[x, y, θ, vx, vy, ω, φ0, φ1, φ2] as :meth:`hil.plant.RigidBodyPlant.step` does with ``wheels=True``.

What the drives do to the signals, per protocol (the emulators' and codecs' arithmetic):

* ODrive: torque command float32(τ / (gear·dir)) rounded toward zero [N·m motor], applied × gear·dir; feedback position
  round(φ·gear·dir/2π · cpr + noise)/cpr and velocity ω·gear·dir/2π + noise [rev, rev/s] as float32, read back
  × 2π × dir/gear;
* DJI C620: current command τ/(gear·dir) / (A_per_raw·k_t) rounded toward zero, clamped to ±16384, applied
  × A_per_raw·k_t·gear·dir;
  feedback 13-bit rotor angle floor(φ·gear·dir/2π · 8192 + noise) mod 8192, unwrapped the shortest way (lockstep),
  and round(ω·gear·dir/2π · 60 + noise) rpm clamped to int16, read back × 2π/8192 (or 2π/60) × dir/gear.

Noise (``hil.pos_noise_counts``, ``hil.vel_noise``), as both emulators add it before the quantisation: ODrive position
noise in encoder counts, DJI angle noise in C620 angle counts and speed noise ×60 in rpm. Each candidate draws from
its own generator seeded with its seed, in the emulators' order (``hil/noise.py``), after skipping the samples of
the lockstep bring-up's feedbacks (``hil.plant_sim.lockstep_feedbacks_before_loop``): the very samples lockstep
``omr hil`` adds, so a candidate's figures do not depend on the batch it runs in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers import dji
from firmware_py.config import Config
from firmware_py.model import WHEEL_ANGLES
from hil import noise
from hil.plant_sim import lockstep_feedbacks_before_loop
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
    """The three drives of each candidate as the motor group sees them (one protocol per batch).

    Parameters
    ----------
    cfgs : sequence of Config
        The candidates (one protocol).
    seed : sequence of int, optional
        Per-candidate seeds of the drives' noise (default ``hil.seed``, as the emulators).
    Ts : float, optional
        Control period [s]: where the loop's first reading falls in the emulators' noise stream (default
        ``sim.Ts``).
    """

    _NOISE_BLOCK = 1024  # feedbacks drawn at once per candidate

    def __init__(self, cfgs: Sequence[Config], seed: Sequence[int] | None = None, Ts: float | None = None) -> None:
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
        self.pos_noise = np.array([c.hil.pos_noise_counts for c in cfgs], float).reshape(K, 1)
        self.vel_noise = np.array([c.hil.vel_noise for c in cfgs], float).reshape(K, 1)  # rev/s
        self.noisy = bool((self.pos_noise > 0).any() or (self.vel_noise > 0).any())
        if self.protocol == "odrive":
            self.cpr = np.array([c.estimator.encoder_cpr for c in cfgs], float).reshape(K, 1)
        else:
            kt = np.array([d.torque_constant for d in drv], float)  # type: ignore[attr-defined]
            A = dji.C620_FULL_SCALE_A / dji.C620_FULL_SCALE_RAW
            self.Nm_per_raw = A * kt  # motor torque of one command step (DJIProtocol._Nm_per_raw)
            self.raw_per_Nm = 1.0 / self.Nm_per_raw
            self.raw_limit = min(dji.C620_FULL_SCALE_RAW, round(dji.C620_FULL_SCALE_A / A))
            self.wheel_Nm_per_raw = A * kt * self.scale
            self._count = np.zeros((K, 3), np.int64)
            self._prev_raw = np.full((K, 3), -1, np.int64)
            self.vel_noise_rpm = 60.0 * self.vel_noise  # as the DJI emulator's
        if self.noisy:
            seeds = list(seed) if seed is not None else [c.hil.seed for c in cfgs]
            if Ts is None:
                Ts = float(shared(cfgs, "sim.Ts", lambda c: c.sim.Ts))  # type: ignore[arg-type]
            self._gens = [noise.generator(int(s)) for s in seeds]
            self._per_wheel = [noise.draws_per_feedback(float(p), float(v))
                               for p, v in zip(self.pos_noise[:, 0], self.vel_noise[:, 0])]
            skip = lockstep_feedbacks_before_loop(Ts)
            for g, m in zip(self._gens, self._per_wheel):
                g.standard_normal(skip * 3 * m)  # the bring-up's feedbacks
            self._z = np.zeros((K, self._NOISE_BLOCK, 3, 2))  # [candidate, feedback, wheel, (angle, speed)]
            self._zi = self._NOISE_BLOCK

    def _next_noise(self) -> np.ndarray:
        """Standard normal samples of the next feedback (K, 3, 2): angle, speed per wheel (0 where that is off)."""
        B = self._NOISE_BLOCK
        if self._zi == B:
            for j, (g, m) in enumerate(zip(self._gens, self._per_wheel)):
                if m == 0:
                    continue
                z = g.standard_normal(B * 3 * m).reshape(B, 3, m)  # per wheel: angle (if on), then speed (if on)
                if self.pos_noise[j, 0] > 0.0:
                    self._z[j, :, :, 0] = z[:, :, 0]
                if self.vel_noise[j, 0] > 0.0:
                    self._z[j, :, :, 1] = z[:, :, m - 1]
            self._zi = 0
        z = self._z[:, self._zi]
        self._zi += 1
        return z

    def applied(self, tau_wheel: np.ndarray) -> np.ndarray:
        """Wheel torques the plant receives for the commanded wheel torques (K, 3)."""
        tm = tau_wheel * self.inv_scale
        tm = np.where(np.isfinite(tm), tm, 0.0)
        if self.protocol == "odrive":  # float32 toward zero (drivers/odrive.py float32_toward_zero)
            f = tm.astype(np.float32)
            up = np.abs(f.astype(float)) > np.abs(tm)
            f = np.where(up, np.nextafter(f, np.float32(0.0)), f)
            return f.astype(float) * self.scale
        # the command step toward zero (drivers/dji.py _raw_toward_zero)
        a = np.abs(tm)
        x = a * self.raw_per_Nm
        lim = float(self.raw_limit)
        q = self.Nm_per_raw
        r = np.where(x >= lim, lim, np.trunc(np.minimum(x, lim)))
        r = np.where(r * q > a, r - 1.0, np.where((r < lim) & ((r + 1.0) * q <= a), r + 1.0, r))
        raw = np.where(tm >= 0.0, r, -r)
        return raw * self.wheel_Nm_per_raw

    def feedback(self, phi: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Wheel angle [rad] and speed [rad/s] the motor group reports for true φ, ω_w (K, 3)."""
        k = self.rev_per_rad
        if self.protocol == "odrive":
            counts = phi * k * self.cpr
            vel = omega * k
            if self.noisy:
                z = self._next_noise()
                counts = counts + self.pos_noise * z[:, :, 0]
                vel = vel + self.vel_noise * z[:, :, 1]
            pos = (np.rint(counts) / self.cpr).astype(np.float32).astype(float)
            vel32 = vel.astype(np.float32).astype(float)
            return pos * TWO_PI * self.speed_scale, vel32 * TWO_PI * self.speed_scale
        n = dji.ANGLE_COUNTS
        counts = phi * k * n
        rpm = omega * k * 60.0
        if self.noisy:
            z = self._next_noise()
            counts = counts + self.pos_noise * z[:, :, 0]
            rpm = rpm + self.vel_noise_rpm * z[:, :, 1]
        raw = np.floor(counts).astype(np.int64) % n
        rpm = np.clip(np.rint(rpm), -32767, 32767)
        first = self._prev_raw < 0
        d = raw - self._prev_raw
        d = np.where(d > n // 2, d - n, np.where(d <= -(n // 2), d + n, d))
        self._count = np.where(first, raw, self._count + d)
        self._prev_raw = raw
        pos = self._count * (TWO_PI / n)
        return pos * self.speed_scale, rpm * (TWO_PI / 60.0) * self.speed_scale
