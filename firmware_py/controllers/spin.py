"""``omr spin``: a one-wheel torque test (not a tracking controller; not in the registry).

τ_wheel = ``torque`` for one wheel, 0 for the others, through the same loop, estimator and safety supervisor
as ``omr run``: the supervisor clamps it to the config's limits and stops on stale feedback, a drive error
or a state (estimated from the wheels' odometry) about to leave its bounds. z1, z2 stay 0: there is no
reference to track.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from firmware_py.config import Config
from firmware_py.controllers.base import SIGNALS, Controller

_V = SIGNALS["v"][0]


class WheelTorqueTest(Controller):
    """Constant torque ``torque`` [N·m] on wheel ``wheel`` (0..2), zero on the other two."""

    name = "spin"

    def __init__(self, cfg: Config, wheel: int, torque: float) -> None:
        super().__init__(cfg)
        if wheel not in (0, 1, 2):
            raise ValueError(f"wheel must be 0, 1 or 2, got {wheel!r}")
        if not math.isfinite(torque):
            raise ValueError(f"torque must be finite, got {torque!r}")
        self.wheel, self.torque = wheel, float(torque)

    def step(self, t: float, x1: Sequence[float], x2: Sequence[float], dt: float | None = None) -> np.ndarray:
        tau = self.tau
        tau.fill(0.0)
        tau[self.wheel] = self.torque
        self.signals[_V + self.wheel] = self.torque  # demand = command (no saturation model here)
        return tau
