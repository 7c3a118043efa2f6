"""Bring the drives from power-on to accepting torque commands, step by step, naming what fails.

A protocol declares its bring-up as a list of :class:`~drivers.protocol.Step` (``bring_up_steps()``: ODrive
clears errors, sets torque control, requests closed loop and confirms it in the heartbeat; DJI waits for every
ESC's feedback id). :class:`BringUp` runs them on a :class:`~drivers.motor_group.MotorGroup`:

* from its first period to the loop's first cycle it sends every drive a zero torque each control period,
  so that a drive's command watchdog never starves between the bring-up and the loop;
* each step first reads every frame already queued (a backlog from before the step answers nothing), sends
  its frames, then waits, period by period, until every wheel reports what the step asks (a frame received
  *after* the request); frames are resent to the wheels still pending every ``retry_s``;
* a step that does not complete within its timeout ends the bring-up with one problem per pending wheel,
  naming the wheel, its node id, what it reports and what to check; frames from node ids no wheel is
  configured for are mentioned (a wrong node id is the usual mistake);
* :attr:`BringUpResult.armed` tells the caller whether the stop sequence is owed (a frame that may enable a
  power stage was sent), whatever happened afterwards.

How a period passes is the caller's choice (:class:`Wait`): on the wall clock (:class:`RealtimeWait`, the
robot and realtime HIL), or one exchange with a lockstep plant (:class:`LockstepWait`, or a hook of the
caller's that runs an in-process plant).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import can
import numpy as np

from drivers.motor_group import MotorGroup
from drivers.protocol import REJECT_NODE, Since, Step


class StartupError(Exception):
    """The drives could not be brought up (exit 1): one line per problem, each naming the wheel and node id."""

    def __init__(self, problems: list[str], step: str = "") -> None:
        self.problems = list(problems)
        self.step = step
        super().__init__("; ".join(self.problems))


class Wait(Protocol):
    """One control period of the bring-up: let it pass and read the frames that arrive into the group.

    A wait may also have a ``finish()`` method, which the runtime calls between a successful bring-up and the
    loop's first cycle (e.g. to run a simulated clock up to the loop's start)."""

    #: True: the drives' clock is simulated (lockstep), one period per :meth:`wait`; False: the wall clock
    simulated: bool

    def wait(self) -> None: ...


class RealtimeWait:
    """A period on the wall clock: read frames until the next boundary of a fixed grid (no drift, no burst)."""

    simulated = False

    def __init__(self, group: MotorGroup, period_s: float) -> None:
        self.group = group
        self.period_s = float(period_s)
        self._next: float | None = None

    def wait(self) -> None:
        now = time.monotonic()
        if self._next is None:
            self._next = now + self.period_s
        poll = self.group.poll
        while True:
            left = self._next - time.monotonic()
            if left <= 0.0:
                break
            poll(min(left, 0.002))
        self._next += self.period_s
        now = time.monotonic()
        if self._next <= now:  # more than a period late (a stall): restart the grid, do not burst
            self._next = now + self.period_s


class LockstepWait:
    """A period of a lockstep plant in another process: it answers each cycle's commands with one feedback
    per wheel (and its heartbeats when due); wait for them, at most ``timeout_s``.

    The plant completes a cycle whenever it has received a cycle's worth of torque-command frames (whoever sent
    them: the bring-up's steps send some of their own) and announces its power-on with one unsolicited feedback
    per wheel. Only when this side counts both can every read be paired with the command it answers: call
    :meth:`power_on` before the bring-up sends anything. A wait that timed out (an answer later than
    ``timeout_s``) and a step's own torque frames leave answers in flight, which do no harm during the bring-up;
    :meth:`finish` — between the bring-up and the loop's first cycle — reads until none is outstanding, so that
    the loop's cycle k reads the answer to its cycle k − 1 and not a bring-up answer still in flight. Without
    :meth:`power_on` nothing is counted (a frame sent before the plant's socket was open is lost; one queued
    before it served is answered after its power-on feedback: no count could tell them apart).
    """

    simulated = True

    def __init__(self, group: MotorGroup, timeout_s: float, settle_s: float = 5.0) -> None:
        self.group = group
        self.timeout_s = float(timeout_s)
        #: longest wait of :meth:`finish` for the outstanding answers (``omr plant`` moves its drives' clock on by
        #: itself after 5 s without commands: beyond that no count pairs any more)
        self.settle_s = float(settle_s)
        self._per_cycle = max(1, len(group.protocol.cycle_frames()[0]))  # torque-command frames per cycle
        self._base: tuple[int, np.ndarray] | None = None  # (command frames, motion counts) at the power-on

    def power_on(self, timeout_s: float, abort: Callable[[], str] | None = None) -> bool:
        """Listen, sending nothing, until every wheel has sent motion feedback (the plant's power-on
        announcement: it serves from then on, so every frame sent later is answered); then count from there.

        False when ``timeout_s`` passed first, or ``abort`` returned a reason (it may also raise).
        """
        group = self.group
        fb = group.feedback
        before = fb.motion_count.copy()
        end = time.monotonic() + timeout_s
        while not bool((fb.motion_count > before).all()):
            if abort is not None and abort():
                return False
            left = end - time.monotonic()
            if left <= 0.0:
                return False
            group.poll(min(left, 0.05))
        self._base = (group.command_frames, fb.motion_count.copy())
        return True

    def outstanding(self) -> int:
        """Cycles commanded since :meth:`power_on` that the plant has not answered yet (0 when not counting)."""
        if self._base is None:
            return 0
        frames, motion = self._base
        cycles = (self.group.command_frames - frames) // self._per_cycle
        return int(cycles - (self.group.feedback.motion_count - motion).min())

    def wait(self) -> None:
        self.group.collect(time.monotonic() + self.timeout_s)

    def finish(self) -> None:
        """Before the loop's first cycle: read the answers still in flight (see the class), at most ``settle_s``."""
        deadline = time.monotonic() + self.settle_s
        poll = self.group.poll
        while self.outstanding() > 0:
            left = deadline - time.monotonic()
            if left <= 0.0:
                return
            poll(left)


@dataclass
class BringUpResult:
    """What the bring-up did."""

    #: every step completed for every wheel
    ok: bool
    #: a frame that may enable a power stage was sent: the stop sequence is owed
    armed: bool
    #: the step that failed ("" when ok)
    step: str = ""
    #: one line per wheel at fault: wheel, node id, what it reports, what to check
    problems: list[str] = field(default_factory=list)
    #: why the bring-up was abandoned before its end (a stop requested by a signal), "" otherwise
    aborted: str = ""
    #: the steps completed, in order
    completed: list[str] = field(default_factory=list)
    #: wall time taken [s]
    duration_s: float = 0.0


class BringUp:
    """Run the protocol's bring-up steps on ``group``.

    Parameters
    ----------
    group : MotorGroup
        The drives (protocol configured).
    wait : Wait
        How a control period passes (and frames are read).
    period_s : float
        The control period [s]: the zero-torque feed rate, and the length of a simulated period.
    timeout_s : float
        Longest wait of a step on the drives' clock [s] (a state change, a cleared error).
    presence_timeout_s : float, optional
        Longest wait of a wall-clock step (drives appearing on the bus) [s]; default ``timeout_s``.
    abort : callable () -> str, optional
        Polled every period: a non-empty string abandons the bring-up with that reason (e.g. a stop requested
        by a signal). It may also raise (e.g. a plant process that died): the exception propagates, and
        :attr:`armed` still tells whether the stop sequence is owed.
    """

    def __init__(
        self,
        group: MotorGroup,
        wait: Wait,
        period_s: float,
        timeout_s: float,
        presence_timeout_s: float | None = None,
        abort: Callable[[], str] | None = None,
    ) -> None:
        self.group = group
        self.waiter = wait
        self.period_s = float(period_s)
        self.timeout_s = float(timeout_s)
        self.presence_timeout_s = float(presence_timeout_s if presence_timeout_s is not None else timeout_s)
        self.abort = abort
        #: set as soon as a frame that may enable a power stage is sent (read it after an exception too)
        self.armed = False
        self.foreign_nodes: set[int] = set()

    # ---- the run -----------------------------------------------------------------------------------

    def run(self) -> BringUpResult:
        group = self.group
        protocol = group.protocol
        fb = group.feedback
        n = group.n_wheels
        zeros = (0.0,) * n
        w_start = time.monotonic()
        k = 0
        completed: list[str] = []
        group.on_reject = self._note_reject
        try:
            for step in protocol.bring_up_steps():
                self._drain()  # frames queued before the step (a backlog) must not count as answers to it
                since = Since(fb)
                pending = list(range(n))
                k_step, w_step = k, time.monotonic()
                self._send_step(step, pending)
                k_sent = k
                while True:
                    if protocol.commands_arm:
                        self.armed = True
                    group.send_torques(zeros)  # feeds every drive's watchdog
                    self.waiter.wait()
                    k += 1
                    reason = self.abort() if self.abort is not None else ""
                    if reason:
                        return BringUpResult(False, self.armed, step.name, aborted=reason, completed=completed,
                                             duration_s=time.monotonic() - w_start)
                    pending = [i for i in pending if not step.done(fb, i, since)]
                    if not pending:
                        break
                    if step.wall_clock or not self.waiter.simulated:
                        waited = time.monotonic() - w_step
                    else:
                        waited = (k - k_step) * self.period_s
                    limit = self.presence_timeout_s if step.wall_clock else self.timeout_s
                    if waited >= limit:
                        return BringUpResult(False, self.armed, step.name, self._problems(step, pending, since, waited),
                                             completed=completed, duration_s=time.monotonic() - w_start)
                    if step.frames is not None and (k - k_sent) * self.period_s >= step.retry_s:
                        self._send_step(step, pending)
                        k_sent = k
                completed.append(step.name)
        finally:
            group.on_reject = None
        return BringUpResult(True, self.armed, completed=completed, duration_s=time.monotonic() - w_start)

    # ---- helpers -----------------------------------------------------------------------------------

    def _send_step(self, step: Step, wheels: Sequence[int]) -> None:
        if step.frames is None:
            return
        if step.arms:
            self.armed = True  # before the frame goes out: an exception while sending still owes the stop
        sent: set[tuple[int, bytes]] = set()
        for i in wheels:
            for msg in step.frames(i):
                key = (msg.arbitration_id, bytes(msg.data))
                if key not in sent:  # one frame may serve several wheels (a DJI command frame)
                    sent.add(key)
                    self.group.send_reliably(msg)

    def _drain(self, limit: int = 100_000) -> None:
        """Decode every frame already received (the state they report is known; they answer no request)."""
        poll = self.group.poll
        for _ in range(limit):
            if poll(0.0) is None:
                break

    def _note_reject(self, msg: can.Message, code: int) -> None:
        if code == REJECT_NODE:
            node = self.group.protocol.node_of(msg)
            if node is not None:
                self.foreign_nodes.add(node)

    def _problems(self, step: Step, pending: Sequence[int], since: Since, waited: float) -> list[str]:
        fb = self.group.feedback
        ids = [w.node_id for w in self.group.wheels]
        out = [f"wheel {i} (node {ids[i]}): {step.problem(fb, i, since)} "
               f"[bring-up step '{step.name}', {waited:.3g} s]" for i in pending]
        if self.foreign_nodes:
            heard = ", ".join(str(x) for x in sorted(self.foreign_nodes))
            out.append(f"frames from node id(s) {heard} are on the bus, which no wheel is configured for "
                       f"(configured: {', '.join(str(x) for x in ids)}): is a node id in the config wrong?")
        return out
