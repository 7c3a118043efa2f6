"""PD comparison controller (after Watanabe 1998), unsaturated: τ = G⁻¹(θ) [Kp (x1d − x1) + Kd (ẋ1d − x2)]."""

from __future__ import annotations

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

    def step(self, t: float, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        if self.breach:
            return self.tau
        xd, vd = self.ref.evaluate(t)
        q = x1.tolist()
        qd = x2.tolist()
        if not q[2] - q[2] == 0.0:  # θ NaN/±Inf: G⁻¹(θ) is undefined
            return self._safe(breach.NON_FINITE_STATE, "non-finite state")
        Kp, Kd, sig = self.Kp, self.Kd, self.signals
        u0 = Kp[0] * (xd[0] - q[0]) + Kd[0] * (vd[0] - qd[0])
        u1 = Kp[1] * (xd[1] - q[1]) + Kd[1] * (vd[1] - qd[1])
        u2 = Kp[2] * (xd[2] - q[2]) + Kd[2] * (vd[2] - qd[2])
        v0, v1, v2 = self.model.g_inv_apply(q[2], u0, u1, u2)
        for i in range(3):
            sig[i] = xd[i]
            sig[3 + i] = vd[i]
            sig[6 + i] = q[i] - xd[i]
            sig[9 + i] = qd[i] - vd[i]
        o = _O["v"]
        sig[o], sig[o + 1], sig[o + 2] = v0, v1, v2
        if not (v0 - v0 == 0.0 and v1 - v1 == 0.0 and v2 - v2 == 0.0):
            return self._safe(breach.NON_FINITE_DEMAND, "non-finite torque demand")
        tau = self.tau
        tau[0], tau[1], tau[2] = v0, v1, v2
        return tau
