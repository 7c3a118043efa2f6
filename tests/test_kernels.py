"""The compiled kernels (firmware_py/_kernels.c) against the pure-Python blocks they stand in for.

The differentiator's kernel is the same operations in the same order: the same bits. The RBF network's is within
1e-12 of numpy's (exp from the C library, and the dot product summed in its own order: an ulp apart). The
whole DSC step (``DSCCore``) against DSCController.step's Python: closed loops, random gains on measured signals,
skipped periods and every breach, within 1e-10 of each logged signal's range.

Where the kernels were not built (no C compiler at install), these tests skip — unless OMR_REQUIRE_KERNELS=1
(``.ci/run`` sets it), where a missing build is a failure.
"""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py import kernels
from firmware_py.blocks.differentiator import LevantDifferentiator
from firmware_py.blocks.rbf import RBFNetwork, diagonal_centres
from firmware_py.config import load_config
from firmware_py.controllers import make_controller

ROOT = Path(__file__).resolve().parents[1]

needs_kernels = pytest.mark.skipif(
    kernels.c is None and os.environ.get("OMR_REQUIRE_KERNELS", "") in ("", "0"),
    reason="firmware_py._kernels was not built (no C compiler at install?), or OMR_PURE_PYTHON is set",
)


def test_the_kernels_are_built_where_ci_requires_them() -> None:
    if os.environ.get("OMR_REQUIRE_KERNELS", "") in ("", "0"):
        pytest.skip("OMR_REQUIRE_KERNELS is not set (CI sets it)")
    assert kernels.c is not None, "firmware_py._kernels is missing: `pip install -e .` did not compile it"
    assert kernels.name() == "c"


def test_omr_pure_python_turns_the_kernels_off(tmp_path: Path) -> None:
    code = "from firmware_py import kernels; print(kernels.name())"
    env = {**os.environ, "OMR_PURE_PYTHON": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "python"
    # and a run says so: the loop line and metrics.json
    run = subprocess.run([sys.executable, "-m", "firmware_py", "hil", "--duration", "0.3", "--no-figures",
                          "--out", str(tmp_path)], env=env, capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert "python kernels" in run.stdout
    import json

    assert json.loads((tmp_path / "blf-dsc" / "metrics.json").read_text())["loop"]["kernels"] == "python"


@needs_kernels
@pytest.mark.parametrize("m", [1, 10, 37])
def test_levant_kernel_is_the_python_bit_for_bit(m: int) -> None:
    rng = random.Random(m)
    fast = LevantDifferentiator(30.0, 200.0, m)
    ref = LevantDifferentiator(30.0, 200.0, m, compiled=False)
    assert fast._levant3 is not None and ref._levant3 is None
    alpha = [0.3, -0.2, 0.05]
    fast.reset(alpha)
    ref.reset(alpha)
    for k in range(3000):
        for i in range(3):
            alpha[i] += rng.gauss(0.0, 0.01)
        if k % 97 == 0:  # e == 0 exactly on one axis: the branch with no sign
            fast.zeta1[1] = ref.zeta1[1] = alpha[1]
        Ts = 1e-3 * (1 + (k % 5 == 0))  # a longer period now and then (more sub-steps from the caller)
        sub = m * (2 if Ts > 1e-3 else 1)
        fast.update(alpha, Ts, sub)
        ref.update(alpha, Ts, sub)
        assert fast.zeta1 == ref.zeta1 and fast.zeta2 == ref.zeta2, k
    assert all(type(v) is float for v in fast.zeta1 + fast.zeta2)


@needs_kernels
def test_levant_kernel_rejects_what_it_cannot_read() -> None:
    d = LevantDifferentiator(30.0, 200.0, 10)
    with pytest.raises(TypeError):
        d.update(np.zeros(3), 1e-3)  # an array, not a list or tuple of floats
    with pytest.raises(TypeError):
        d.update([0.0, 0.0], 1e-3)


@needs_kernels
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rbf_kernel_is_numpy_within_1e_12(seed: int) -> None:
    rng = np.random.default_rng(seed)
    centres = diagonal_centres(10, -1.0, 1.0) if seed == 0 else rng.normal(size=(7 + seed, 3))
    fast, ref = RBFNetwork(centres, 4.0), RBFNetwork(centres, 4.0, compiled=False)
    assert fast._core is not None and ref._core is None
    W0 = rng.normal(size=fast.W.shape)
    fast.W[:] = W0
    ref.W[:] = W0
    for k in range(500):
        Z = list(rng.normal(scale=2.0, size=3))
        s = list(rng.normal(size=3))
        np.testing.assert_allclose(fast.basis(Z), ref.basis(np.array(Z)), rtol=1e-12, atol=0)
        np.testing.assert_allclose(fast.output(), ref.output(), rtol=1e-12, atol=1e-15)
        if k % 2:
            fast.adapt3(s, 2.0, 0.1, 1e-3)
            ref.adapt3(s, 2.0, 0.1, 1e-3)
        else:
            keep = [1.0 - 1e-3 * 2.0 * 0.1 if v > 0 else 1.0 for v in s]  # the dead zone's frozen channels
            s_dz = [v if v > 0 else 0.0 for v in s]
            fast.adapt_rows3(s_dz, keep, 2.0, 1e-3)
            ref.adapt_rows3(s_dz, keep, 2.0, 1e-3)
        np.testing.assert_allclose(fast.W, ref.W, rtol=1e-12, atol=1e-15)
    assert np.abs(fast.W - W0).max() > 1e-3  # the weights did move


@needs_kernels
def test_rbf_adapt_kernel_is_the_numpy_arithmetic_exactly() -> None:
    # the adaptive law has no exp and no sum: the same products and sums, the same bits
    rng = np.random.default_rng(5)
    fast, ref = RBFNetwork(diagonal_centres(10, -1, 1), 4.0), RBFNetwork(diagonal_centres(10, -1, 1), 4.0,
                                                                         compiled=False)
    S = rng.random(10)
    fast.S[:] = S
    ref.S[:] = S
    for _ in range(200):
        s = list(rng.normal(size=3))
        fast.adapt3(s, 3.0, 0.2, 1e-3)
        ref.adapt3(s, 3.0, 0.2, 1e-3)
    assert np.array_equal(fast.W, ref.W)


def _pair(name: str, cfg, monkeypatch: pytest.MonkeyPatch):
    """The controller ``name`` with the compiled step, and the same on the pure-Python blocks (the reference)."""
    fast = make_controller(name, cfg)
    with monkeypatch.context() as mp:
        mp.setattr(kernels, "c", None)
        ref = make_controller(name, cfg)
    if name != "pd":
        assert fast._core is not None and ref._core is None and ref.net._core is None and ref.diff._levant3 is None
    return fast, ref


def _dt(k: int, Ts: float) -> float | None:
    """The loop's measured period now and then longer (skipped periods), None (= Ts) otherwise."""
    return 2.0 * Ts if k % 7 == 3 else (3.2 * Ts if k % 13 == 5 else (None if k % 2 else Ts))


def _run(name: str, cfg_name: str, monkeypatch: pytest.MonkeyPatch) -> tuple[np.ndarray, np.ndarray]:
    """A closed loop on the nominal model (explicit Euler at Ts), both controllers, each on its own state."""
    cfg = load_config(ROOT / "config" / cfg_name)
    out = []
    for ctrl in _pair(name, cfg, monkeypatch):
        model = ctrl.model  # ẋ2 = F(x2) + G(θ) τ, the controller's own model
        x1, x2 = list(cfg.initial.x1), list(cfg.initial.x2)
        sig = np.empty((2000, len(ctrl.signals)))
        Ts = cfg.sim.Ts
        for k in range(sig.shape[0]):
            tau = ctrl.step(k * Ts, x1, x2, _dt(k, Ts))
            a = model.accel(x1[2], x2[0], x2[1], x2[2], float(tau[0]), float(tau[1]), float(tau[2]))
            for i in range(3):
                x1[i] += Ts * x2[i]
                x2[i] += Ts * float(a[i])
            sig[k] = ctrl.signals
        assert not ctrl.breach
        out.append(sig)
    return out[0], out[1]


def _rel(fast: np.ndarray, ref: np.ndarray) -> float:
    scale = np.maximum(np.abs(ref).max(axis=0), 1e-12)
    return float((np.abs(fast - ref).max(axis=0) / scale).max())


@needs_kernels
@pytest.mark.parametrize("name", ["blf-dsc", "quadratic-dsc"])
@pytest.mark.parametrize("cfg_name", ["paper.yaml", "default.yaml"])
def test_a_closed_loop_with_the_kernels_is_the_python_one(name: str, cfg_name: str,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    fast, ref = _run(name, cfg_name, monkeypatch)
    rel = _rel(fast, ref)
    print(f"{name} {cfg_name}: largest difference over 2000 steps, relative to each signal's range: {rel:.2e}")
    assert math.isfinite(rel) and rel < 1e-10


@needs_kernels
def test_the_compiled_step_is_the_python_on_measured_signals_with_random_gains(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the gains of the batched evaluator's test (dead zone and projection on for some), fed one noisy measured
    # trajectory: saturation, the auxiliary system, the dead zone's band and the projection all act
    from tests.test_batch import _random_configs

    base = load_config(ROOT / "config" / "paper.yaml")
    rng = np.random.default_rng(11)
    t = np.arange(1500) * base.sim.Ts
    X1 = np.array(base.initial.x1) + 0.02 * np.sin(np.outer(t, [3.0, 2.0, 1.0])) + rng.normal(0, 2e-5, (1500, 3))
    X2 = 0.06 * np.cos(np.outer(t, [3.0, 2.0, 1.0])) + rng.normal(0, 1e-3, (1500, 3))
    worst = 0.0
    for cfg in _random_configs(base, rng, 8):
        fast, ref = _pair("blf-dsc", cfg, monkeypatch)
        a, b = np.empty((len(t), 34)), np.empty((len(t), 34))
        for k in range(len(t)):
            x1, x2 = X1[k].tolist(), X2[k].tolist()
            fast.step(t[k], x1, x2, _dt(k, cfg.sim.Ts))
            ref.step(t[k], x1, x2, _dt(k, cfg.sim.Ts))
            a[k], b[k] = fast.signals, ref.signals
        assert fast.breach == ref.breach and fast.breach_reason == ref.breach_reason
        assert fast.rho == pytest.approx(ref.rho, rel=1e-10, abs=1e-15)
        worst = max(worst, _rel(a, b))
    print(f"8 random gain sets, 1500 steps each: largest relative difference {worst:.2e}")
    assert worst < 1e-10


@needs_kernels
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("case", ["barrier z1", "barrier z2", "nan theta", "inf demand", "nan z1"])
def test_a_breach_in_the_compiled_step_is_the_python_one(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = load_config(ROOT / "config" / "paper.yaml")
    # eq. 47 has no barrier: a NaN θ and an infinite velocity reach G⁻¹(θ) and v there
    name = "quadratic-dsc" if case in ("nan theta", "inf demand") else "blf-dsc"
    fast, ref = _pair(name, cfg, monkeypatch)
    x1, x2 = list(cfg.initial.x1), list(cfg.initial.x2)
    for c in (fast, ref):
        for k in range(5):
            c.step(k * 1e-3, x1, x2)
    xd, vd = fast.ref.evaluate(5e-3)
    bad1, bad2 = list(x1), list(x2)
    if case == "barrier z1":
        bad1[1] = xd[1] + 1.01 * cfg.dsc.kb1[1]
    elif case == "barrier z2":
        bad2[2] = vd[2] + 1.5 * cfg.dsc.kb2[2]
    elif case == "nan theta":
        bad1[2] = math.nan
    elif case == "inf demand":
        bad2[0] = math.inf
    else:
        bad1[0] = math.nan
    ta, tb = fast.step(5e-3, bad1, bad2), ref.step(5e-3, bad1, bad2)
    assert fast.breach != 0 and (fast.breach, fast.breach_reason) == (ref.breach, ref.breach_reason)
    assert fast.breach_reason.startswith({"nan theta": "non-finite state", "inf demand": "non-finite torque"}.get(
        case, "barrier reached on axis"))
    assert ta.tolist() == tb.tolist() == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(fast.signals, ref.signals, rtol=1e-12, atol=1e-15)
    assert fast.step(6e-3, x1, x2).tolist() == [0.0, 0.0, 0.0]  # latched


@needs_kernels
@pytest.mark.parametrize("mode", ["odrive", "angle-only", "dji-wrapped", "realtime-sigma"])
@pytest.mark.parametrize("seed", [3, 4])
def test_kalman_kernel_is_the_python_bit_for_bit(mode: str, seed: int) -> None:
    # the frame sequences of the filterpy test: irregular dt, repeated readings, per-wheel dropouts in bursts
    from firmware_py.estimator import WheelStateEstimator
    from tests.test_estimator_inplace import MODES, PAPER, frame_sequence

    opts, use_speed = MODES[mode]
    fast, ref = WheelStateEstimator(PAPER, **opts), WheelStateEstimator(PAPER, compiled=False, **opts)
    assert fast._kf3 is not None and ref._kf3 is None
    rng = random.Random(seed)
    random_frames = frame_sequence(seed, 3000, fast.angle_period)
    a0, w0, tau0 = random_frames[0][1], random_frames[0][2], random_frames[0][3]
    # first every wheel fresh: 1500 updates of exactly 1 ms (the steady-state shortcut engages), 1500 with ±3 %
    # jitter (one shared covariance, F, B, Q rebuilt now and then); then the random frames with their dropouts
    steady = [(1e-3, [a + 0.002 * j for a in a0], w0, tau0, [True] * 3) for j in range(1, 1501)]
    jitter = [(1e-3 * (1 + rng.uniform(-0.03, 0.03)), [a + 0.003 + 0.002 * j for a in a0], w0, tau0, [True] * 3)
              for j in range(1500)]
    frames = [random_frames[0], *steady, *jitter, *random_frames[1:]]
    fast.start(frames[0][1], [0.0] * 3, frames[0][2] if use_speed else None)
    ref.start(frames[0][1], [0.0] * 3, frames[0][2] if use_speed else None)
    for k, (dt, angle, speed, tau, fresh) in enumerate(frames[1:]):
        if k % 7 == 0:  # numpy inputs now and then (omr replay passes arrays): read element by element
            angle, speed = np.array(angle), np.array(speed)
        fast.update(dt, angle, speed if use_speed else None, tau, fresh)
        ref.update(dt, angle, speed if use_speed else None, tau, fresh)
        assert (fast.angle_l, fast.omega_l, fast.angle_meas_l, fast._prior0, fast._prior1) == \
            (ref.angle_l, ref.omega_l, ref.angle_meas_l, ref._prior0, ref._prior1), k
        assert np.array_equal(fast.P, ref.P), k
    assert (fast.shared_updates, fast.steady_updates) == (ref.shared_updates, ref.steady_updates)
    assert fast.shared_updates > 100 and fast.steady_updates > 100  # both branches of the kernel did run


@needs_kernels
@pytest.mark.parametrize("mode", ["odrive", "angle-only", "dji-wrapped", "realtime-sigma"])
def test_the_compiled_estimator_update_is_the_python_bit_for_bit(mode: str) -> None:
    # StateEstimator.update in C (est3) where the case is the common one, the Python otherwise: pose and velocity
    # after every update are the same floats as the Python's alone, through dropouts, rebuilds and repeats
    from firmware_py.estimator import StateEstimator, WheelStateEstimator
    from tests.test_estimator_inplace import MODES, PAPER, frame_sequence

    opts, use_speed = MODES[mode]
    fast = StateEstimator(PAPER, WheelStateEstimator(PAPER, **opts), use_speed=use_speed)
    ref = StateEstimator(PAPER, WheelStateEstimator(PAPER, compiled=False, **opts), use_speed=use_speed)
    assert fast._est3 is not None and ref._est3 is None
    in_c, rebuilt_in_c = [0], [0]
    est3 = fast._est3

    def counting(*args: object) -> bool:
        r0 = fast.wheels.rebuilds
        done = est3(*args)
        in_c[0] += bool(done)
        rebuilt_in_c[0] += bool(done) and fast.wheels.rebuilds > r0
        return done

    fast._est3 = counting
    frames = frame_sequence(9, 4000, fast.wheels.angle_period)
    rng = random.Random(2)
    # every wheel fresh: the C path; a wall-clock dt, ±5 % (beyond dt_rtol: F, B, Q rebuilt from C)
    runs = [(1e-3 * (1 + rng.uniform(-0.05, 0.05)), None) for _ in range(1500)]
    for est in (fast, ref):
        est.reset([0.3, -0.2, 0.1], [0.05, 0.0, 0.02])
    t = 0.0
    calls = 0
    for k, (dt, angle, speed, tau, fresh) in enumerate(frames[:1] + [(d, *frames[1][1:4], f) for d, f in runs]
                                                       + frames[1:]):
        t += dt
        angle = [a + 2.0 * t for a in angle]  # the wheels turning
        if k % 11 == 0:
            angle, speed = np.array(angle), np.array(speed)  # numpy inputs read element by element
        for est in (fast, ref):
            est.update(t, angle, speed, tau, fresh)
        assert (fast.x1_l, fast.x2_l) == (ref.x1_l, ref.x2_l), k
        assert np.array_equal(fast.x1, ref.x1) and np.array_equal(fast.x2, ref.x2), k
        assert fast.wheels.angle_meas_l == ref.wheels.angle_meas_l and np.array_equal(fast.wheels.P, ref.wheels.P)
        calls += 1
    assert fast.wheels.updates == ref.wheels.updates == calls - 1
    assert in_c[0] > 1000 and calls - in_c[0] > 500  # both paths ran: C in the common case, the Python otherwise
    assert rebuilt_in_c[0] > 100, rebuilt_in_c  # a new dt no longer leaves the C path
    assert abs(fast.x1_l[0] - 0.3) > 1e-3  # the pose moved


@needs_kernels
@pytest.mark.parametrize("with_carry", [False, True])
def test_carry_forward_compiled_is_the_python_bit_for_bit(with_carry: bool) -> None:
    """fusion.carry_forward (the realtime loop's rule, replay's too) against its compiled twin on the same arrays:
    fresh and stale wheels, ages negative, zero, at and beyond max_age, NaN stamps and speeds."""
    from firmware_py.fusion import carry_forward, compiled_carry_forward

    rng = np.random.default_rng(5)
    angle, speed, stamp, fresh = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, dtype=bool)
    fn = compiled_carry_forward(angle, speed, stamp, fresh)
    assert fn is not None
    max_age = 0.005
    for _ in range(3000):
        angle[:] = rng.uniform(-50.0, 50.0, 3)
        speed[:] = rng.choice([rng.uniform(-30.0, 30.0), math.nan, 0.0, -0.0], 3)
        t_now = float(rng.uniform(0.0, 100.0))
        ages = rng.choice([rng.uniform(0.0, max_age), 0.0, max_age, -1e-4, 0.02, math.nan, math.inf], 3)
        stamp[:] = t_now - ages
        fresh[:] = rng.random(3) < 0.7
        carry = [float(v) for v in rng.uniform(-5.0, 5.0, 3)] if with_carry else None
        outs = []
        for f in (None, fn):
            a_now, s_now, fuse = [0.0] * 3, [0.0] * 3, [False] * 3
            if f is None:
                carry_forward(angle, speed, stamp, fresh, t_now, max_age, a_now, s_now, fuse, carry)
            else:
                f(t_now, max_age, a_now, s_now, fuse, carry)
            outs.append((np.array(a_now).tobytes(), np.array(s_now).tobytes(), [bool(x) for x in fuse]))
        assert outs[0] == outs[1], (angle, speed, stamp, fresh, t_now, carry)
    with pytest.raises(TypeError, match="lists of 3"):
        fn(0.0, max_age, np.zeros(3), [0.0] * 3, [False] * 3, None)
