"""Which wheel readings a realtime cycle fuses, and where each angle is carried to: one rule, loop and replay.

Realtime, each feedback frame was sampled when the drive sent it, not at the cycle's wake-up. Every fresh angle
is carried forward by its own age (φ + ω·age) to the moment the cycle estimates: a 1 ms phase slip at 2 rad/s
is 2e-3 rad, ~10σ of the encoder. A reading older than :func:`max_reading_age` — five control periods, at least
5 ms — is not fused: it waited for the loop through a stall of the machine and tells the state of then; the
filter predicts, the next readings correct.

:class:`firmware_py.loop.ControlLoop` applies it every realtime cycle on the bus timestamps; ``omr replay``
(tools/replay.py) applies the very same function on the log's, so a replayed log gives the loop's estimates.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from firmware_py import kernels

__all__ = ["carry_forward", "carry_speeds", "compiled_carry_forward", "max_reading_age"]


def max_reading_age(Ts: float) -> float:
    """The oldest reading a realtime cycle fuses [s]: five periods ``Ts``, at least 5 ms."""
    return max(5.0 * Ts, 0.005)


def carry_speeds(est: Any) -> Any:
    """The speeds that carry the angles forward: None — the drives' own (``estimator.use_speed: true``) — or,
    with ``use_speed: false`` (the drive's speed is not trusted), the filters' latest speed estimates (a list the
    estimator updates in place)."""
    return None if getattr(est, "use_speed", True) else getattr(est.wheels, "omega_l", None)


def carry_forward(angle: Any, speed: Any, stamp: Any, fresh: Any, t_now: float, max_age: float,
                  angle_now: Any, speed_now: Any, fuse: Any, carry: Any = None) -> None:
    """Fill ``angle_now``, ``speed_now``, ``fuse`` (per wheel, in place) for a cycle estimating at ``t_now``.

    ``angle``, ``speed``, ``stamp``, ``fresh``: the latest reading per wheel (numpy arrays of
    :class:`drivers.wheel.WheelFeedback`; ``stamp`` on the clock of ``t_now``). A reading ``0 ≤ age < max_age``
    old is carried to ``t_now`` at its own speed, or at ``carry[i]`` (:func:`carry_speeds`); ``speed_now`` is
    the drives' speed as read; ``fuse[i]``: wheel i's reading is fresh and young enough to fuse. Allocates
    nothing (element reads by ``.item``, a while loop: the loop's hot path calls it).
    """
    n = len(angle_now)
    i = 0
    while i < n:
        a = angle.item(i)
        w = speed.item(i)
        speed_now[i] = w
        if carry is not None:
            w = carry[i]
        age = t_now - stamp.item(i)
        ok = 0.0 <= age < max_age
        angle_now[i] = a + w * age if ok else a
        fuse[i] = ok and fresh[i]
        i += 1


def compiled_carry_forward(angle: Any, speed: Any, stamp: Any, fresh: Any) -> Callable[..., None] | None:
    """:func:`carry_forward` bound to these feedback arrays and compiled (``firmware_py/_kernels.c``), called with
    the rest of its arguments ``(t_now, max_age, angle_now, speed_now, fuse, carry)`` (lists); None where the
    kernels are not built. The same arithmetic, the same floats (``tests/test_kernels.py``); ``fuse`` gets Python
    bools where the Python leaves numpy ones."""
    if kernels.c is None:
        return None
    return kernels.c.Carry(angle, speed, stamp, fresh).carry  # type: ignore[no-any-return]
