"""Safety supervisor: the second line of defence around the controller (issue #4).

The controller promises that states and torques stay in bounds (CONTROL.md §2–3); the supervisor makes sure
the robot never relies on that promise alone. It

* checks, once per control cycle, the conditions under which the loop can no longer control safely: stale
  feedback, a driver error, a controller breach (BLF barrier |z| ≥ kb, or a non-finite value), a state
  constraint |x1| < kc1, |x2| < kc2 about to be crossed, a stop requested by a signal (:meth:`check`);
* clamps every torque sent into [−tau_min, tau_max], whatever the controller computed (:meth:`clamp`): the
  one place the torque limit is enforced (the codecs only keep a command encodable; the saturation inside
  eq. 26 is the law's model of the actuator, needed by its auxiliary system eq. 23);
* runs the safe stop: zero torque to every axis, repeated for ``stop_cycles`` cycles (:meth:`stopping_cycle`);
  SIGINT, SIGTERM and SIGHUP request it (:func:`install_signal_handlers`);
* reports the outcome for metrics.json (:meth:`summary`).

States::

    starting ──startup_check ok──> running ──trigger / signal / finish──> stopping ──stop_cycles──> stopped
        └──────startup_check failed──> fault (zero torque is still sent for stop_cycles cycles)

:meth:`check` and :meth:`clamp` are on the hot path: they allocate nothing that outlives the call, log
nothing and raise nothing. What tripped is recorded as numbers; the text (:attr:`stop_detail`) is built
only when asked for, outside the loop.

This module imports only :mod:`firmware_py.schema` and the leaf :mod:`firmware_py.breach`, so the root config can
hold a ``safety:`` section.
"""

from __future__ import annotations

import math
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from firmware_py import breach
from firmware_py.schema import param

__all__ = [
    "FAULT",
    "RUNNING",
    "STARTING",
    "STOPPED",
    "STOPPING",
    "STOP_REASONS",
    "SafetyConfig",
    "SafetySupervisor",
    "install_signal_handlers",
    "safety_problems",
]


@dataclass(frozen=True)
class SafetyConfig:
    """Safety supervisor: when the loop stops, and how (issue #4)."""

    feedback_timeout_s: float = param(
        0.02, "safe stop when any wheel's last motion feedback is older than this", "s", gt=0, le=10.0
    )
    stop_cycles: int = param(
        5, "control cycles of zero torque sent on a safe stop before the loop ends", "", ge=1, le=10000
    )
    x1_margin: float = param(
        0.98, "safe stop when abs(x1) (now or predicted) reaches this fraction of constraints.kc1", "", gt=0, le=1.0
    )
    x2_margin: float = param(
        0.98, "safe stop when abs(x2) (now or predicted) reaches this fraction of constraints.kc2", "", gt=0, le=1.0
    )
    lookahead_s: float = param(
        0.005,
        "prediction horizon of 'about to be crossed': abs(x + ẋ·lookahead) (ẋ1 = x2; ẋ2 finite differences "
        "low-passed with this time constant); 0 = off",
        "s",
        ge=0,
        le=1.0,
    )
    startup_timeout_s: float = param(
        2.0,
        "at start-up, wait this long for every drive's heartbeat/feedback and expected axis state",
        "s",
        gt=0,
        le=600.0,
    )
    check_heartbeat: bool = param(True, "safe stop when a drive reports an error in its heartbeat (axis_error ≠ 0)")
    max_loop_gap_s: float = param(
        0.1,
        "safe stop when the loop itself was away longer than this in one go (a skipped stretch of periods: the "
        "robot ran on its last command meanwhile); shorter gaps of the loop's own are not counted against the "
        "drives' feedback age",
        "s",
        gt=0,
        le=10.0,
    )


def safety_problems(cfg: SafetyConfig, Ts: float, path: str = "safety") -> list[str]:
    """Cross-field conditions with the control period ``Ts`` [s], for the root config's feasibility check."""
    problems = []
    if cfg.feedback_timeout_s < 2.0 * Ts:
        problems.append(
            f"{path}.feedback_timeout_s: {cfg.feedback_timeout_s:g} s must be at least 2 control periods "
            f"(sim.Ts = {Ts:g} s): feedback arrives once per period"
        )
    if cfg.max_loop_gap_s < Ts:
        problems.append(
            f"{path}.max_loop_gap_s: {cfg.max_loop_gap_s:g} s must be at least one control period (sim.Ts = {Ts:g} s)"
        )
    if cfg.stop_cycles * Ts > 0.5:
        problems.append(
            f"{path}.stop_cycles: {cfg.stop_cycles} cycles × sim.Ts = {cfg.stop_cycles * Ts:g} s exceeds 0.5 s "
            "(a stop on SIGINT/SIGTERM must finish within 1 s)"
        )
    return problems


# --------------------------------------------------------------------------------------------------
# States and stop reasons (stable strings: they go into metrics.json)
# --------------------------------------------------------------------------------------------------

STARTING = "starting"
RUNNING = "running"
STOPPING = "stopping"
STOPPED = "stopped"
FAULT = "fault"

#: stop_reason codes, each with what it means
STOP_REASONS: dict[str, str] = {
    "stale_feedback": "a wheel's motion feedback is older than safety.feedback_timeout_s (or never came), not counting "
    "the loop's own gaps",
    "loop_stall": "the loop itself was away longer than safety.max_loop_gap_s (it skipped that many periods)",
    "driver_error": "a drive reported an error in its heartbeat",
    "barrier": "the controller reached a barrier |z| ≥ kb",
    "non_finite": "a non-finite value in the measured state, the controller or the torque",
    "state_limit": "|x1| or |x2| is about to cross its constraint (margin · kc)",
    "signal": "SIGINT/SIGTERM/SIGHUP (or request_stop) asked for an orderly stop",
    "startup": "a start-up check failed (missing node, wrong axis state, infeasible config)",
    "not_started": "check() was called before a successful startup_check()",
    "completed": "the run reached its end (finish())",
}

#: stops that are not a failure of the run
ORDERLY_REASONS = ("signal", "completed")

#: a controller's breach code → stop reason (every code is one of STOP_REASONS)
_BREACH_REASON = breach.STOP_REASON
assert set(_BREACH_REASON.values()) <= set(STOP_REASONS)

# trip codes (ints on the hot path; the text is made by stop_detail)
_T_NONE, _T_STALE, _T_DRIVER, _T_BREACH, _T_NONFINITE_X1, _T_NONFINITE_X2 = 0, 1, 2, 3, 4, 5
_T_NONFINITE_TAU, _T_X1, _T_X2, _T_REQUEST, _T_NOT_STARTED, _T_STARTUP, _T_FINISH = 6, 7, 8, 9, 10, 11, 12
_T_LOOP_GAP = 13

_AXES = ("x", "y", "θ")
_INF = math.inf


class SafetySupervisor:
    """The loop's state machine and second line of defence.

    Parameters
    ----------
    cfg : SafetyConfig
        Timeouts, margins, stop length.
    kc1, kc2 : sequence of 3 floats
        State constraints |x1| < kc1, |x2| < kc2 (``constraints.kc1``, ``constraints.kc2``).
    tau_min, tau_max : sequence of floats, one per wheel
        Torque limits: −tau_min ≤ τ ≤ tau_max (tau_min is a magnitude, as in ``constraints``).
    node_ids : sequence of int, optional
        The drives' bus addresses in wheel order, for messages ("wheel 2 (node 2)").

    Attributes
    ----------
    state : str
        ``starting``, ``running``, ``stopping``, ``stopped`` or ``fault``.
    stop_reason : str or None
        Stable code (see :data:`STOP_REASONS`) once a stop began.
    stop_time_s : float
        Loop time of the cycle that began the stop (NaN before).
    event_time_s : float
        Time the triggering condition became true (e.g. last feedback + timeout); NaN before.
    clamped : int
        Torque values the clamp had to change (outside the limits or not finite).
    """

    def __init__(
        self,
        cfg: SafetyConfig,
        kc1: Sequence[float],
        kc2: Sequence[float],
        tau_min: Sequence[float],
        tau_max: Sequence[float],
        *,
        node_ids: Sequence[int] | None = None,
    ) -> None:
        if len(kc1) != 3 or len(kc2) != 3:
            raise ValueError(f"kc1 and kc2 must have 3 entries (x, y, θ), got {len(kc1)} and {len(kc2)}")
        if len(tau_min) != len(tau_max) or not tau_min:
            raise ValueError(f"tau_min and tau_max need one entry per wheel, got {len(tau_min)} and {len(tau_max)}")
        for name, vals in (("kc1", kc1), ("kc2", kc2), ("tau_min", tau_min), ("tau_max", tau_max)):
            for v in vals:
                if not (math.isfinite(v) and v > 0.0):
                    raise ValueError(f"{name}: every entry must be a finite number > 0, got {list(vals)}")
        self.n = len(tau_max)
        if node_ids is not None and len(node_ids) != self.n:
            raise ValueError(f"node_ids: expected {self.n} entries (one per wheel), got {len(node_ids)}")
        self.cfg = cfg
        self.node_ids: tuple[int, ...] | None = tuple(node_ids) if node_ids is not None else None
        self.kc1 = tuple(float(v) for v in kc1)
        self.kc2 = tuple(float(v) for v in kc2)
        self.tau_lo = tuple(-float(v) for v in tau_min)
        self.tau_hi = tuple(float(v) for v in tau_max)
        self._lim1 = tuple(cfg.x1_margin * v for v in self.kc1)
        self._lim2 = tuple(cfg.x2_margin * v for v in self.kc2)
        self._timeout = float(cfg.feedback_timeout_s)
        self._lookahead = float(cfg.lookahead_s)
        self._check_hb = bool(cfg.check_heartbeat)
        self._stop_cycles = int(cfg.stop_cycles)
        self._max_gap = float(cfg.max_loop_gap_s)
        self._credit = [0.0] * self.n  # per wheel: the loop's own gaps since that wheel's last feedback [s]
        self._age_prev = [_INF] * self.n
        self._x2_prev = [0.0, 0.0, 0.0]
        self._x2_acc = [0.0, 0.0, 0.0]  # low-passed ẋ2 estimate
        self._t_prev = math.nan
        self.reset()

    # ---- lifecycle -------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to ``starting`` (a new run); keeps the configuration."""
        self.state = STARTING
        self.stop_reason: str | None = None
        self.stop_time_s = math.nan
        self.event_time_s = math.nan
        self._clamped = 0.0  # a float: an int counter would allocate a new object per change above 256
        self.max_loop_gap_s = 0.0
        self.startup_problems: list[str] = []
        self._cycles_sent = 0
        self._request: tuple[str, str] | None = None
        self._bad_tau = False
        self._trip = _T_NONE
        self._trip_index = -1
        self._trip_value = math.nan
        self._trip_limit = math.nan
        self._trip_int = 0
        self._trip_text = ""
        self._t_prev = math.nan
        for i in range(3):
            self._x2_prev[i] = 0.0
            self._x2_acc[i] = 0.0
        self._t_check = math.nan
        for i in range(self.n):
            self._credit[i] = 0.0
            self._age_prev[i] = _INF

    @property
    def clamped(self) -> int:
        """Torque values the clamp had to change (outside the limits or not finite)."""
        return int(self._clamped)

    def startup_check(
        self, nodes_seen: Sequence[bool], axis_ok: Sequence[bool], config_problems: Sequence[str] = ()
    ) -> list[str]:
        """Start-up checks; with no problem the state becomes ``running``, otherwise ``fault``.

        Parameters
        ----------
        nodes_seen : sequence of bool, one per wheel
            The drive was heard on the bus within ``startup_timeout_s`` (heartbeat or feedback).
        axis_ok : sequence of bool, one per wheel
            The drive reports the expected state (ODrive: closed-loop control, no axis error).
        config_problems : sequence of str
            Feasibility problems of the configuration, passed through.

        Returns
        -------
        list of str
            One human-readable line per problem, naming the wheel and node id; empty if all is well.
        """
        problems: list[str] = []
        if self.state != STARTING:
            problems.append(f"startup_check: the supervisor is {self.state}, not starting (call reset() first)")
        if len(nodes_seen) != self.n or len(axis_ok) != self.n:
            problems.append(
                f"startup_check: expected {self.n} entries per list (one per wheel), "
                f"got {len(nodes_seen)} and {len(axis_ok)}"
            )
        timeout = self.cfg.startup_timeout_s
        for i in range(min(self.n, len(nodes_seen))):
            if not nodes_seen[i]:
                problems.append(
                    f"{self._wheel_name(i)}: no heartbeat or feedback within {timeout:g} s "
                    "(powered? CAN wired and terminated? node id and bit rate configured?)"
                )
        for i in range(min(self.n, len(axis_ok))):
            if i < len(nodes_seen) and nodes_seen[i] and not axis_ok[i]:
                problems.append(
                    f"{self._wheel_name(i)}: the drive is not in the expected state for torque control "
                    "(axis state / error in its heartbeat)"
                )
        problems.extend(f"config: {p}" for p in config_problems)
        if problems:
            self.startup_problems = problems
            if self.state == STARTING:
                self.state = FAULT
                self._begin_stop(_T_STARTUP, "startup", math.nan, math.nan)
        else:
            self.state = RUNNING
        return problems

    def startup_result(self, problems: Sequence[str]) -> list[str]:
        """The outcome of a bring-up that already named its problems (one line each, wheel and node id):
        none → ``running``; else ``fault`` (zero torque is still sent for stop_cycles cycles).

        Returns the problems (with one added if the supervisor is not ``starting``)."""
        out = list(problems)
        if self.state != STARTING:
            out.insert(0, f"startup_check: the supervisor is {self.state}, not starting (call reset() first)")
        if out:
            self.startup_problems = out
            if self.state == STARTING:
                self.state = FAULT
                self._begin_stop(_T_STARTUP, "startup", math.nan, math.nan)
        else:
            self.state = RUNNING
        return out

    # ---- the cycle -------------------------------------------------------------------------------

    def check(
        self,
        t: float,
        feedback_age_s: Sequence[float],
        driver_error: Sequence[int],
        controller_breach: int,
        breach_reason: str,
        x1: Sequence[float],
        x2: Sequence[float],
        loop_gap_s: float = 0.0,
    ) -> bool:
        """One cycle's verdict: True = keep running; False = stop (the first trigger starts ``stopping``).

        Parameters
        ----------
        t : float
            Loop time [s] of this cycle (the clock of the feedback ages).
        feedback_age_s : sequence of float, one per wheel
            Time since each wheel's last motion feedback [s]; NaN (never received) counts as stale.
        driver_error : sequence of int, one per wheel
            Error word of each drive's last heartbeat (0 = none).
        controller_breach, breach_reason : int, str
            The controller's ``breach`` code (:mod:`firmware_py.breach`; 0 = none) and ``breach_reason`` (its
            words, for :attr:`stop_detail` only: the stop reason comes from the code).
        x1, x2 : sequences of 3 floats
            Measured (estimated) pose and velocity used by the controller this cycle.
        loop_gap_s : float
            How long the loop itself was away before this cycle beyond one period [s] (skipped periods × Ts;
            0 in lockstep and in a cycle on time).

        Feedback age is judged against the loop's own presence: the drives cannot answer a loop that was not
        there, and a stall of the whole machine stops the drives' emulation too. So the loop's gaps since a
        wheel's last feedback are credited (not counted) in its age: a drive is stale when it stayed silent for
        ``feedback_timeout_s`` of the loop's own running time. The gaps themselves are bounded: one longer than
        ``max_loop_gap_s`` stops the loop (``loop_stall``), and the drives' own watchdogs act on the commands
        they did not get meanwhile.

        Order of the checks (the first that fires is reported): the loop's own gap, stale feedback, driver
        error, controller breach, non-finite state or torque, state constraints, requested stop. Allocates
        nothing with lists (or arrays read element-free, e.g. ``array.array``) as inputs.
        """
        if self.state != RUNNING:
            if self.state == STARTING:
                self._begin_stop(_T_NOT_STARTED, "not_started", t, t)
            return False
        if loop_gap_s > self.max_loop_gap_s:
            self.max_loop_gap_s = loop_gap_s
            if loop_gap_s > self._max_gap:
                self._trip_value = loop_gap_s
                return self._begin_stop(_T_LOOP_GAP, "loop_stall", t, t)
        timeout = self._timeout
        credit, prev = self._credit, self._age_prev
        since = t - self._t_check - 1e-9  # time since the last check (NaN on the first)
        self._t_check = t
        n = self.n
        i = 0
        while i < n:  # (while loops: no iterator objects on the hot path)
            age = feedback_age_s[i]
            if age >= prev[i] + since:  # no feedback since the last check: this gap is the loop's, credit it
                credit[i] += loop_gap_s
            else:  # feedback since (or the first check): the age counts from that frame
                credit[i] = 0.0
            prev[i] = age
            present = age - credit[i]  # the age the drive is answerable for
            if not present <= timeout:  # also NaN: never received
                event = t - present + timeout if math.isfinite(age) else t
                self._trip_index = i
                self._trip_value = age
                self._trip_limit = credit[i]
                return self._begin_stop(_T_STALE, "stale_feedback", t, event)
            i += 1
        if self._check_hb:
            i = 0
            while i < n:
                code = driver_error[i]
                if code != 0:
                    self._trip_index = i
                    self._trip_int = int(code)
                    return self._begin_stop(_T_DRIVER, "driver_error", t, t)
                i += 1
        if controller_breach:
            self._trip_text = breach_reason
            return self._begin_stop(_T_BREACH, _BREACH_REASON.get(controller_breach, "non_finite"), t, t)
        isfinite = math.isfinite
        i = 0
        while i < 3:
            if not isfinite(x1[i]):
                self._trip_index = i
                return self._begin_stop(_T_NONFINITE_X1, "non_finite", t, t)
            if not isfinite(x2[i]):
                self._trip_index = i
                return self._begin_stop(_T_NONFINITE_X2, "non_finite", t, t)
            i += 1
        if self._bad_tau:
            return self._begin_stop(_T_NONFINITE_TAU, "non_finite", t, t)
        # constraints: |x| and the prediction |x + ẋ·L| against margin · kc
        L = self._lookahead
        dt = t - self._t_prev  # NaN on the first cycle
        # ẋ2: finite differences low-passed with time constant L, so that a one-cycle jump of x2 (an estimator
        # correction after lost frames) moves the prediction by about the jump, not by L/dt times it
        if dt > 0.0:
            inv_dt = 1.0 / dt
            beta = dt / (dt + L)
        else:
            inv_dt = beta = 0.0
        lim1, lim2, prev, acc = self._lim1, self._lim2, self._x2_prev, self._x2_acc
        i = 0
        while i < 3:
            p, v = x1[i], x2[i]
            q = p + v * L  # ẋ1 = x2
            a = abs(p) if abs(p) >= abs(q) else abs(q)
            if a >= lim1[i]:
                self._trip_index = i
                self._trip_value = a
                self._trip_limit = lim1[i]
                return self._begin_stop(_T_X1, "state_limit", t, t)
            acc[i] += beta * ((v - prev[i]) * inv_dt - acc[i])
            w = v + acc[i] * L
            b = abs(v) if abs(v) >= abs(w) else abs(w)
            if b >= lim2[i]:
                self._trip_index = i
                self._trip_value = b
                self._trip_limit = lim2[i]
                return self._begin_stop(_T_X2, "state_limit", t, t)
            i += 1
        prev[0], prev[1], prev[2] = x2[0], x2[1], x2[2]
        self._t_prev = t
        req = self._request
        if req is not None:
            self._trip_text = req[1]
            return self._begin_stop(_T_REQUEST, req[0], t, t)
        return True

    def clamp(self, tau_in: Sequence[float], tau_out: Any) -> Any:
        """Write ``tau_in`` clamped into [−tau_min, tau_max] per wheel into ``tau_out`` and return it.

        NaN becomes 0, ±Inf the limit on its side; a non-finite value also makes the next :meth:`check`
        stop with ``non_finite``. ``tau_out`` may be ``tau_in`` (in place). Outside ``running`` (stopping,
        stopped, fault, starting) every output is 0.
        """
        lo, hi = self.tau_lo, self.tau_hi
        n = self.n
        i = 0
        if self.state != RUNNING:
            while i < n:
                tau_out[i] = 0.0
                i += 1
            return tau_out
        while i < n:
            v = tau_in[i]
            if v > hi[i]:  # +Inf too
                tau_out[i] = hi[i]
                self._clamped += 1.0
                if v == _INF:
                    self._bad_tau = True
            elif v < lo[i]:  # −Inf too
                tau_out[i] = lo[i]
                self._clamped += 1.0
                if v == -_INF:
                    self._bad_tau = True
            elif v == v:
                tau_out[i] = v
            else:  # NaN
                tau_out[i] = 0.0
                self._clamped += 1.0
                self._bad_tau = True
            i += 1
        return tau_out

    # ---- stopping --------------------------------------------------------------------------------

    def request_stop(self, reason: str = "signal", detail: str = "") -> None:
        """Ask for an orderly stop at the next :meth:`check` (async-signal-safe: one attribute store)."""
        self._request = (reason, detail)

    def finish(self, t: float) -> None:
        """The run reached its end: ``running`` → ``stopping`` with reason ``completed``."""
        if self.state == RUNNING:
            self._begin_stop(_T_FINISH, "completed", t, t)

    def stopping_cycle(self) -> bool:
        """Call once per cycle while stopping: True = send zero torque (again) this cycle.

        Returns True ``stop_cycles`` times, then False; the state then goes ``stopping`` → ``stopped``
        (``fault`` stays ``fault``). False at once in ``starting`` and ``running``.
        """
        if self.state != STOPPING and self.state != FAULT:
            return False
        if self._cycles_sent < self._stop_cycles:
            self._cycles_sent += 1
            return True
        if self.state == STOPPING:
            self.state = STOPPED
        return False

    @property
    def running(self) -> bool:
        return self.state == RUNNING

    @property
    def stopping(self) -> bool:
        """A safe stop is in progress: send zero torque and call :meth:`stopping_cycle` each cycle."""
        return self.state == STOPPING

    @property
    def request_text(self) -> str:
        """The pending request in words (``"SIGTERM"``), "" if none."""
        req = self._request
        return "" if req is None else (req[1] or req[0])

    @property
    def stop_requested(self) -> bool:
        """A stop was requested (signal) and not yet acted on (e.g. poll it while waiting at start-up)."""
        return self._request is not None

    @property
    def tripped(self) -> bool:
        """A stop for a safety reason (not a signal, not the end of the run)."""
        return self.stop_reason is not None and self.stop_reason not in ORDERLY_REASONS

    @property
    def stop_latency_ms(self) -> float:
        """Time from the triggering condition becoming true to the cycle that began the stop [ms]."""
        return (self.stop_time_s - self.event_time_s) * 1e3

    @property
    def stop_detail(self) -> str:
        """What tripped, in words (built on demand, never on the hot path)."""
        k, i = self._trip, self._trip_index
        if k == _T_NONE:
            return ""
        if k == _T_STALE:
            age, own = self._trip_value, self._trip_limit
            if math.isfinite(age):
                ours = f"; {own * 1e3:.1f} ms of it the loop's own gaps, not counted" if own > 0.0 else ""
                return (
                    f"{self._wheel_name(i)}: no motion feedback for {age * 1e3:.1f} ms "
                    f"(timeout {self._timeout * 1e3:g} ms{ours})"
                )
            return f"{self._wheel_name(i)}: no motion feedback received"
        if k == _T_LOOP_GAP:
            return (
                f"the loop was away {self._trip_value * 1e3:.1f} ms in one go (longer than safety.max_loop_gap_s = "
                f"{self._max_gap * 1e3:g} ms): the machine or the process stalled"
            )
        if k == _T_DRIVER:
            return f"{self._wheel_name(i)}: the drive reports error 0x{self._trip_int:x}"
        if k == _T_BREACH:
            return f"controller: {self._trip_text}"
        if k == _T_NONFINITE_X1:
            return f"measured x1[{i}] ({_AXES[i]}) is not finite"
        if k == _T_NONFINITE_X2:
            return f"measured x2[{i}] ({_AXES[i]}) is not finite"
        if k == _T_NONFINITE_TAU:
            return "a torque sent was not finite (clamped; controller output NaN/Inf)"
        if k == _T_X1:
            return (
                f"|x1[{i}]| ({_AXES[i]}) reaches {self._trip_value:.4g} ≥ {self.cfg.x1_margin:g} · kc1 = "
                f"{self._trip_limit:.4g} (now or within {self._lookahead * 1e3:g} ms)"
            )
        if k == _T_X2:
            return (
                f"|x2[{i}]| ({_AXES[i]}) reaches {self._trip_value:.4g} ≥ {self.cfg.x2_margin:g} · kc2 = "
                f"{self._trip_limit:.4g} (now or within {self._lookahead * 1e3:g} ms)"
            )
        if k == _T_REQUEST:
            return f"stop requested ({self._trip_text})" if self._trip_text else "stop requested"
        if k == _T_NOT_STARTED:
            return "check() before a successful startup_check()"
        if k == _T_STARTUP:
            return "; ".join(self.startup_problems)
        if k == _T_FINISH:
            return "end of run"
        return ""

    def summary(self) -> dict[str, Any]:
        """The ``safety`` block of metrics.json (NaN as null)."""

        def num(v: float, nd: int) -> float | None:
            return round(v, nd) if math.isfinite(v) else None

        return {
            "state": self.state,
            "stop_reason": self.stop_reason,
            "stop_time_s": num(self.stop_time_s, 6),
            "stop_latency_ms": num(self.stop_latency_ms, 3),
            "stop_detail": self.stop_detail,
            "event_time_s": num(self.event_time_s, 6),
            "clamped": self.clamped,
            "max_loop_gap_ms": round(self.max_loop_gap_s * 1e3, 3),
        }

    # ---- internals -------------------------------------------------------------------------------

    def _begin_stop(self, trip: int, reason: str, t: float, event: float) -> bool:
        """Latch the first trigger; always returns False (the value :meth:`check` returns)."""
        if self.stop_reason is None:
            self._trip = trip
            self.stop_reason = reason
            self.stop_time_s = t
            self.event_time_s = event
            self._cycles_sent = 0
            if self.state != FAULT:
                self.state = STOPPING
        return False

    def _wheel_name(self, i: int) -> str:
        if self.node_ids is None:
            return f"wheel {i}"
        return f"wheel {i} (node {self.node_ids[i]})"


def install_signal_handlers(
    supervisor: SafetySupervisor, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
) -> Callable[[], None]:
    """Make SIGINT/SIGTERM/SIGHUP request an orderly stop of ``supervisor``; returns a function restoring the
    old handlers. SIGHUP is what a dropped SSH session sends: it ends in the same safe stop as SIGTERM.

    The handler only stores the request; the loop's next :meth:`SafetySupervisor.check` begins the stop
    (zero torque, then the loop ends, the bus is shut down and telemetry written). A signal the process was
    started with ignored stays ignored (``nohup omr run``: the user asked to outlive the session; ``omr run &``
    in a script: SIGINT ignored), as the rest of ``omr`` does. Call from the main thread (Python's rule for
    ``signal.signal``; ValueError otherwise).
    """
    names = {int(s): signal.Signals(s).name for s in signals}
    previous: list[tuple[int, Any]] = []

    def handler(signum: int, _frame: object) -> None:
        supervisor.request_stop("signal", names.get(signum, "signal"))

    try:
        for s in signals:
            if signal.getsignal(s) is signal.SIG_IGN:
                continue
            previous.append((s, signal.signal(s, handler)))
    except BaseException:
        for s, old in reversed(previous):
            signal.signal(s, old)
        raise

    def restore() -> None:
        for s, old in reversed(previous):
            signal.signal(s, old if old is not None else signal.SIG_DFL)
        previous.clear()

    return restore
