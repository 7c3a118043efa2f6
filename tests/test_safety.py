"""Safety supervisor (issue #4): each trigger → its stop_reason and stop time, the clamp as a property, the
state machine, start-up messages, a real signal, and an allocation-free check/clamp.

Numbers: bounds are the paper scenario's (kc1 = [1.5, 2.0, 1.0], kc2 = [0.3, 0.25, 0.15], |τ| ≤ 1 N·m);
Ts = 1 ms; the stale-feedback stop must come within feedback_timeout_s + 2 periods of the last feedback.
"""

from __future__ import annotations

import json
import math
import os
import signal
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import breach
from firmware_py.safety import (
    FAULT,
    RUNNING,
    STARTING,
    STOP_REASONS,
    STOPPED,
    STOPPING,
    SafetyConfig,
    SafetySupervisor,
    install_signal_handlers,
    safety_problems,
)
from firmware_py.schema import parse_section

KC1 = (1.5, 2.0, 1.0)
KC2 = (0.3, 0.25, 0.15)
TAU = (1.0, 1.0, 1.0)
TS = 0.001
NODES = (10, 11, 12)
ZERO3 = np.zeros(3)


def make(cfg: SafetyConfig | None = None, start: bool = True, **kw: float) -> SafetySupervisor:
    sup = SafetySupervisor(cfg or SafetyConfig(**kw), KC1, KC2, TAU, TAU, node_ids=NODES)
    if start:
        assert sup.startup_check([True] * 3, [True] * 3) == []
    return sup


def run(sup: SafetySupervisor, steps: int, *, last_fb=None, errors=None, breach=None, x1=None, x2=None):
    """Drive ``check`` at Ts; the callables give per-step inputs; returns the step index of the stop or None."""
    age = np.zeros(3)
    err = np.zeros(3, dtype=np.int64)
    X1, X2 = np.zeros(3), np.zeros(3)
    for k in range(steps):
        t = k * TS
        for i in range(3):
            lf = last_fb(t, i) if last_fb else t
            age[i] = t - lf if lf is not None else math.nan
            err[i] = errors(t, i) if errors else 0
        X1[:] = x1(t) if x1 else 0.0
        X2[:] = x2(t) if x2 else 0.0
        b, why = breach(t) if breach else (0, "")
        if not sup.check(t, age, err, b, why, X1, X2):
            return k
    return None


# --------------------------------------------------------------------------------------------------
# triggers
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("timeout", [0.005, 0.02, 0.1])
def test_stale_feedback_stops_within_timeout_plus_two_periods(timeout: float) -> None:
    sup = make(feedback_timeout_s=timeout)
    t_loss = 0.5

    def last_fb(t: float, i: int) -> float:  # wheel 1's feedback stops at t_loss (quantised to the cycle)
        return min(t, t_loss) if i == 1 else t

    k = run(sup, 2000, last_fb=last_fb)
    assert k is not None
    assert sup.stop_reason == "stale_feedback"
    assert sup.state == STOPPING
    assert t_loss + timeout <= sup.stop_time_s <= t_loss + timeout + 2 * TS + 1e-12
    assert sup.event_time_s == pytest.approx(t_loss + timeout)
    assert 0.0 <= sup.stop_latency_ms <= 2 * TS * 1e3 + 1e-9
    assert "wheel 1 (node 11)" in sup.stop_detail
    assert sup.tripped


def test_never_received_feedback_is_stale() -> None:
    sup = make()
    k = run(sup, 10, last_fb=lambda t, i: None if i == 2 else t)
    assert k == 0
    assert sup.stop_reason == "stale_feedback"
    assert "wheel 2 (node 12)" in sup.stop_detail and "no motion feedback received" in sup.stop_detail
    assert sup.stop_latency_ms == 0.0


def test_driver_error_stops_on_the_cycle_it_is_seen() -> None:
    sup = make()
    k = run(sup, 1000, errors=lambda t, i: 0x40 if (i == 2 and t >= 0.3 - 1e-12) else 0)
    assert k == 300
    assert sup.stop_reason == "driver_error"
    assert sup.stop_time_s == pytest.approx(0.3)
    assert sup.stop_latency_ms == pytest.approx(0.0)
    assert "wheel 2 (node 12)" in sup.stop_detail and "0x40" in sup.stop_detail


def test_driver_error_ignored_when_heartbeat_check_is_off() -> None:
    sup = make(check_heartbeat=False)
    assert run(sup, 100, errors=lambda t, i: 0x800) is None
    assert sup.state == RUNNING


@pytest.mark.parametrize(
    ("breach_code", "reason", "code"),
    [
        (breach.BARRIER, "barrier reached on axis 0: |z1| = 0.5, |z2| = 0.01", "barrier"),
        (breach.NON_FINITE_DEMAND, "non-finite torque demand", "non_finite"),
        (breach.NON_FINITE_STATE, "non-finite state", "non_finite"),
        # the stop reason comes from the code, never from the words (issue 8: "a code, not a string prefix")
        (breach.NON_FINITE_DEMAND, "barrier-like words", "non_finite"),
    ],
)
def test_controller_breach_maps_to_barrier_or_non_finite(breach_code: int, reason: str, code: str) -> None:
    sup = make()
    k = run(sup, 100, breach=lambda t: (breach_code if t >= 0.05 - 1e-12 else breach.NONE, reason))
    assert k == 50
    assert sup.stop_reason == code
    assert sup.stop_time_s == pytest.approx(0.05)
    assert reason in sup.stop_detail


@pytest.mark.parametrize("which", ["x1", "x2"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_state_stops(which: str, bad: float) -> None:
    sup = make()
    v = lambda t: (0.0, bad if t >= 0.01 - 1e-12 else 0.0, 0.0)  # noqa: E731
    k = run(sup, 100, **{which: v})
    assert k == 10
    assert sup.stop_reason == "non_finite"
    assert f"{which}[1]" in sup.stop_detail


def test_non_finite_torque_clamped_then_stops_next_check() -> None:
    sup = make()
    out = np.zeros(3)
    sup.clamp(np.array([0.1, math.nan, 0.2]), out)
    assert out.tolist() == [0.1, 0.0, 0.2]
    assert run(sup, 5) == 0
    assert sup.stop_reason == "non_finite"


def test_x1_limit_stops_before_it_is_crossed_using_the_lookahead() -> None:
    cfg = SafetyConfig(x1_margin=0.98, lookahead_s=0.005)
    sup = make(cfg)
    v = 0.25  # m/s along x, from x = 1.40: the trip must come when x + v·L reaches 0.98 · 1.5 = 1.47
    k = run(sup, 2000, x1=lambda t: (1.40 + v * t, 0.0, 0.0), x2=lambda t: (v, 0.0, 0.0))
    assert k is not None and sup.stop_reason == "state_limit"
    x_stop = 1.40 + v * k * TS
    assert x_stop + v * 0.005 >= 0.98 * KC1[0] - 1e-12
    assert x_stop < 0.98 * KC1[0]  # the state itself had not reached the margin: the prediction tripped
    assert (1.40 + v * (k - 1) * TS) + v * 0.005 < 0.98 * KC1[0]  # the cycle before did not trip
    assert "x1[0]" in sup.stop_detail


def test_x2_limit_uses_the_measured_acceleration() -> None:
    cfg = SafetyConfig(x2_margin=0.98, lookahead_s=0.01)
    sup = make(cfg)
    a = 2.0  # m/s² on vy from 0.1 m/s: predicted vy + a·L reaches 0.98 · 0.25 = 0.245 at vy = 0.225
    k = run(sup, 1000, x2=lambda t: (0.0, 0.1 + a * t, 0.0))
    assert k is not None and sup.stop_reason == "state_limit"
    vy = 0.1 + a * k * TS
    assert vy < 0.98 * KC2[1]
    assert vy == pytest.approx(0.245 - a * 0.01, abs=a * TS + 1e-9)
    assert "x2[1]" in sup.stop_detail


def test_state_already_beyond_margin_moving_inwards_still_stops() -> None:
    sup = make()
    k = run(sup, 10, x1=lambda t: (0.0, 0.0, 0.99), x2=lambda t: (0.0, 0.0, -0.1))
    assert k == 0 and sup.stop_reason == "state_limit"


def test_request_stop_is_orderly() -> None:
    sup = make()
    assert run(sup, 10) is None
    sup.request_stop("signal", "SIGINT")
    assert sup.stop_requested
    assert run(sup, 10) == 0
    assert sup.stop_reason == "signal" and not sup.tripped
    assert "SIGINT" in sup.stop_detail


def test_first_trigger_wins_and_is_latched() -> None:
    sup = make()
    age = np.array([0.0, 1.0, 0.0])
    assert not sup.check(0.1, age, [0, 0x40, 0], breach.BARRIER, "barrier reached", ZERO3, ZERO3)
    assert sup.stop_reason == "stale_feedback"
    t0 = sup.stop_time_s
    assert not sup.check(0.2, ZERO3, [0, 0, 0], False, "", ZERO3, ZERO3)  # later cycles change nothing
    assert sup.stop_reason == "stale_feedback" and sup.stop_time_s == t0


# --------------------------------------------------------------------------------------------------
# the clamp: a property over arbitrary floats and limits
# --------------------------------------------------------------------------------------------------

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
limit = st.floats(min_value=1e-9, max_value=1e12, allow_nan=False, allow_infinity=False)


@settings(max_examples=400, deadline=None)
@given(
    tau=st.lists(any_float, min_size=3, max_size=3),
    lo=st.lists(limit, min_size=3, max_size=3),
    hi=st.lists(limit, min_size=3, max_size=3),
)
def test_clamp_never_exceeds_the_limits(tau: list[float], lo: list[float], hi: list[float]) -> None:
    sup = SafetySupervisor(SafetyConfig(), KC1, KC2, lo, hi)
    sup.startup_check([True] * 3, [True] * 3)
    out = np.full(3, 123.0)
    res = sup.clamp(np.array(tau), out)
    assert res is out
    for i in range(3):
        assert math.isfinite(out[i])
        assert -lo[i] <= out[i] <= hi[i]
        v = tau[i]
        if math.isnan(v):
            assert out[i] == 0.0
        elif -lo[i] <= v <= hi[i]:
            assert out[i] == v  # inside the limits: untouched
        elif v > hi[i]:
            assert out[i] == hi[i]
        else:
            assert out[i] == -lo[i]


def test_clamp_in_place_and_zero_outside_running() -> None:
    sup = make(start=False)
    tau = np.array([0.5, -0.5, 0.5])
    assert sup.clamp(tau, tau).tolist() == [0.0, 0.0, 0.0]  # starting: nothing goes out
    sup.startup_check([True] * 3, [True] * 3)
    tau[:] = [5.0, -5.0, 0.25]
    sup.clamp(tau, tau)
    assert tau.tolist() == [1.0, -1.0, 0.25] and sup.clamped == 2
    sup.request_stop()
    run(sup, 1)
    tau[:] = 0.7
    assert sup.clamp(tau, tau).tolist() == [0.0, 0.0, 0.0]


# --------------------------------------------------------------------------------------------------
# the state machine
# --------------------------------------------------------------------------------------------------


def test_state_machine_sequence() -> None:
    sup = make(start=False, stop_cycles=5)
    seq = [sup.state]
    assert sup.startup_check([True] * 3, [True] * 3) == []
    seq.append(sup.state)
    assert sup.stopping_cycle() is False  # nothing to stop while running
    assert run(sup, 20) is None
    sup.request_stop()
    assert run(sup, 1) == 0
    seq.append(sup.state)
    assert sup.stopping
    sent = 0
    while sup.stopping_cycle():
        sent += 1
        assert sent <= 100
    seq.append(sup.state)
    assert sent == 5
    assert seq == [STARTING, RUNNING, STOPPING, STOPPED]
    assert not sup.stopping and not sup.running
    assert not sup.check(1.0, ZERO3, [0, 0, 0], False, "", ZERO3, ZERO3)
    assert sup.state == STOPPED
    sup.reset()
    assert sup.state == STARTING and sup.stop_reason is None


def test_check_before_startup_refuses_to_run() -> None:
    sup = make(start=False)
    assert not sup.check(0.0, ZERO3, [0, 0, 0], False, "", ZERO3, ZERO3)
    assert sup.stop_reason == "not_started" and sup.stopping


def test_finish_is_an_orderly_stop() -> None:
    sup = make(stop_cycles=2)
    sup.finish(3.0)
    assert sup.stopping and sup.stop_reason == "completed" and not sup.tripped
    assert [sup.stopping_cycle() for _ in range(3)] == [True, True, False]
    assert sup.state == STOPPED


def test_summary_is_json_ready() -> None:
    sup = make()
    s = sup.summary()
    assert {"state", "stop_reason", "stop_time_s", "stop_latency_ms"} <= set(s)
    assert s["state"] == RUNNING and s["stop_reason"] is None and s["stop_time_s"] is None
    run(sup, 100, last_fb=lambda t, i: min(t, 0.01))
    s = json.loads(json.dumps(sup.summary(), allow_nan=False))
    assert s["stop_reason"] == "stale_feedback"
    assert s["stop_time_s"] == pytest.approx(0.031, abs=TS)
    assert 0.0 <= s["stop_latency_ms"] <= 2.0
    assert set(STOP_REASONS) >= {"stale_feedback", "driver_error", "barrier", "non_finite", "state_limit", "signal"}


# --------------------------------------------------------------------------------------------------
# start-up
# --------------------------------------------------------------------------------------------------


def test_startup_check_names_wheel_and_node() -> None:
    sup = make(start=False, stop_cycles=3)
    problems = sup.startup_check([True, False, True], [True, True, False], ["dsc.kb1[0]: too large"])
    assert len(problems) == 3
    assert "wheel 1 (node 11)" in problems[0] and "no heartbeat or feedback" in problems[0]
    assert "wheel 2 (node 12)" in problems[1] and "expected state" in problems[1]
    assert problems[2] == "config: dsc.kb1[0]: too large"
    assert sup.state == FAULT and sup.stop_reason == "startup"
    assert "wheel 1 (node 11)" in sup.stop_detail
    assert [sup.stopping_cycle() for _ in range(4)] == [True, True, True, False]  # zero torque still goes out
    assert sup.state == FAULT
    assert sup.summary()["state"] == "fault"


def test_startup_check_missing_node_does_not_also_report_its_state() -> None:
    sup = make(start=False)
    problems = sup.startup_check([False, True, True], [False, True, True])
    assert len(problems) == 1 and "wheel 0 (node 10)" in problems[0]


def test_startup_check_wrong_length() -> None:
    sup = make(start=False)
    assert any("expected 3 entries" in p for p in sup.startup_check([True, True], [True, True]))


# --------------------------------------------------------------------------------------------------
# signals
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_real_signal_requests_an_orderly_stop(sig: int) -> None:
    sup = make()
    before = signal.getsignal(sig)
    restore = install_signal_handlers(sup)
    try:
        os.kill(os.getpid(), sig)
        end = time.monotonic() + 2.0
        while not sup.stop_requested and time.monotonic() < end:
            time.sleep(0.001)
    finally:
        restore()
    assert signal.getsignal(sig) == before
    assert sup.stop_requested
    assert run(sup, 5) == 0
    assert sup.stop_reason == "signal" and signal.Signals(sig).name in sup.stop_detail


# --------------------------------------------------------------------------------------------------
# the hot path allocates nothing
# --------------------------------------------------------------------------------------------------


def test_check_and_clamp_do_not_allocate() -> None:
    sup = make()
    age = np.full(3, 0.001)
    err = np.zeros(3, dtype=np.int64)
    x1 = np.array([0.3, 0.4, -0.2])
    x2 = np.array([0.1, -0.1, 0.05])
    tau = np.array([0.5, 2.0, -3.0])
    out = np.zeros(3)
    for k in range(1000):
        assert sup.check(k * TS, age, err, False, "", x1, x2)
        sup.clamp(tau, out)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for k in range(1000, 11000):
            x2[0] = 0.1 + 1e-6 * (k % 7)
            sup.check(k * TS, age, err, False, "", x1, x2)
            sup.clamp(tau, out)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert sup.running
    assert after - before < 1024, f"check/clamp kept {after - before} bytes over 10,000 cycles"


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


def test_safety_config_is_a_declared_section() -> None:
    problems: list[str] = []
    cfg = parse_section(SafetyConfig, {"feedback_timeout_s": 0.05, "stop_cycles": 3}, "safety", problems)
    assert problems == [] and cfg is not None and cfg.feedback_timeout_s == 0.05
    problems = []
    parse_section(SafetyConfig, {"feedback_timout_s": 0.05, "x1_margin": 1.5}, "safety", problems)
    assert any(p.startswith("safety.feedback_timout_s: unknown key") and "feedback_timeout_s" in p for p in problems)
    assert any(p.startswith("safety.x1_margin: must be <= 1") for p in problems)


def test_safety_problems_with_the_control_period() -> None:
    assert safety_problems(SafetyConfig(), 0.001) == []
    p = safety_problems(SafetyConfig(feedback_timeout_s=0.001, stop_cycles=1000), 0.001)
    assert len(p) == 2
    assert p[0].startswith("safety.feedback_timeout_s:") and p[1].startswith("safety.stop_cycles:")


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="kc1"):
        SafetySupervisor(SafetyConfig(), (1.0, 1.0), KC2, TAU, TAU)
    with pytest.raises(ValueError, match="tau_min"):
        SafetySupervisor(SafetyConfig(), KC1, KC2, (1.0, math.nan, 1.0), TAU)
    with pytest.raises(ValueError, match="node_ids"):
        SafetySupervisor(SafetyConfig(), KC1, KC2, TAU, TAU, node_ids=(1, 2))
