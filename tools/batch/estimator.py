"""K state estimators side by side: the wheel Kalman filters and the odometry of ``firmware_py/estimator.py``.

Per candidate and wheel the filter has state [φ, ω]; in lockstep every update has the same period and every
wheel the same model, so the covariance P and the gain K are the same for the three wheels of a candidate and
are kept once per candidate (arrays of shape (K,)), the states per wheel (K, 3). The arithmetic is filterpy's
(predict: x = F x + B u, P = F P Fᵀ + Q; update: K = P Hᵀ (H P Hᵀ + R)⁻¹, x += K y, Joseph-form P) written out
for 2×2 matrices, so it agrees with the scalar estimator to rounding (≈ 1e-15 relative), not bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from firmware_py.config import Config
from firmware_py.estimator import wheel_input_matrix
from firmware_py.model import WHEEL_ANGLES

TWO_PI = 2.0 * math.pi
_CA = np.cos(np.array(WHEEL_ANGLES))
_SA = np.sin(np.array(WHEEL_ANGLES))


class BatchEstimator:
    """The estimator of ``hil.runner.make_estimator`` for K candidates.

    Parameters
    ----------
    cfgs : sequence of Config
        ``robot`` (nominal r, L, b1, b2), ``estimator``, ``motors`` (gear ratio of wheel 0, as the runner), ``sim.Ts``.
    dt_model : float
        Period the filters' F, B, Q are built for (the scalar filter builds them for 1 ms and rebuilds only when
        the update period differs by more than 2 %).
    """

    def __init__(self, cfgs: Sequence[Config], dt_model: float, init_speed_sigma: float = 0.5) -> None:
        K = len(cfgs)
        self.K = K
        rp = [c.robot.params() for c in cfgs]
        self.r = np.array([p.r for p in rp]).reshape(K, 1)
        self.L = np.array([p.L for p in rp]).reshape(K, 1)
        # (1/r) M_w per candidate (K, 3, 3): wheel acceleration per N·m of each torque
        self.Mw_r = np.stack([wheel_input_matrix(p) / p.r for p in rp])
        e = [c.estimator for c in cfgs]
        gear = np.array([c.motors.drives().gear_ratio[0] for c in cfgs], float)
        cpr = np.array([x.encoder_cpr for x in e], float)
        res = TWO_PI / (cpr * gear)
        self.angle_sigma = np.array([x.angle_sigma or r_ / math.sqrt(12.0) for x, r_ in zip(e, res)])
        self.speed_sigma = np.array([x.speed_sigma for x in e], float)
        q = np.array([x.accel_psd for x in e], float)
        dt = dt_model
        self.dt = dt
        self.q00, self.q01, self.q11 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
        self.hB, self.dB = 0.5 * dt * dt, dt
        self.ra = self.angle_sigma**2
        self.rs = self.speed_sigma**2
        self.init_speed_sigma = init_speed_sigma
        # filter state per wheel, covariance per candidate
        self.phi = np.zeros((K, 3))
        self.omega = np.zeros((K, 3))
        # odometry
        self.x1 = np.zeros((K, 3))
        self.x2 = np.zeros((K, 3))
        self._phi_prev = np.zeros((K, 3))

    # ---- wheel filters -------------------------------------------------------------------------------------
    def _gains(self) -> None:
        """The gain sequence K_k of every candidate's filters, from the covariance recursion (it does not depend
        on the measurements): filterpy's predict P = F P Fᵀ + Q and update S = P + R, K = P S⁻¹, Joseph-form P,
        written out for 2×2 on floats; a sequence ends where it has converged (|ΔK| ≤ 1e-15 |K|)."""
        dt = self.dt
        tables: dict[tuple[float, ...], np.ndarray] = {}
        index = np.zeros(self.K, np.int64)
        keys = []
        for j in range(self.K):
            key = (self.ra[j], self.rs[j], self.q00[j], self.q01[j], self.q11[j])
            if key not in tables:
                tables[key] = _gain_sequence(*key, dt, self.init_speed_sigma**2)
                keys.append(key)
            index[j] = keys.index(key)
        self._tables = [tables[k] for k in keys]
        self._index = index
        self._len = max(len(t) for t in self._tables)
        steady = np.array([t[-1] for t in self._tables])[index]  # (K, 4)
        self._steady = tuple(steady[:, i].reshape(-1, 1) for i in range(4))
        self._k = 0

    def _gain(self) -> tuple[np.ndarray, ...]:
        """This update's K (k00, k01, k10, k11), each (K, 1)."""
        k = self._k
        self._k += 1
        if k >= self._len - 1:
            return self._steady
        g = np.array([t[min(k, len(t) - 1)] for t in self._tables])[self._index]
        return tuple(g[:, i].reshape(-1, 1) for i in range(4))

    def _update(self, z_phi: np.ndarray, z_w: np.ndarray) -> None:
        """filterpy's update with z = [angle, speed], H = I, for every wheel: x += K (z − x)."""
        k00, k01, k10, k11 = self._gain()
        y0 = z_phi - self.phi
        y1 = z_w - self.omega
        self.phi = self.phi + (k00 * y0 + k01 * y1)
        self.omega = self.omega + (k10 * y0 + k11 * y1)

    def _predict(self, tau: np.ndarray) -> None:
        """x = F x + B u with the held torques (P is in the gain sequence)."""
        dt = self.dt
        acc = np.matmul(self.Mw_r, tau[:, :, None])[:, :, 0]  # (1/r) M_w τ per wheel
        self.phi = (self.phi + dt * self.omega) + self.hB * acc
        self.omega = self.omega + self.dB * acc

    # ---- façade (StateEstimator) ---------------------------------------------------------------------------
    def start(self, x1_0: np.ndarray, x2_0: np.ndarray, angle: np.ndarray, speed: np.ndarray) -> None:
        """First reading: the filters start at it (prior speed (1/r) P(θ0) x2_0), the odometry at x1_0."""
        th = x1_0[:, 2:3]
        P0, P1 = -np.sin(th + WHEEL_ANGLES_A), np.cos(th + WHEEL_ANGLES_A)
        omega0 = (P0 * x2_0[:, 0:1] + P1 * x2_0[:, 1:2] + self.L * x2_0[:, 2:3]) / self.r
        self.phi = angle.copy()
        self.omega = omega0
        self._gains()
        self._update(angle, speed)
        self._phi_prev = angle.copy()
        self.x1 = x1_0.astype(float).copy()
        self._velocity(self.x1[:, 2:3], self.omega, self.x2)

    def update(self, angle: np.ndarray, speed: np.ndarray, tau: np.ndarray) -> None:
        """One lockstep update: predict over the period with the held torques, correct with the readings."""
        self._predict(tau)
        self._update(angle, speed)
        # odometry: Δq = r P(θ_mid)⁻¹ Δφ from the measured angles, q̇ = r P(θ)⁻¹ ω_w from the filtered speeds
        d = angle - self._phi_prev
        self._phi_prev = angle.copy()
        r, L, x1 = self.r, self.L, self.x1
        d0, d1, d2 = d[:, 0:1], d[:, 1:2], d[:, 2:3]
        dtheta = r / (3.0 * L) * ((d0 + d1) + d2)
        thm = x1[:, 2:3] + 0.5 * dtheta
        Px = -np.sin(thm + WHEEL_ANGLES_A)
        Py = np.cos(thm + WHEEL_ANGLES_A)
        k = 2.0 * r / 3.0
        x1[:, 0:1] += k * ((Px[:, 0:1] * d0 + Px[:, 1:2] * d1) + Px[:, 2:3] * d2)
        x1[:, 1:2] += k * ((Py[:, 0:1] * d0 + Py[:, 1:2] * d1) + Py[:, 2:3] * d2)
        x1[:, 2:3] += dtheta
        self._velocity(x1[:, 2:3], self.omega, self.x2)

    def _velocity(self, theta: np.ndarray, w: np.ndarray, out: np.ndarray) -> None:
        r, L = self.r, self.L
        Px = -np.sin(theta + WHEEL_ANGLES_A)
        Py = np.cos(theta + WHEEL_ANGLES_A)
        k = 2.0 * r / 3.0
        w0, w1, w2 = w[:, 0:1], w[:, 1:2], w[:, 2:3]
        out[:, 0:1] = k * ((Px[:, 0:1] * w0 + Px[:, 1:2] * w1) + Px[:, 2:3] * w2)
        out[:, 1:2] = k * ((Py[:, 0:1] * w0 + Py[:, 1:2] * w1) + Py[:, 2:3] * w2)
        out[:, 2:3] = r / (3.0 * L) * ((w0 + w1) + w2)


WHEEL_ANGLES_A = np.array(WHEEL_ANGLES)


def _gain_sequence(ra: float, rs: float, q00: float, q01: float, q11: float, dt: float, p11_0: float,
                   max_len: int = 1_000_000) -> np.ndarray:
    """Gains (k00, k01, k10, k11) of updates 0, 1, … (update 0 is the first reading's, without a prediction)."""
    p00, p01, p11 = ra, 0.0, p11_0
    out = []
    first = True
    for _ in range(max_len):
        if not first:  # predict: P = F P Fᵀ + Q, F = [[1, dt], [0, 1]]
            p00 = (p00 + dt * p01) + dt * (p01 + dt * p11) + q00
            p01 = (p01 + dt * p11) + q01
            p11 = p11 + q11
        first = False
        s00, s01, s11 = p00 + ra, p01, p11 + rs  # S = H P Hᵀ + R, H = I
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det  # S⁻¹
        k00 = p00 * i00 + p01 * i01  # K = P Hᵀ S⁻¹
        k01 = p00 * i01 + p01 * i11
        k10 = p01 * i00 + p11 * i01
        k11 = p01 * i01 + p11 * i11
        # Joseph form: P = (I − K) P (I − K)ᵀ + K R Kᵀ
        a00, a01, a10, a11 = 1.0 - k00, -k01, -k10, 1.0 - k11
        b00 = a00 * p00 + a01 * p01
        b01 = a00 * p01 + a01 * p11
        b10 = a10 * p00 + a11 * p01
        b11 = a10 * p01 + a11 * p11
        n00 = b00 * a00 + b01 * a01 + (k00 * ra * k00 + k01 * rs * k01)
        n01 = b00 * a10 + b01 * a11 + (k00 * ra * k10 + k01 * rs * k11)
        n11 = b10 * a10 + b11 * a11 + (k10 * ra * k10 + k11 * rs * k11)
        p00, p01, p11 = n00, n01, n11
        g = (k00, k01, k10, k11)
        if out and all(abs(x - y) <= 1e-15 * abs(y) for x, y in zip(g, out[-1])):
            break
        out.append(g)
    return np.array(out)
