"""Issue 10, "the drives are never left armed", on the virtual bus: stage by stage, fail or signal, read the log.

Each case runs the robot's runtime (``firmware_py.runtime.Runtime``, here inside ``omr hil``'s in-process
lockstep plant: the same bring-up, loop, supervisor and stop sequence as ``omr run``) and makes it fail or
get signalled at one stage:

=================  ============================================================================================
bring-up           an exception once the axes are armed; SIGTERM once armed; a node in error (Clear_Errors does
                   not clear it: nothing is armed); a node that refuses closed loop (the others are armed)
first cycle        the controller raises on its first step
mid-run            the controller raises at step 300; SIGTERM / SIGHUP / SIGINT at step 300
writing results    writing trace.csv raises; SIGTERM while it is written
=================  ============================================================================================

Then the CAN log (can.blf, written by its own bus, closed on every exit path) must show, for every axis that
was armed: its last torque command zero, then Set_Axis_State IDLE (ODrive); the last current command zero
(DJI). The loop of the reference run drives the robot (non-zero torques), so the check is not vacuous. The
same stages on vcan, across processes: tests/test_vcan_robot.py.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import can
import pytest
import stopcheck

import hil.runner as runner
from drivers.bringup import StartupError
from firmware_py.config import load_config
from firmware_py.controllers.dsc import BLFDSC
from hil.plant_sim import LockstepBringUp, PlantSimulator
from hil.runner import HILOptions, run_hil

DURATION = 0.6  # s of loop time (600 cycles at 1 kHz): the mid-run failures land at cycle 300
NODES = {"odrive": (0, 1, 2), "dji": (1, 2, 3)}


class InjectedError(RuntimeError):
    """The failure a case injects."""


def _log(out: Path) -> list[can.Message]:
    return list(can.LogReader(str(out / "blf-dsc" / "can.blf")))


def _run(tmp_path: Path, protocol: str) -> tuple[object, Path]:
    """run_hil, returning (its result or the exception it raised, the output folder)."""
    out = tmp_path / protocol
    try:
        result: object = run_hil(load_config(), HILOptions(protocol=protocol, bus="virtual", clock="lockstep",
                                                           duration=DURATION, out=out, figures=False))
    except Exception as e:  # the cases that raise: the exception goes on after the stop sequence
        result = e
    return result, out


def _when_armed(monkeypatch: pytest.MonkeyPatch, action) -> None:
    """Run ``action()`` in the bring-up's first period after every axis is armed (ODrive: in closed loop; DJI:
    commanded, i.e. at once)."""
    wait = LockstepBringUp.wait
    done = {"fired": False}

    def hooked(self: LockstepBringUp) -> None:
        wait(self)
        em = self.plant.emulator
        armed = getattr(em, "axis_state", [8, 8, 8]) == [8, 8, 8]
        if armed and not done["fired"]:
            done["fired"] = True
            action()

    monkeypatch.setattr(LockstepBringUp, "wait", hooked)


def _at_step(monkeypatch: pytest.MonkeyPatch, k: int, action) -> None:
    step = BLFDSC.step
    count = {"n": 0}

    def hooked(self: BLFDSC, t, x1, x2, dt=None):
        count["n"] += 1
        if count["n"] == k:
            action()
        return step(self, t, x1, x2, dt)

    monkeypatch.setattr(BLFDSC, "step", hooked)


def _kill(sig: int):
    return lambda: os.kill(os.getpid(), sig)


def _raise():
    raise InjectedError("injected")


def _node_in_error(monkeypatch: pytest.MonkeyPatch) -> None:
    init = PlantSimulator.__init__

    def hooked(self: PlantSimulator, *a, **kw) -> None:
        init(self, *a, **kw)
        if self.emulator.name == "odrive":
            self.emulator.inject_error(1, 0x100, persistent=True)  # ENCODER_FAILED, its cause stays
        else:  # a C620 has no error frame: the ESC is missing instead (its feedback never comes)
            self.emulator.frame_hook = lambda msg, now: [] if msg.arbitration_id == 0x202 else [(now, msg)]

    monkeypatch.setattr(PlantSimulator, "__init__", hooked)


def _node_refuses_closed_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """ODrive node 2 drops back to IDLE with INVALID_STATE whenever it enters closed loop (an uncalibrated
    motor does), after nodes 0 and 1 entered it; DJI has no state: its ESC 3 goes silent instead."""
    wait = LockstepBringUp.wait

    def hooked(self: LockstepBringUp) -> None:
        em = self.plant.emulator
        if em.name == "odrive" and em.axis_state[2] == 8:
            em.axis_state[2] = 1
            em.axis_error[2] |= 0x1
        elif em.name == "dji":
            em.frame_hook = lambda msg, now: [] if msg.arbitration_id == 0x203 else [(now, msg)]
        wait(self)

    monkeypatch.setattr(LockstepBringUp, "wait", hooked)


STAGES = {
    "bring-up: exception once armed": lambda mp: _when_armed(mp, _raise),
    "bring-up: SIGTERM once armed": lambda mp: _when_armed(mp, _kill(signal.SIGTERM)),
    "bring-up: a node in error": _node_in_error,
    "bring-up: a node refuses closed loop": _node_refuses_closed_loop,
    "first cycle: exception": lambda mp: _at_step(mp, 1, _raise),
    "mid-run: exception": lambda mp: _at_step(mp, 300, _raise),
    "mid-run: SIGTERM": lambda mp: _at_step(mp, 300, _kill(signal.SIGTERM)),
    "mid-run: SIGHUP": lambda mp: _at_step(mp, 300, _kill(signal.SIGHUP)),
    "mid-run: SIGINT": lambda mp: _at_step(mp, 300, _kill(signal.SIGINT)),
    "writing results: exception": lambda mp: mp.setattr(runner, "write_trace", lambda *a: _raise()),
    "writing results: SIGTERM": lambda mp: mp.setattr(
        runner, "write_trace", lambda *a, _w=runner.write_trace: (_kill(signal.SIGTERM)(), _w(*a))),
}

#: what each stage ends in: the exception raised, or the exit code and stop reason returned
EXPECTED = {
    "bring-up: exception once armed": InjectedError,
    "bring-up: SIGTERM once armed": StartupError,
    "bring-up: a node in error": StartupError,
    "bring-up: a node refuses closed loop": StartupError,
    "first cycle: exception": InjectedError,
    "mid-run: exception": InjectedError,
    "mid-run: SIGTERM": (1, "signal"),
    "mid-run: SIGHUP": (1, "signal"),
    "mid-run: SIGINT": (1, "signal"),
    "writing results: exception": InjectedError,
    "writing results: SIGTERM": (0, "completed"),  # the run had completed; the signal only sets a spent flag
}


@pytest.fixture
def signals_as_from_a_terminal():
    """The dispositions a command started from a terminal has (the test runner may run in the background, where
    SIGINT is ignored, and the runtime respects an ignored signal); a stray signal cannot end the runner."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for s in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, lambda *_: None)
    yield
    for s, h in saved.items():
        signal.signal(s, h)


@pytest.mark.parametrize("protocol", ["odrive", "dji"])
@pytest.mark.parametrize("stage", list(STAGES))
def test_every_armed_axis_ends_at_zero_torque_then_idle(tmp_path, monkeypatch, signals_as_from_a_terminal,
                                                        protocol: str, stage: str) -> None:
    STAGES[stage](monkeypatch)
    result, out = _run(tmp_path, protocol)
    want = EXPECTED[stage]
    if isinstance(want, tuple):
        assert not isinstance(result, Exception), result
        m, rc = result
        assert (rc, m["safety"]["stop_reason"]) == want, m["safety"]
        if stage.startswith("mid-run"):
            assert want[1] == "signal" and m["steps"] < round(DURATION / 1e-3)
        assert (out / "blf-dsc" / "metrics.json").is_file() and (out / "blf-dsc" / "trace.csv").is_file()
    else:
        assert isinstance(result, want), result
        if isinstance(result, StartupError):
            text = "; ".join(result.problems)
            wheel = "wheel 2 (node" if "refuses" in stage else "wheel 1 (node"
            assert ("interrupted (SIGTERM)" in text) if "SIGTERM" in stage else (wheel in text), text
    msgs = _log(out)
    verdict = stopcheck.left_safe(msgs, protocol, NODES[protocol])
    if stage == "bring-up: a node in error" and protocol == "odrive":
        # Clear_Errors fails for wheel 1: the bring-up stops before any closed-loop request, nothing was armed
        assert verdict == {}, verdict
        assert not any(m.arbitration_id & 0x1F == 0x007 for m in msgs)
    elif stage == "bring-up: a node refuses closed loop" and protocol == "odrive":
        # nodes 0 and 1 entered closed loop (node 2 kept dropping out of it): all three get the stop sequence
        assert verdict == {0: "ok", 1: "ok", 2: "ok"}, verdict
    else:
        assert verdict == dict.fromkeys(NODES[protocol], "ok"), verdict
    if not stage.startswith(("bring-up", "first cycle")):
        assert stopcheck.nonzero_torque_sent(msgs, protocol)  # it was driving: the zeros are the stop's


def test_the_check_can_fail() -> None:
    """A log whose last torque is not zero, or with no IDLE after it, is caught."""
    from drivers import odrive as od

    def m(node: int, cmd: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=node << 5 | cmd, is_extended_id=False, data=data)

    armed = m(0, od.SET_AXIS_STATE, od.encode_set_axis_state(8))
    idle = m(0, od.SET_AXIS_STATE, od.encode_set_axis_state(1))
    t = lambda v: m(0, od.SET_INPUT_TORQUE, od.encode_input_torque(v))  # noqa: E731
    assert stopcheck.odrive_axes_left_safe([armed, t(0.5)], [0]) == {0: "last torque command 0.5 N·m, not zero"}
    assert "no Set_Axis_State IDLE" in stopcheck.odrive_axes_left_safe([armed, t(0.5), t(0.0)], [0])[0]
    assert stopcheck.odrive_axes_left_safe([armed, t(0.5), t(0.0), idle], [0]) == {0: "ok"}
    assert stopcheck.odrive_axes_left_safe([t(0.5)], [0]) == {}  # never armed: nothing owed


def test_signal_handlers_cover_sighup_and_keep_an_ignored_signal_ignored() -> None:
    """SIGHUP (a dropped SSH session) requests the same safe stop as SIGTERM; a signal the process was started
    with ignored (``nohup omr run``) stays ignored, as everywhere in omr."""
    from firmware_py.runtime import STOP_SIGNALS
    from firmware_py.safety import SafetySupervisor, install_signal_handlers

    cfg = load_config()
    c = cfg.constraints
    sup = SafetySupervisor(cfg.safety, c.kc1, c.kc2, c.tau_min, c.tau_max)
    assert signal.SIGHUP in STOP_SIGNALS
    saved = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, lambda *_: None)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        restore = install_signal_handlers(sup, STOP_SIGNALS)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        os.kill(os.getpid(), signal.SIGTERM)
        assert sup.stop_requested and sup.request_text == "SIGTERM"
        restore()
        signal.signal(signal.SIGHUP, lambda *_: None)
        sup2 = SafetySupervisor(cfg.safety, c.kc1, c.kc2, c.tau_min, c.tau_max)
        restore = install_signal_handlers(sup2, STOP_SIGNALS)
        os.kill(os.getpid(), signal.SIGHUP)
        assert sup2.request_text == "SIGHUP"
        restore()
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


def test_the_issue_reproduction_an_allocation_failure_arms_nothing(tmp_path, monkeypatch) -> None:
    """Issue 10's reproduction: ``loop.telemetry_rows: 9007199254740992`` made the loop's constructor raise after
    the axes were put in CLOSED_LOOP_CONTROL. check-config now refuses it (firmware_py.resources); and were an
    allocation to fail anyway, the runtime builds the loop (every allocation of the run) before the first frame
    that may arm a drive: nothing is sent at all."""
    from firmware_py import telemetry

    def no_memory(self, columns, rows):  # what np.zeros((9007199254740992, n)) raises
        raise MemoryError(f"cannot allocate {rows} rows")

    monkeypatch.setattr(telemetry.TelemetryRing, "__init__", no_memory)
    result, out = _run(tmp_path, "odrive")
    assert isinstance(result, MemoryError), result
    msgs = _log(out)
    assert not any(m.arbitration_id & 0x1F in (0x007, 0x00E, 0x018) for m in msgs), msgs[:5]  # no command at all


def test_an_infeasible_config_is_refused_before_anything_is_sent(tmp_path) -> None:
    """A config changed after loading (never through parse_config's checks) is checked again by the runtime
    (CONTROL.md §3): kb1 = 0.9 > kc1 − A0 = 0.5 is a StartupError naming the key, and nothing goes out."""
    from dataclasses import replace

    cfg = load_config()
    bad = replace(cfg, dsc=replace(cfg.dsc, kb1=(0.9, 0.5, 0.5)))
    out = tmp_path / "o"
    with pytest.raises(StartupError, match=r"config: dsc\.kb1\[0\]: 0\.9 must be ≤ kc1 − A0 = 0\.5"):
        run_hil(bad, HILOptions(bus="virtual", clock="lockstep", duration=0.2, out=out, figures=False))
    assert not any(m.arbitration_id & 0x1F in (0x007, 0x00E, 0x018) for m in _log(out))
