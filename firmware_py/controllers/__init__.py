"""Controllers behind one interface (:class:`~firmware_py.controllers.base.Controller`) and one registry."""

from __future__ import annotations

from firmware_py.config import Config
from firmware_py.controllers.base import SIGNALS, Controller
from firmware_py.controllers.dsc import BLFDSC, QuadraticDSC
from firmware_py.controllers.pd import PD

#: CLI name → class; adding a controller is one module and one line.
CONTROLLERS: dict[str, type[Controller]] = {c.name: c for c in (BLFDSC, QuadraticDSC, PD)}


def make_controller(name: str, cfg: Config) -> Controller:
    """Configure the controller ``name`` (one of :data:`CONTROLLERS`) and reset it."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}") from None
    c = cls(cfg)
    c.reset()
    return c


__all__ = ["BLFDSC", "CONTROLLERS", "PD", "SIGNALS", "Controller", "QuadraticDSC", "make_controller"]
