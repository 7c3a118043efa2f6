"""The controller interface: configure (allocate) → reset → step(t, x1, x2) → τ, as in ros2_controllers.

All arrays are allocated in the constructor (configure). :meth:`Controller.step` only computes; it writes the
saturated wheel torques into ``tau`` and its internals into one flat ``signals`` array, whose named read-only
views (``z1``, ``z2``, ``alpha``, ``zeta2``, ``F_hat``, ``rho_hat``, ``lam``, ``v``, ``tau``…) are what logging reads.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from firmware_py import breach
from firmware_py.config import Config
from firmware_py.model import ReducedModel
from firmware_py.reference import Reference, make_reference

#: layout of ``Controller.signals``: name → (offset, length)
SIGNALS: dict[str, tuple[int, int]] = {}
_off = 0
for _name, _n in (
    ("x1d", 3), ("x1d_dot", 3), ("z1", 3), ("z2", 3), ("alpha", 3), ("zeta2", 3), ("s", 3),
    ("F_hat", 3), ("lam", 3), ("v", 3), ("tau", 3), ("rho_hat", 1),
):
    SIGNALS[_name] = (_off, _n)
    _off += _n
N_SIGNALS = _off
del _off, _name, _n


class Controller(ABC):
    """A trajectory-tracking controller for the three-wheeled robot.

    Parameters
    ----------
    cfg : Config
        Validated configuration; the controller reads ``robot`` (nominal model), ``reference``,
        ``constraints``, its gain section and ``sim.Ts``. It never reads ``plant``.
    """

    name: ClassVar[str] = "controller"
    #: whether step() saturates its output (eq. 7–8); the comparison controllers are unsaturated
    saturating: ClassVar[bool] = False

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.Ts = cfg.sim.Ts
        self.model = ReducedModel(cfg.robot.params())
        self.ref: Reference = make_reference(cfg.reference)
        self.signals = np.zeros(N_SIGNALS)
        self._views: dict[str, np.ndarray] = {}
        for name, (o, n) in SIGNALS.items():
            view = self.signals[o : o + n]
            ro = view.view()
            ro.flags.writeable = False
            self._views[name] = ro
        self.tau = self.signals[SIGNALS["tau"][0] : SIGNALS["tau"][0] + 3]  # writable, ours
        #: a :mod:`firmware_py.breach` code (0 = none) once a barrier |z| ≥ kb is reached or a value is not
        #: finite; the output is then zero torque, latched. ``breach_reason`` says it in words.
        self.breach = breach.NONE
        self.breach_reason = ""

    # read-only internals for logging --------------------------------------------------------------
    def signal(self, name: str) -> np.ndarray:
        """Read-only view of one internal signal (see :data:`SIGNALS`)."""
        return self._views[name]

    z1 = property(lambda self: self._views["z1"])
    z2 = property(lambda self: self._views["z2"])
    alpha = property(lambda self: self._views["alpha"])
    zeta2 = property(lambda self: self._views["zeta2"])
    F_hat = property(lambda self: self._views["F_hat"])
    rho_hat = property(lambda self: self._views["rho_hat"])
    lam = property(lambda self: self._views["lam"])
    v = property(lambda self: self._views["v"])

    # lifecycle ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to the initial state (activate); allocates nothing."""
        self.signals.fill(0.0)
        self.breach = breach.NONE
        self.breach_reason = ""

    @abstractmethod
    def step(self, t: float, x1: Sequence[float], x2: Sequence[float], dt: float | None = None) -> np.ndarray:
        """One control period: measured x1 = q, x2 = q̇ (3 floats each) → wheel torques ``self.tau``.

        ``dt`` [s]: the real time this step stands for (the loop's measured period, bounded by the loop);
        None means Ts. Controllers with integrators advance them by ``dt``. With x1, x2 as Python lists the
        step allocates nothing.
        """

    def _safe(self, code: int, reason: str) -> np.ndarray:
        """Safe state: zero torque, latched (CONTROL.md §3, 'go to the safe state'); ``code`` from
        :mod:`firmware_py.breach`, ``reason`` in words (built once, on the breaching step)."""
        self.breach = code
        self.breach_reason = reason
        self.tau.fill(0.0)
        return self.tau
