"""The loop's Kalman filter (firmware_py.estimator.WheelStateEstimator, on floats) against filterpy's.

filterpy stays the reference: :class:`FilterpyWheelEstimator` runs the same three filters on filterpy's
``KalmanFilter`` (same F, B, Q, H, R; predict, update with the Joseph form). Here both see the same random
frame sequences — irregular dt, repeated readings, per-wheel dropouts in bursts (feedback loss), angle-only
and wrapped (DJI) angles — and must agree after every update within 1e-12 (relative to the value's scale).
The only differences are rounding: filterpy inverts S with LAPACK and sums B·u with BLAS, the in-place filter
uses the 2×2 adjugate and plain float sums.

The covariance through a gap is checked against the model itself, not only against filterpy: the white-
acceleration model discretises exactly, so k predictions of dt must give the covariance of one prediction of
k·dt (Q(k·dt) = Σ F^j Q(dt) F^jᵀ).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.estimator import FilterpyWheelEstimator, StateEstimator, WheelStateEstimator
from firmware_py.model import RobotParams

PAPER = RobotParams(m=10.0, Iv=20.0, Iw=0.1, r=0.1, L=0.5, c=0.01, k=1.0)  # CONTROL.md §5
DJI_GEAR = 3591.0 / 187.0
#: agreement required, relative to each quantity's scale (the issue's 1e-12)
RTOL = 1e-12

MODES = {
    # name: (estimator options, use the speed reading)
    "odrive": ({"encoder_cpr": 8192}, True),
    "angle-only": ({"encoder_cpr": 8192}, False),
    "dji-wrapped": ({"encoder_cpr": 8192, "gear_ratio": DJI_GEAR, "wrapped_angle": True, "accel_psd": 2.0}, True),
    "realtime-sigma": ({"encoder_cpr": 8192, "angle_sigma": 0.002, "accel_psd": 2.0, "speed_sigma": 0.05}, True),
}


def frame_sequence(seed: int, n: int, wrapped_period: float) -> list[tuple[float, list, list, list, list]]:
    """(dt, angles, speeds, torques, fresh) per update: a wheel motion sampled irregularly, with dropouts.

    dt: mostly 1 ms ± 3 % jitter (so F, B, Q are rebuilt sometimes and kept sometimes), now and then a skipped
    period (2–5 ms) or a repeated reading (dt = 0); per wheel, bursts of 1–60 missing frames (fresh False).
    """
    rng = np.random.default_rng(seed)
    phi = rng.uniform(-50.0, 50.0, 3)
    omega = rng.uniform(-5.0, 5.0, 3)
    gap_left = np.zeros(3, dtype=int)
    out = []
    for _ in range(n):
        u = rng.random()
        dt = 0.0 if u < 0.02 else (1e-3 * rng.integers(2, 6) if u < 0.07 else 1e-3 * (1.0 + rng.uniform(-0.03, 0.03)))
        omega += rng.normal(0.0, 0.05, 3)
        phi += omega * dt
        for i in range(3):
            if gap_left[i] > 0:
                gap_left[i] -= 1
            elif rng.random() < 0.03:
                gap_left[i] = rng.integers(1, 61)
        fresh = [bool(g == 0) for g in gap_left]
        meas = phi + rng.normal(0.0, 2e-4, 3)
        if wrapped_period > 0.0:
            meas = np.mod(meas, wrapped_period)
        speeds = omega + rng.normal(0.0, 0.05, 3)
        tau = rng.uniform(-1.0, 1.0, 3)
        out.append((float(dt), meas.tolist(), speeds.tolist(), tau.tolist(), fresh))
    return out


def assert_close(a: np.ndarray, b: np.ndarray, scale: float, what: str, k: int) -> None:
    err = float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
    assert err <= RTOL * scale, f"{what} after update {k}: |in-place − filterpy| = {err:.3g} > {RTOL:g} · {scale:.3g}"


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(sorted(MODES)))
def test_inplace_filter_matches_filterpy_on_random_frames_with_dropouts(seed: int, mode: str) -> None:
    opts, use_speed = MODES[mode]
    ours = WheelStateEstimator(PAPER, **opts)
    ref = FilterpyWheelEstimator(PAPER, **opts)
    frames = frame_sequence(seed, 600, ours.angle_period)
    _, a0, s0, _, _ = frames[0]
    omega0 = [1.0, -2.0, 0.5]
    ours.start(a0, omega0, s0 if use_speed else None)
    ref.start(a0, omega0, s0 if use_speed else None)
    missing = 0
    for k, (dt, angles, speeds, tau, fresh) in enumerate(frames[1:], start=1):
        ours.update(dt, angles, speeds if use_speed else None, tau, fresh)
        ref.update(dt, angles, speeds if use_speed else None, tau, fresh)
        missing += fresh.count(False)
        xs = max(1.0, float(np.abs(ref.x).max()))
        assert_close(ours.x, ref.x, xs, "x = [φ, ω]", k)
        assert_close(ours.angle_meas, ref.angle_meas, xs, "unwrapped measured angle", k)
        if dt > 0.0:
            assert_close(ours.x_prior, ref.x_prior, xs, "prior x", k)
        for i in range(3):  # each wheel's covariance on its own scale (a wheel in a gap has a larger one)
            assert_close(ours.P[i], ref.P[i], float(np.abs(ref.P[i]).max()), f"P of wheel {i}", k)
    # the sequence exercised what it should: dropouts, and in a gap the covariance grew
    assert missing > 50, missing


def test_covariance_through_a_gap_is_the_models() -> None:
    # 40 frames of wheel 1 missing at 1 kHz: its covariance after the gap equals one prediction over 40 ms
    # from the covariance before it (exact discretisation of the white-acceleration model), and the wheel's
    # angle variance grows ~ q·T³/3 + 2·T·p01 + T²·p11 + p00 over the gap.
    wheels = WheelStateEstimator(PAPER, accel_psd=2.0)
    one_shot = WheelStateEstimator(PAPER, accel_psd=2.0)
    zeros = [0.0, 0.0, 0.0]
    wheels.start(zeros, zeros, zeros)
    rng = np.random.default_rng(5)
    for _ in range(200):  # settle to the steady state with every frame
        wheels.update(1e-3, rng.normal(0, 1e-4, 3).tolist(), rng.normal(0, 0.05, 3).tolist(), zeros)
    P_before = wheels.P[1].copy()
    for _ in range(40):
        wheels.update(1e-3, zeros, zeros, [0.3, -0.2, 0.1], [True, False, True])
    # one prediction over 40 ms of the same filter state (same torques): F(T) P F(T)ᵀ + Q(T)
    T = 40e-3
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = 2.0 * np.array([[T**3 / 3.0, T**2 / 2.0], [T**2 / 2.0, T]])
    expected = F @ P_before @ F.T + Q
    np.testing.assert_allclose(wheels.P[1], expected, rtol=1e-9)
    assert wheels.P[1][0, 0] > 100.0 * P_before[0, 0]  # the gap is visible in P (≈ 4e-5 vs ≈ 5e-8 rad²)
    # and the in-place filter predicts over 40 ms in one call exactly like 40 calls of 1 ms
    one_shot.start(zeros, zeros, zeros)
    for _ in range(200):
        one_shot.update(1e-3, rng.normal(0, 1e-4, 3).tolist(), rng.normal(0, 0.05, 3).tolist(), zeros)
    P0 = one_shot.P[1].copy()
    one_shot.update(T, zeros, zeros, [0.3, -0.2, 0.1], [True, False, True])
    np.testing.assert_allclose(one_shot.P[1], F @ P0 @ F.T + Q, rtol=1e-12)
    # frames back: the covariance returns to its steady state within a few hundred updates
    for _ in range(300):
        wheels.update(1e-3, rng.normal(0, 1e-4, 3).tolist(), rng.normal(0, 0.05, 3).tolist(), zeros)
    np.testing.assert_allclose(wheels.P[1], P_before, rtol=1e-3)


@pytest.mark.parametrize("use_speed", [True, False])
def test_state_estimator_same_with_either_filter(use_speed: bool) -> None:
    # the whole estimator (filters + odometry) with the reference filters agrees too
    ours, ref = StateEstimator(PAPER), StateEstimator(PAPER, FilterpyWheelEstimator(PAPER))
    frames = frame_sequence(11, 2000, 0.0)
    for est in (ours, ref):
        est.reset([0.3, 0.45, -0.4], [0.15, 0.15, 0.1])
    for k, (dt, angles, speeds, tau, fresh) in enumerate(frames):
        t = 1e-3 * k + dt
        for est in (ours, ref):
            est.update(t, angles, speeds if use_speed else None, tau, fresh)
    np.testing.assert_allclose(ours.x1, ref.x1, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(ours.x2, ref.x2, rtol=0.0, atol=1e-10)
    assert ours.x1_l == ours.x1.tolist() and ours.x2_l == ours.x2.tolist()
    assert all(math.isfinite(v) for v in ours.x1_l + ours.x2_l)


def test_use_speed_false_fuses_the_angles_only() -> None:
    # estimator.use_speed false: the speed readings the loop passes are ignored — the estimate is filterpy's
    # angle-only filter (H = [1, 0]) fed no speeds at all, even when the readings are garbage (+3 rad/s bias);
    # with use_speed true the same garbage pulls the estimate (so the flag is what makes the difference)
    frames = frame_sequence(23, 1500, 0.0)
    angle_only = StateEstimator(PAPER, use_speed=False)
    ref = StateEstimator(PAPER, FilterpyWheelEstimator(PAPER))
    fused = StateEstimator(PAPER)
    for est in (angle_only, ref, fused):
        est.reset([0.1, -0.2, 0.3], [0.0, 0.0, 0.0])
    for k, (dt, angles, speeds, tau, fresh) in enumerate(frames):
        t = 1e-3 * k + dt
        biased = [v + 3.0 for v in speeds]
        angle_only.update(t, angles, biased, tau, fresh)
        fused.update(t, angles, biased, tau, fresh)
        ref.update(t, angles, None, tau, fresh)
    np.testing.assert_allclose(angle_only.x1, ref.x1, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(angle_only.x2, ref.x2, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(angle_only.wheels.P, ref.wheels.P, rtol=1e-12)
    # a 3 rad/s wheel-speed bias with the speed fused (σ_ω = 0.05 against 8192-cpr angles) moves the wheel speeds
    # by a large fraction of it; angle-only it cannot (the estimates above equal the no-speed reference)
    assert float(np.abs(fused.wheels.omega - angle_only.wheels.omega).max()) > 0.3


def test_make_estimator_reads_estimator_use_speed() -> None:
    from dataclasses import replace

    from firmware_py.config import load_config
    from firmware_py.runtime import make_estimator

    cfg = load_config()
    assert cfg.estimator.use_speed is True and make_estimator(cfg).use_speed is True  # the default: fused
    off = replace(cfg, estimator=replace(cfg.estimator, use_speed=False))
    est = make_estimator(off)
    assert est.use_speed is False
    est.reset([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    est.update(0.0, [0.0, 0.0, 0.0], [5.0, 5.0, 5.0], [0.0, 0.0, 0.0])
    assert est.wheels.omega_l == [0.0, 0.0, 0.0]  # the speed readings were not fused at start-up either


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
def test_lockstep_hil_with_angles_only(protocol: str, tmp_path) -> None:
    # estimator.use_speed false on the paper scenario, 5 s lockstep: the run completes inside the bounds and the
    # velocity estimate, from the angles alone, stays within 1e-2 m/s rms of the true plant (measured here:
    # ODrive ≈ 3.7e-3, DJI ≈ 1.4e-3, against ≈ 0.5e-3 / 1.0e-3 with the speed fused), and differs from the fused run
    from dataclasses import replace

    from firmware_py.config import load_config
    from hil.runner import HILOptions, run_hil

    cfg = load_config("config/paper.yaml")
    err = {}
    for use_speed in (False, True):
        c = replace(cfg, estimator=replace(cfg.estimator, use_speed=use_speed))
        m, rc = run_hil(c, HILOptions(protocol=protocol, bus="virtual", clock="lockstep", duration=5.0,
                                      out=tmp_path / str(use_speed), figures=False))
        assert rc == 0 and m["safety"]["stop_reason"] == "completed", m["safety"]
        err[use_speed] = m["estimator"]["velocity_rms_error"]
    assert max(err[False]) < 1e-2, err
    assert err[False] != err[True]


@pytest.mark.parametrize("use_speed", [True, False])
def test_shortcuts_shared_and_steady_covariance_stay_filterpys(use_speed: bool) -> None:
    # the two shortcuts of WheelStateEstimator on a sequence that takes every path: a fixed 1 ms period with every
    # wheel fresh (one shared covariance, then its steady state reused), a changed period (F, B, Q rebuilt), a
    # repeated reading (dt = 0), one wheel's 30-frame gap (a covariance per wheel), all three silent for 10 frames
    # (shared, predict only) — agreeing with filterpy after every update within 1e-12, as the random test
    opts = {"encoder_cpr": 8192, "angle_sigma": 0.002, "accel_psd": 2.0}
    ours = WheelStateEstimator(PAPER, **opts)
    ref = FilterpyWheelEstimator(PAPER, **opts)
    rng = np.random.default_rng(7)
    zeros = [0.0, 0.0, 0.0]
    ours.start(zeros, [0.5, -0.3, 0.2], zeros if use_speed else None)
    ref.start(zeros, [0.5, -0.3, 0.2], zeros if use_speed else None)
    all_fresh, one_gap, none = [True] * 3, [True, False, True], [False] * 3
    # (each change right after a stretch of steady-state updates, where a shortcut kept too long would show)
    plan = ([(1e-3, all_fresh)] * 1500 + [(1.2e-3, all_fresh)] * 1500 + [(0.0, all_fresh)] + [(1.2e-3, all_fresh)] * 800
            + [(1.2e-3, one_gap)] * 30 + [(1.2e-3, all_fresh)] * 300 + [(1.2e-3, none)] * 10
            + [(1.2e-3, all_fresh)] * 300)
    phi = np.zeros(3)
    steady_before_gap = 0.0
    for k, (dt, fresh) in enumerate(plan):
        phi += dt * np.array([1.0, -2.0, 0.5])
        angles = (phi + rng.normal(0.0, 1e-3, 3)).tolist()
        speeds = (np.array([1.0, -2.0, 0.5]) + rng.normal(0.0, 0.05, 3)).tolist() if use_speed else None
        tau = rng.uniform(-0.5, 0.5, 3).tolist()
        ours.update(dt, angles, speeds, tau, fresh)
        ref.update(dt, angles, speeds, tau, fresh)
        xs = max(1.0, float(np.abs(ref.x).max()))
        assert_close(ours.x, ref.x, xs, "x = [φ, ω]", k)
        assert_close(ours.angle_meas, ref.angle_meas, xs, "unwrapped measured angle", k)
        for i in range(3):
            assert_close(ours.P[i], ref.P[i], float(np.abs(ref.P[i]).max()), f"P of wheel {i}", k)
        if k == 1499:
            steady_before_gap = ours.steady_updates
    # the shortcuts were taken: over half of the first 1500 updates reused the steady state (measured: 813 with the
    # speed fused, more angle only), and the gap split the wheels
    assert steady_before_gap > 750, steady_before_gap
    assert ours.shared_updates + ours.steady_updates < ours.updates  # some updates ran per wheel
    assert ours.rebuilds == 1.0
