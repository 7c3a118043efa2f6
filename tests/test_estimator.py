"""Tests of firmware_py.estimator against the true reduced model (CONTROL.md §1, §5 parameters).

The plant: the reduced dynamics (eq. 5–6) with the true parameters and the §5 input disturbance τ_d (unknown
to the estimator), plus the wheel angles φ̇ = (1/r) P(θ) q̇ (eq. 2), RK4 at 0.5 ms. The encoder is sampled
every 1 ms, with a seeded few percent of frames dropped (dt = 2–3 ms) so the variable-dt path runs; the
torque command changes at each sample and is held until the next one (zero-order hold), as in the loop.
"""

from __future__ import annotations

import gc
import math
import tracemalloc
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import estimator as estimator_module
from firmware_py.estimator import (
    OmniOdometry,
    StateEstimator,
    WheelStateEstimator,
    wheel_input_matrix,
)
from firmware_py.model import ReducedModel, RobotParams, input_matrix, wheel_matrix

PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.1, r=0.1, L=0.5, c=0.01, k=1.0)  # CONTROL.md §5
CPR = 8192
H_PLANT = 0.5e-3
DURATION = 20.0
SPEED_SIGMA = 0.05  # ODrive-like vel_estimate noise [rad/s]
DJI_GEAR = 3591.0 / 187.0  # M3508 gearbox


def torque_cmd(t: float) -> tuple[float, float, float]:
    """A smooth, non-symmetric torque sequence [N·m]: translation and rotation both excited."""
    return 0.3 * math.sin(0.5 * t), 0.3 * math.sin(0.7 * t + 1.0), 0.2 * math.cos(0.3 * t) + 0.1


def tau_d(t: float) -> tuple[float, float, float]:
    """Input disturbance of CONTROL.md §5 [N·m]."""
    return 0.01 * math.sin(0.1 * t), 0.02 * math.sin(0.2 * t), 0.5 * math.sin(0.03 * t)


@dataclass
class Trajectory:
    t: np.ndarray  # sample times [s], shape (n,)
    q: np.ndarray  # true pose at the samples, (n, 3)
    qd: np.ndarray  # true velocity, (n, 3)
    phi: np.ndarray  # true wheel angles [rad], (n, 3)
    omega_w: np.ndarray  # true wheel speeds [rad/s], (n, 3)
    tau: np.ndarray  # tau[k]: command sent after sample k, held until sample k+1, (n, 3)


def simulate(p: RobotParams, duration: float, seed: int = 0, drop_prob: float = 0.03) -> Trajectory:
    model = ReducedModel(p)
    r, L = p.r, p.L
    P = np.zeros((3, 3))

    def f(s: list[float], tau: tuple[float, float, float]) -> list[float]:
        _, _, th, vx, vy, w = s[:6]
        ax, ay, aw = model.accel(th, vx, vy, w, *tau)
        wheel_matrix(th, L, out=P)
        return [vx, vy, w, ax, ay, aw] + [(P[i, 0] * vx + P[i, 1] * vy + P[i, 2] * w) / r for i in range(3)]

    rng = np.random.default_rng(seed)
    n_steps = round(duration / H_PLANT)
    s = [0.0] * 9
    samples: list[tuple[float, list[float], tuple[float, float, float]]] = []
    next_sample, tau = 0, torque_cmd(0.0)
    for k in range(n_steps + 1):
        t = k * H_PLANT
        if k == next_sample:
            tau = torque_cmd(t)
            samples.append((t, s, tau))
            next_sample += 2 if rng.random() > drop_prob else int(rng.integers(4, 7))
        if k == n_steps:
            break
        ta = tuple(a + b for a, b in zip(tau, tau_d(t)))
        h = H_PLANT
        k1 = f(s, ta)
        k2 = f([a + 0.5 * h * b for a, b in zip(s, k1)], ta)
        k3 = f([a + 0.5 * h * b for a, b in zip(s, k2)], ta)
        k4 = f([a + h * b for a, b in zip(s, k3)], ta)
        s = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(s, k1, k2, k3, k4)]
    t_arr = np.array([x[0] for x in samples])
    S = np.array([x[1] for x in samples])
    omega_w = np.array([wheel_matrix(row[2], L) @ row[3:6] / r for row in S])
    return Trajectory(t_arr, S[:, :3], S[:, 3:6], S[:, 6:9], omega_w, np.array([x[2] for x in samples]))


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    return simulate(PAPER, DURATION)


def quantise(phi: np.ndarray, counts_per_rad: float) -> np.ndarray:
    return np.floor(phi * counts_per_rad) / counts_per_rad


@dataclass
class Run:
    x1: np.ndarray  # estimated pose per sample
    x2: np.ndarray  # estimated velocity per sample
    angle_meas: np.ndarray  # unwrapped measured wheel angles per sample
    est: StateEstimator


def run_estimator(
    tr: Trajectory, est: StateEstimator, angles: np.ndarray, speeds: np.ndarray | None, use_tau: bool = True
) -> Run:
    n = len(tr.t)
    X1, X2, A = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    est.reset(tr.q[0], tr.qd[0])
    zero = np.zeros(3)
    for k in range(n):
        tau = tr.tau[k - 1] if (k > 0 and use_tau) else zero
        est.update(tr.t[k], angles[k], None if speeds is None else speeds[k], tau)
        X1[k], X2[k], A[k] = est.x1, est.x2, est.wheels.angle_meas
    return Run(X1, X2, A, est)


def odrive_inputs(tr: Trajectory, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    angles = quantise(tr.phi, CPR / (2.0 * math.pi))
    speeds = tr.omega_w + rng.normal(0.0, SPEED_SIGMA, tr.omega_w.shape)
    return angles, speeds


def rms_after(err: np.ndarray, t: np.ndarray, t0: float = 1.0) -> np.ndarray:
    e = err[t >= t0]
    return np.sqrt(np.mean(e**2, axis=0))


def body_sigma_from_wheel(sigma_w: float, p: RobotParams) -> np.ndarray:
    """σ of [vx, vy, ω] for independent wheel-speed errors σ_w: q̇ = r diag(2/3, 2/3, 1/(3L²)) Pᵀ ω_w.

    var(vx) = (2r/3)² Σ sin²(θ+α_i) σ_w² = (2/3) r² σ_w² (Σ sin² = 3/2), var(ω) = 3 (r/(3L))² σ_w².
    """
    return np.array([p.r * sigma_w * math.sqrt(2.0 / 3.0)] * 2 + [p.r / (3.0 * p.L) * math.sqrt(3.0) * sigma_w])


# --------------------------------------------------------------------------------------------------
# The input matrix
# --------------------------------------------------------------------------------------------------


def test_wheel_input_matrix_hand_numbers() -> None:
    # b1 = 0.4, b2 L = 0.181818… · 0.5 = 0.090909…: diagonal b1 + b2 L, off-diagonal b1 cos(2π/3) + b2 L.
    Mw = wheel_input_matrix(PAPER)
    b2L = (1.0 * 0.1 * 0.5 / (3 * 0.1 * 0.25 + 20.0 * 0.01)) * 0.5
    assert b2L == pytest.approx(0.0909090909, rel=1e-9)
    expected = np.full((3, 3), -0.2 + b2L)
    np.fill_diagonal(expected, 0.4 + b2L)
    np.testing.assert_allclose(Mw, expected, rtol=1e-12)


@given(st.floats(-10.0, 10.0))
def test_wheel_input_matrix_independent_of_theta(theta: float) -> None:
    PG = wheel_matrix(theta, PAPER.L) @ input_matrix(theta, PAPER)
    np.testing.assert_allclose(PG, wheel_input_matrix(PAPER), atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Odometry: hand-computed numbers, the exact inverse of eq. 2, second order
# --------------------------------------------------------------------------------------------------


def test_odometry_pure_rotation_hand_numbers() -> None:
    # Every wheel turns 2π rad: Δθ = r/(3L) · 3 · 2π = 0.1/0.5 · 2π = 0.4π; Σ sin(θ+α_i) = Σ cos = 0 → no Δx, Δy.
    odo = OmniOdometry(PAPER)
    odo.reset([0.2, -0.1, 0.3], [1.0, 2.0, 3.0])
    n = 1000
    for k in range(1, n + 1):
        phi = np.array([1.0, 2.0, 3.0]) + 2.0 * math.pi * k / n
        odo.update(phi, [1.5, 1.5, 1.5])
    np.testing.assert_allclose(odo.x1, [0.2, -0.1, 0.3 + 0.4 * math.pi], atol=1e-12)
    # ω = r/(3L) Σ ω_i = 0.1/1.5 · 4.5 = 0.3 rad/s, no translation
    np.testing.assert_allclose(odo.x2, [0.0, 0.0, 0.3], atol=1e-12)


def test_odometry_pure_translation_hand_numbers() -> None:
    # θ = 0, 1 m along world x: ω_w = (1/r) P(0) [1, 0, 0] → Δφ = 10 · [0, −sin 2π/3, −sin 4π/3]
    # = [0, −8.660254, +8.660254] rad; back: Δx = (2r/3)(√3/2 · 8.660254 · 2) = 1.0, Δy = 0, Δθ = 0.
    odo = OmniOdometry(PAPER)
    odo.reset([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    s = 5.0 * math.sqrt(3.0)  # 8.660254…
    for k in range(1, 101):
        odo.update(np.array([0.0, -s, s]) * k / 100, [0.0, -s, s])
    np.testing.assert_allclose(odo.x1, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(odo.x2, [1.0, 0.0, 0.0], atol=1e-12)


def test_odometry_translation_at_heading() -> None:
    # θ = π/2, 0.5 m along world y (= along the body's own x). P(π/2) row i = [−cos α_i, −sin α_i, L], so
    # Δφ = P(π/2) [0, 0.5, 0] / r = −5 sin α_i = [0, −4.330127, +4.330127] rad.
    theta = math.pi / 2.0
    dphi = np.array([0.0, -2.5 * math.sqrt(3.0), 2.5 * math.sqrt(3.0)])
    np.testing.assert_allclose(wheel_matrix(theta, PAPER.L) @ [0.0, 0.5, 0.0] / PAPER.r, dphi, atol=1e-12)
    odo = OmniOdometry(PAPER)
    odo.reset([1.0, 2.0, theta], [0.0, 0.0, 0.0])
    odo.update(dphi, dphi)  # one big step: exact, since θ does not change
    np.testing.assert_allclose(odo.x1, [1.0, 2.5, theta], atol=1e-12)
    np.testing.assert_allclose(odo.x2, [0.0, 0.5, 0.0], atol=1e-12)


@settings(max_examples=50)
@given(
    st.floats(-20.0, 20.0),
    st.floats(-2.0, 2.0),
    st.floats(-2.0, 2.0),
    st.floats(-3.0, 3.0),
)
def test_odometry_velocity_inverts_eq2(theta: float, vx: float, vy: float, w: float) -> None:
    omega_w = wheel_matrix(theta, PAPER.L) @ np.array([vx, vy, w]) / PAPER.r
    out = np.zeros(3)
    OmniOdometry(PAPER).velocity(theta, omega_w, out=out)
    np.testing.assert_allclose(out, [vx, vy, w], atol=1e-12)


def test_odometry_midpoint_is_second_order(traj: Trajectory) -> None:
    # Exact (unquantised) angles: the only error is the midpoint rule's; halving the step quarters it.
    def final_error(stride: int) -> float:
        odo = OmniOdometry(PAPER)
        odo.reset(traj.q[0], traj.phi[0])
        for k in range(stride, len(traj.t), stride):
            odo.update(traj.phi[k], traj.omega_w[k])
            last = k
        return float(np.linalg.norm(odo.x1[:2] - traj.q[last, :2]))

    e4, e8 = final_error(4), final_error(8)
    assert e8 < 1e-5
    assert 3.0 < e8 / e4 < 5.0


# --------------------------------------------------------------------------------------------------
# The whole estimator on the simulated trajectory
# --------------------------------------------------------------------------------------------------


def test_trajectory_is_representative(traj: Trajectory) -> None:
    # the runs below mean something only if the robot moves, turns, and the frames are irregular
    assert np.abs(traj.qd).max(axis=0).min() > 0.2
    assert np.abs(traj.phi[-1] - traj.phi[0]).max() > 30.0
    dts = np.diff(traj.t)
    assert dts.max() >= 2e-3 - 1e-12 and np.median(dts) == pytest.approx(1e-3)


def test_velocity_rms_with_speed_measurement(traj: Trajectory) -> None:
    """Velocity error RMS after 1 s, angle (8192 counts/rev) + speed (σ = 0.05 rad/s) measured.

    Bound 1 (why the filter is worth it): the raw speed measurement alone gives
    σ(vx) = r √(2/3) · 0.05 = 4.1 mm/s and σ(ω) = 5.8 mrad/s; the filter must be at least 2.5× better.
    Bound 2 (consistency): the error must not exceed the filter's own steady-state σ (from its P)
    mapped to the body, i.e. the filter is not overconfident; its Q overstates the true unmodelled
    acceleration (friction, coupling, τ_d), so the real error sits below it (≈ 0.7×).
    """
    angles, speeds = odrive_inputs(traj)
    run = run_estimator(traj, StateEstimator(PAPER), angles, speeds)
    rms = rms_after(run.x2 - traj.qd, traj.t)
    raw = body_sigma_from_wheel(SPEED_SIGMA, PAPER)
    assert np.all(rms < raw / 2.5), (rms, raw)
    sigma_kf = math.sqrt(run.est.wheels.P[:, 1, 1].max())
    assert np.all(rms < body_sigma_from_wheel(sigma_kf, PAPER)), (rms, sigma_kf)


def test_velocity_rms_angle_only(traj: Trajectory) -> None:
    """Angle only (ODrive without vel, or any incremental encoder).

    Differencing the quantised angle at 1 kHz would give σ(ω_w) = √2 · (2π/8192)/√12 / 1 ms = 0.31 rad/s,
    i.e. σ(vx) = 25 mm/s; the filter (which also knows the torques) must be 10× better, and consistent.
    """
    angles, _ = odrive_inputs(traj)
    run = run_estimator(traj, StateEstimator(PAPER), angles, None)
    rms = rms_after(run.x2 - traj.qd, traj.t)
    diff_sigma = math.sqrt(2.0) * (2.0 * math.pi / CPR) / math.sqrt(12.0) / 1e-3
    assert np.all(rms < body_sigma_from_wheel(diff_sigma, PAPER) / 10.0), rms
    sigma_kf = math.sqrt(run.est.wheels.P[:, 1, 1].max())
    assert np.all(rms < body_sigma_from_wheel(sigma_kf, PAPER)), (rms, sigma_kf)


def low_pass(err: np.ndarray, n: int = 100) -> np.ndarray:
    """Moving average over n samples (100 ms): keeps the lag part of an error, drops the white part."""
    k = np.ones(n) / n
    return np.stack([np.convolve(err[:, i], k, mode="same") for i in range(err.shape[1])], axis=1)


def test_torque_input_removes_lag(traj: Trajectory) -> None:
    # B u carries the commanded acceleration; with τ withheld the filter lags behind every acceleration.
    # The lag is the slow part of the error (the fast part is quantisation): it must drop by > 30 %
    # (it drops ≈ 2× on this trajectory; the residual is friction, coupling and τ_d, which B does not model).
    angles, _ = odrive_inputs(traj)
    with_tau = run_estimator(traj, StateEstimator(PAPER), angles, None).x2 - traj.qd
    without = run_estimator(traj, StateEstimator(PAPER), angles, None, use_tau=False).x2 - traj.qd
    lag_with, lag_without = rms_after(low_pass(with_tau), traj.t), rms_after(low_pass(without), traj.t)
    assert np.all(lag_with < 0.7 * lag_without), (lag_with, lag_without)


def test_pose_after_20_s(traj: Trajectory) -> None:
    """Pose from the measured angle increments: within 1 mm / 1 mrad of the truth after 20 s.

    One count is r · 2π/8192 = 77 µm of wheel travel; the increments telescope, so the error stays a few
    counts instead of growing with the 20 000 updates (a random walk of the quantisation error would be
    √20000 · 22 µm ≈ 3 mm).
    """
    angles, speeds = odrive_inputs(traj)
    run = run_estimator(traj, StateEstimator(PAPER), angles, speeds)
    assert traj.t[-1] >= DURATION - 3e-3
    err = run.x1[-1] - traj.q[-1]
    assert np.all(np.abs(err[:2]) < 1e-3), err
    assert abs(err[2]) < 1e-3, err


def test_first_update_uses_initial_state(traj: Trajectory) -> None:
    est = StateEstimator(PAPER)
    est.reset([0.3, 0.45, -0.4], [0.15, 0.15, 0.10])  # CONTROL.md §5 initial state
    omega0 = wheel_matrix(-0.4, PAPER.L) @ np.array([0.15, 0.15, 0.10]) / PAPER.r
    est.update(0.0, [1.0, 2.0, 3.0], None, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(est.x1, [0.3, 0.45, -0.4])
    np.testing.assert_allclose(est.x2, [0.15, 0.15, 0.10], atol=1e-12)
    np.testing.assert_allclose(est.wheels.omega, omega0, atol=1e-12)


def test_stale_wheel_is_predicted_not_refused(traj: Trajectory) -> None:
    # Wheel 2's frames go missing for 20 samples out of every 100: the loop still sees its last reading.
    angles, speeds = odrive_inputs(traj)
    n = len(traj.t)
    fresh = np.ones((n, 3), dtype=bool)
    fresh[:, 1] = (np.arange(n) % 100) < 80
    fresh[0] = True
    stale_a, stale_s = angles.copy(), speeds.copy()
    for k in range(1, n):
        if not fresh[k, 1]:
            stale_a[k, 1], stale_s[k, 1] = stale_a[k - 1, 1], stale_s[k - 1, 1]

    def run(mask: bool) -> tuple[np.ndarray, np.ndarray]:
        est = StateEstimator(PAPER)
        est.reset(traj.q[0], traj.qd[0])
        X1, X2 = np.zeros((n, 3)), np.zeros((n, 3))
        for k in range(n):
            tau = traj.tau[k - 1] if k else traj.tau[0]
            est.update(traj.t[k], stale_a[k], stale_s[k], tau, fresh[k] if mask else None)
            X1[k], X2[k] = est.x1, est.x2
        return np.abs(X1 - traj.q).max(axis=0), rms_after(X2 - traj.qd, traj.t)

    (pose_masked, v_masked), (pose_unmasked, v_unmasked) = run(True), run(False)
    # masked: as good as with every frame (the gaps are bridged by the prediction)
    assert np.all(pose_masked < 1e-3), pose_masked
    assert np.all(v_masked < np.array([2e-3, 2e-3, 3e-3])), v_masked
    # re-fusing the stale reading as current stalls the wheel in the filter: ≈ 40× worse here
    assert np.all(v_masked < 0.2 * v_unmasked), (v_masked, v_unmasked)
    assert np.all(pose_masked < pose_unmasked), (pose_masked, pose_unmasked)


# --------------------------------------------------------------------------------------------------
# DJI: 13-bit motor angle that wraps, through the gearbox
# --------------------------------------------------------------------------------------------------


def dji_inputs(tr: Trajectory, gear: float) -> tuple[np.ndarray, np.ndarray]:
    """Motor angle counts 0..8191 mapped to the wheel side, in [0, 2π/gear); speed from integer motor rpm."""
    motor = tr.phi * gear
    counts = np.floor(np.mod(motor, 2.0 * math.pi) * 8192 / (2.0 * math.pi)).astype(int) % 8192
    wrapped = counts * (2.0 * math.pi / 8192) / gear
    rpm = np.round(tr.omega_w * gear * 60.0 / (2.0 * math.pi))
    return wrapped, rpm * (2.0 * math.pi / 60.0) / gear


@pytest.mark.parametrize("with_rpm", [False, True])
def test_dji_wrapped_angle_across_many_wraps(traj: Trajectory, with_rpm: bool) -> None:
    wrapped, speed = dji_inputs(traj, DJI_GEAR)
    motor_revs = np.abs(traj.phi[-1] - traj.phi[0]) * DJI_GEAR / (2.0 * math.pi)
    assert motor_revs.max() > 200  # many wraps
    rpm_sigma = 2.0 * math.pi / 60.0 / DJI_GEAR / math.sqrt(12.0)
    wheels = WheelStateEstimator(PAPER, gear_ratio=DJI_GEAR, wrapped_angle=True, speed_sigma=rpm_sigma)
    run = run_estimator(traj, StateEstimator(PAPER, wheels), wrapped, speed if with_rpm else None)
    # unwrapped angle = true angle up to one count (plus the constant offset of the first reading)
    count = 2.0 * math.pi / (8192 * DJI_GEAR)
    unwrapped_travel = run.angle_meas - run.angle_meas[0]
    true_travel = traj.phi - traj.phi[0]
    assert np.abs(unwrapped_travel - true_travel).max() < 1.5 * count
    err = run.x1[-1] - traj.q[-1]
    assert np.all(np.abs(err) < 1e-3), err
    rms = rms_after(run.x2 - traj.qd, traj.t)
    assert np.all(rms < np.array([2e-3, 2e-3, 3e-3])), rms


def test_dji_unwrap_survives_dropped_frames() -> None:
    # Gaps of 25 ms at 10 rad/s of wheel: the motor turns 4.8 rad between two readings, more than half a
    # revolution, so unwrapping by the smallest difference would slip a revolution; unwrapping against the
    # filter's prediction (which carries the speed) does not.
    gear = DJI_GEAR
    wheels = WheelStateEstimator(PAPER, gear_ratio=gear, wrapped_angle=True, accel_psd=1e-3)
    period = 2.0 * math.pi / gear
    count = period / 8192
    assert 10.0 * 0.025 * gear > math.pi
    phi, speed = 0.0, 10.0
    wheels.start([0.0] * 3, [speed] * 3)
    for k in range(1, 3000):
        dt = 0.025 if k % 50 == 0 else 0.001
        phi += speed * dt
        meas = math.floor((phi % period) / count) * count
        wheels.update(dt, [meas] * 3, None, [0.0, 0.0, 0.0])
        assert abs(wheels.angle_meas[0] - phi) < 1.5 * count, k
    assert phi / period > 100  # many motor revolutions, 60 gaps


# --------------------------------------------------------------------------------------------------
# Variable dt and no allocation of our own
# --------------------------------------------------------------------------------------------------


def test_dt_rebuild_only_when_dt_changes() -> None:
    wheels = WheelStateEstimator(PAPER, dt_rtol=0.02)
    wheels.start([0.0] * 3, [0.0] * 3)
    wheels.update(1.01e-3, [0.0] * 3, None, [0.1, 0.0, 0.0])
    assert wheels.F[0, 1] == 1e-3  # within 2 %: kept
    wheels.update(3e-3, [0.0] * 3, None, [0.1, 0.0, 0.0])
    assert wheels.F[0, 1] == 3e-3  # rebuilt
    np.testing.assert_allclose(wheels.B(1)[1], 3e-3 * wheels.Mw_r[1])
    np.testing.assert_allclose(wheels.B(2)[0], 0.5 * 9e-6 * wheels.Mw_r[2])
    # Q = q [[dt³/3, dt²/2], [dt²/2, dt]], q = accel_psd = 0.1
    np.testing.assert_allclose(wheels.Q, 0.1 * np.array([[9e-9, 4.5e-6], [4.5e-6, 3e-3]]), rtol=1e-12)


def test_prediction_is_exact_for_constant_torque() -> None:
    # Free wheels, torque held over dt: prior = [φ + dt ω + ½ dt² a, ω + dt a], a = (1/r) M_w τ, for any dt.
    wheels = WheelStateEstimator(PAPER)
    tau = np.array([0.2, -0.1, 0.05])
    a = wheel_input_matrix(PAPER) @ tau / PAPER.r
    # by hand, M_w = 0.490909 on the diagonal, −0.109091 off it:
    # a_1 = (0.490909 · 0.2 + 0.109091 · 0.1 − 0.109091 · 0.05) / 0.1 = 1.036364 rad/s², etc.
    np.testing.assert_allclose(a, [1.036364, -0.763636, 0.136364], atol=1e-6)
    wheels.start([0.0] * 3, [0.0] * 3)
    rng = np.random.default_rng(3)
    for dt in (1e-3, 1e-3, 2.5e-3, 0.7e-3, 10e-3):
        phi0, w0 = wheels.angle.copy(), wheels.omega.copy()
        wheels.update(dt, rng.normal(0, 1, 3), rng.normal(0, 1, 3), tau)
        for i in range(3):
            expected = [phi0[i] + dt * w0[i] + 0.5 * dt * dt * a[i], w0[i] + dt * a[i]]
            np.testing.assert_allclose(wheels.x_prior[i], expected, rtol=1e-12, atol=1e-15)


def test_no_memory_growth_over_10000_updates(traj: Trajectory) -> None:
    # Warm up under tracing, so that the arrays filterpy keeps between calls (x, P, K, S, x_prior, …) are
    # traced in both snapshots: what differs then is growth, not the filter's (constant) working set.
    angles, speeds = odrive_inputs(traj)
    est = StateEstimator(PAPER)
    est.reset(traj.q[0], traj.qd[0])
    rows = [(float(traj.t[k]), angles[k].copy(), speeds[k].copy(), traj.tau[k].copy()) for k in range(10_500)]
    gc.collect()
    tracemalloc.start(1)
    try:
        for t, a, s, tau in rows[:500]:
            est.update(t, a, s, tau)
        gc.collect()
        before = tracemalloc.take_snapshot()
        for t, a, s, tau in rows[500:]:
            est.update(t, a, s, tau)
        gc.collect()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    # Bound: < 256 B net over 10 000 updates, i.e. a few objects that changed hands through CPython's float
    # free list (not traced when reused) — a leak of one float per update would show as 240 kB.
    ours = [tracemalloc.Filter(True, estimator_module.__file__)]
    growth = sum(d.size_diff for d in after.filter_traces(ours).compare_to(before.filter_traces(ours), "filename"))
    assert growth < 256, growth
    everything = [tracemalloc.Filter(False, tracemalloc.__file__)]  # but tracemalloc's own bookkeeping
    total = sum(
        d.size_diff for d in after.filter_traces(everything).compare_to(before.filter_traces(everything), "filename")
    )
    assert total < 1024, total  # filterpy's per-call arrays are freed too
