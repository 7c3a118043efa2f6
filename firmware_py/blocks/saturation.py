"""Input saturation, eq. 7–8: τ_i = sat(v_i) = clip(v_i, −τ_min,i, τ_max,i), Δτ = τ − v.

This is the paper's *model of the actuator*, part of the control law: the BLF controller computes the τ the
drives will apply, because Δτ = τ − v drives its auxiliary system (eq. 23), and the comparison controllers
(eq. 47, PD) have no such model. It is not what keeps the robot inside its limits: that is enforced once, by
the safety supervisor (:meth:`firmware_py.safety.SafetySupervisor.clamp`) on every torque sent, whatever the
controller; both read the same ``constraints.tau_min``/``tau_max``, so for eq. 26 the clamp never has to act
(``safety.clamped`` in metrics.json counts the times it did). The codecs enforce nothing.
"""

from __future__ import annotations


class Saturation:
    """Per-wheel torque saturation.

    Parameters
    ----------
    tau_min, tau_max : sequence of 3 float
        Magnitude of the lower limit and the upper limit [N·m] (τ ∈ [−tau_min, tau_max]).
    """

    __slots__ = ("hi", "lo")

    def __init__(self, tau_min: tuple[float, ...], tau_max: tuple[float, ...]) -> None:
        assert all(t > 0 for t in tau_min) and all(t > 0 for t in tau_max)
        self.lo = tuple(-float(t) for t in tau_min)
        self.hi = tuple(float(t) for t in tau_max)

    def clip(self, i: int, v: float) -> float:
        """sat(v) for wheel i (eq. 7). NaN is mapped to 0: a non-finite demand never reaches a motor."""
        lo, hi = self.lo[i], self.hi[i]
        if v > hi:
            return hi
        if v < lo:
            return lo
        if v != v:  # NaN
            return 0.0
        return v
