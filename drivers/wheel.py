"""Per-wheel drive configuration and the preallocated feedback record shared by protocol and motor group.

Conventions (SYSTEM.md, "Motor torque ↔ wheel torque"):

* wheel torque = motor torque · gear_ratio · direction
* wheel speed  = motor speed / gear_ratio · direction (same for angles)
* motor current = motor torque / torque_constant (current-commanded drivers only)

"Motor" always means the shaft whose angle and speed the driver reports (an ODrive's encoder shaft, a
DJI M3508's rotor), so one gear ratio converts both torque and speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Axis state value meaning "no status frame seen yet" (or a protocol without states).
STATE_UNKNOWN = -1


@dataclass(frozen=True)
class WheelConfig:
    """How one wheel is driven: plain values, built from the validated YAML config by its owner.

    Parameters
    ----------
    node_id : int
        The driver's bus address: ODrive ``axis.config.can.node_id`` (0..63), DJI ESC id (1..8).
    gear_ratio : float
        Motor revolutions per wheel revolution (> 0); 1.0 for a direct drive.
    direction : int
        +1 if positive motor rotation turns the wheel in its positive sense (CONTROL.md §1), else −1.
    torque_constant : float or None
        Motor torque per ampere [N·m/A] at the motor shaft; needed only by current-commanded drivers
        (DJI). For an M3508 the datasheet's 0.3 N·m/A is at the gearbox output, i.e. 0.3 / (3591/187)
        ≈ 0.0156 N·m/A at the rotor whose speed the C620 reports.
    max_speed : float
        Plausibility limit on the wheel speed a drive reports [rad/s at the wheel, > 0, may be inf]: a
        feedback frame beyond it is rejected as ``REJECT_VALUE`` (the protocol compares at the motor, ×
        gear_ratio). From the config: :func:`firmware_py.config.wheel_speed_limit`.
    """

    node_id: int
    gear_ratio: float = 1.0
    direction: int = 1
    torque_constant: float | None = None
    max_speed: float = math.inf

    def __post_init__(self) -> None:
        if not isinstance(self.node_id, int) or isinstance(self.node_id, bool) or self.node_id < 0:
            raise ValueError(f"node_id must be a non-negative integer, got {self.node_id!r}")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0.0):
            raise ValueError(f"gear_ratio must be a finite number > 0, got {self.gear_ratio!r}")
        if self.direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {self.direction!r}")
        if self.torque_constant is not None and not (
            math.isfinite(self.torque_constant) and self.torque_constant > 0.0
        ):
            raise ValueError(f"torque_constant must be a finite number > 0 [N·m/A], got {self.torque_constant!r}")
        if not self.max_speed > 0.0:  # inf allowed (no limit), NaN not
            raise ValueError(f"max_speed must be > 0 [rad/s] (inf: no limit), got {self.max_speed!r}")

    @property
    def max_motor_speed(self) -> float:
        """The plausibility limit at the motor [rad/s]: max_speed · gear_ratio."""
        return self.max_speed * self.gear_ratio

    @property
    def torque_scale(self) -> float:
        """Wheel torque per motor torque: gear_ratio · direction."""
        return self.gear_ratio * self.direction

    @property
    def speed_scale(self) -> float:
        """Wheel speed per motor speed: direction / gear_ratio."""
        return self.direction / self.gear_ratio


class WheelFeedback:
    """Latest measurements of each wheel, in arrays allocated once (index = wheel, 0..n−1).

    A protocol's ``decode`` writes the motor-side fields and ``fresh``/``stamp``/status fields;
    :class:`~drivers.motor_group.MotorGroup` converts them to the wheel-side fields and sets ``rx_time``.

    Attributes
    ----------
    motor_pos, motor_vel : ndarray of float
        Motor shaft angle [rad] (multi-turn, arbitrary zero) and speed [rad/s].
    motor_torque : ndarray of float
        Torque reported by the driver at the motor shaft [N·m]; NaN where the protocol does not report it.
    temperature : ndarray of float
        Driver-reported temperature [°C]; NaN where not reported.
    angle, speed, torque : ndarray of float
        The same at the wheel [rad], [rad/s], [N·m].
    stamp : ndarray of float
        Bus timestamp of the last motion feedback (``can.Message.timestamp``); NaN before the first.
    rx_time : ndarray of float
        The motor group's clock when that frame was decoded; NaN before the first.
    fresh : ndarray of bool
        Motion feedback received since the motor group last cleared it (start of ``collect``).
    motion_count : ndarray of float
        Number of motion feedback frames decoded per wheel (whole numbers in float64, exact to 2⁵³: the hot path
        reads and increments it without making int objects).
    axis_state, axis_error : ndarray of int
        Last status (ODrive heartbeat) reported; ``STATE_UNKNOWN`` / 0 where none.
    status_stamp : ndarray of float
        Bus timestamp of the last status frame; NaN before the first.
    status_count : ndarray of float
        Number of status frames decoded per wheel (the bring-up waits for one *after* a request); whole numbers
        in float64, as ``motion_count``.
    """

    __slots__ = (
        "angle",
        "axis_error",
        "axis_state",
        "fresh",
        "motion_count",
        "motor_pos",
        "motor_torque",
        "motor_vel",
        "n",
        "rx_time",
        "speed",
        "stamp",
        "status_count",
        "status_stamp",
        "temperature",
        "torque",
    )

    def __init__(self, n: int = 3) -> None:
        assert n > 0
        self.n = n
        self.motor_pos = np.zeros(n)
        self.motor_vel = np.zeros(n)
        self.motor_torque = np.full(n, np.nan)
        self.temperature = np.full(n, np.nan)
        self.angle = np.zeros(n)
        self.speed = np.zeros(n)
        self.torque = np.full(n, np.nan)
        self.stamp = np.full(n, np.nan)
        self.rx_time = np.full(n, np.nan)
        self.fresh = np.zeros(n, dtype=bool)
        self.motion_count = np.zeros(n)
        self.axis_state = np.full(n, STATE_UNKNOWN, dtype=np.int64)
        self.axis_error = np.zeros(n, dtype=np.int64)
        self.status_stamp = np.full(n, np.nan)
        self.status_count = np.zeros(n)

    def reset(self) -> None:
        """Forget every measurement; the arrays are kept (views stay valid), their values reset in place."""
        for a in (self.motor_pos, self.motor_vel, self.angle, self.speed):
            a.fill(0.0)
        for a in (self.motor_torque, self.temperature, self.torque, self.stamp, self.rx_time, self.status_stamp):
            a.fill(np.nan)
        self.fresh.fill(False)
        self.motion_count.fill(0)
        self.status_count.fill(0)
        self.axis_state.fill(STATE_UNKNOWN)
        self.axis_error.fill(0)
