"""PD comparison controller (after Watanabe 1998), unsaturated: τ = G⁻¹(θ) [Kp (x1d − x1) + Kd (ẋ1d − x2)]."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from firmware_py import breach
from firmware_py.config import Config
from firmware_py.controllers.base import SIGNALS, Controller

_O = {k: v[0] for k, v in SIGNALS.items()}


class PD(Controller):
    """Computed-torque PD on the nominal input matrix; z1 = x1 − x1d and z2 = x2 − ẋ1d are logged."""

    name = "pd"
    saturating = False

    def __init__(self, cfg: Config) -> None:
        super().__init__(cfg)
        self.Kp, self.Kd = cfg.pd.Kp, cfg.pd.Kd
        self._q = [0.0] * 3
        self._qd = [0.0] * 3

    def step(self, t: float, x1: Sequence[float], x2: Sequence[float], dt: float | None = None) -> np.ndarray:
        if self.breach:
            return self.tau
        xd, vd = self.ref.evaluate(t)
        q, qd = self._q, self._qd  # floats (no allocation with list inputs); PD has no integrator: dt unused
        q[0], q[1], q[2] = x1[0], x1[1], x1[2]
        qd[0], qd[1], qd[2] = x2[0], x2[1], x2[2]
        if not q[2] - q[2] == 0.0:  # θ NaN/±Inf: G⁻¹(θ) is undefined
            return self._safe(breach.NON_FINITE_STATE, "non-finite state")
        Kp, Kd, sig = self.Kp, self.Kd, self.signals
        u0 = Kp[0] * (xd[0] - q[0]) + Kd[0] * (vd[0] - qd[0])
        u1 = Kp[1] * (xd[1] - q[1]) + Kd[1] * (vd[1] - qd[1])
        u2 = Kp[2] * (xd[2] - q[2]) + Kd[2] * (vd[2] - qd[2])
        v0, v1, v2 = self.model.g_inv_apply(q[2], u0, u1, u2)
        sig[0], sig[1], sig[2] = xd
        sig[3], sig[4], sig[5] = vd
        sig[6], sig[7], sig[8] = q[0] - xd[0], q[1] - xd[1], q[2] - xd[2]
        sig[9], sig[10], sig[11] = qd[0] - vd[0], qd[1] - vd[1], qd[2] - vd[2]
        o = _O["v"]
        sig[o], sig[o + 1], sig[o + 2] = v0, v1, v2
        if not (v0 - v0 == 0.0 and v1 - v1 == 0.0 and v2 - v2 == 0.0):
            return self._safe(breach.NON_FINITE_DEMAND, "non-finite torque demand")
        tau = self.tau
        tau[0], tau[1], tau[2] = v0, v1, v2
        return tau
