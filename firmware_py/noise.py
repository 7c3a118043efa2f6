"""Noise level of the measured velocity, for sizing the dead zone of the modified adaptive law (CONTROL.md §7).

The estimator (``firmware_py/estimator.py``) runs one Kalman filter per wheel, state [φ, ω], with white
acceleration noise of density q = ``estimator.accel_psd`` and measurements of the angle (σ_φ) and, optionally,
the speed (σ_ω). At a fixed period its covariance converges to the solution of a discrete Riccati equation; its
speed entry σ_w² is the filter's own belief of its wheel-speed error. The odometry maps wheel speeds to the world
frame, q̇ = r P(θ)⁻¹ ω_w (eq. 2); with independent, equal wheel errors

    σ_vx = σ_vy = r σ_w √(2/3),    σ_ω = r σ_w / (√3 L)      (Σ_i sin²(θ + α_i) = 3/2, for every θ)

The filter's σ is an upper estimate where its noise model is pessimistic (e.g. an exact speed reading trusted as
σ_ω = 0.05 rad/s); a measured figure (``estimator.velocity_rms_error`` of an ``omr hil`` run) can be given
instead as ``dsc.adaptation.velocity_sigma``.
"""

from __future__ import annotations

import math

from firmware_py.config import Config


def kalman_steady_state(dt: float, accel_psd: float, angle_sigma: float, speed_sigma: float | None,
                        p_speed0: float = 0.25, tol: float = 1e-13,
                        max_iter: int = 200_000) -> tuple[float, float, float]:
    """Steady-state posterior covariance (P00, P01, P11) of one wheel's filter at period ``dt``.

    F = [[1, dt], [0, 1]], Q = q [[dt³/3, dt²/2], [dt²/2, dt]], H = I (angle and speed) or [1, 0] (angle only,
    ``speed_sigma`` None); iterated from P = diag(σ_φ², p_speed0) until the relative change is below ``tol``.
    """
    q = accel_psd
    q00, q01, q11 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    ra = angle_sigma * angle_sigma
    p00, p01, p11 = ra, 0.0, p_speed0
    for _ in range(max_iter):
        # predict: P = F P Fᵀ + Q
        a00 = p00 + 2.0 * dt * p01 + dt * dt * p11 + q00
        a01 = p01 + dt * p11 + q01
        a11 = p11 + q11
        # update: P = (I − K H) P⁻ (the Joseph form of the filter gives the same value)
        if speed_sigma is None:
            s = a00 + ra
            n00, n01, n11 = a00 - a00 * a00 / s, a01 - a00 * a01 / s, a11 - a01 * a01 / s
        else:
            rs = speed_sigma * speed_sigma
            s00, s01, s11 = a00 + ra, a01, a11 + rs
            det = s00 * s11 - s01 * s01
            # P⁺ = P⁻ − P⁻ S⁻¹ P⁻ (H = I)
            i00, i01, i11 = s11 / det, -s01 / det, s00 / det
            k00 = a00 * i00 + a01 * i01
            k01 = a00 * i01 + a01 * i11
            k10 = a01 * i00 + a11 * i01
            k11 = a01 * i01 + a11 * i11
            n00 = a00 - (k00 * a00 + k01 * a01)
            n01 = a01 - (k00 * a01 + k01 * a11)
            n11 = a11 - (k10 * a01 + k11 * a11)
        done = abs(n11 - p11) <= tol * abs(n11) and abs(n00 - p00) <= tol * abs(n00)
        p00, p01, p11 = n00, n01, n11
        if done:
            break
    return p00, p01, p11


def estimator_velocity_sigma(cfg: Config) -> tuple[float, float, float]:
    """σ of the estimated [vx, vy, ω] by the estimator's own steady-state covariance (see the module doc)."""
    e = cfg.estimator
    gear = cfg.motors.drives().gear_ratio[0]
    angle_sigma = e.angle_sigma or (2.0 * math.pi / (e.encoder_cpr * gear)) / math.sqrt(12.0)
    _, _, p11 = kalman_steady_state(cfg.sim.Ts, e.accel_psd, angle_sigma, e.speed_sigma if e.use_speed else None)
    sw = math.sqrt(p11)
    r, L = cfg.robot.r, cfg.robot.L
    v = r * sw * math.sqrt(2.0 / 3.0)
    return v, v, r * sw / (math.sqrt(3.0) * L)


def dead_zone_width(cfg: Config) -> tuple[float, float, float]:
    """δ_i = n_sigma · σ_v,i / kb2_i² on s (CONTROL.md §7); zeros when the dead zone is off."""
    a, d = cfg.dsc.adaptation, cfg.dsc
    if not a.dead_zone:
        return 0.0, 0.0, 0.0
    sv = a.velocity_sigma if a.velocity_sigma is not None else estimator_velocity_sigma(cfg)
    return tuple(a.n_sigma * sv[i] / (d.kb2[i] * d.kb2[i]) for i in range(3))  # type: ignore[return-value]
