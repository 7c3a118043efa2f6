"""CAN side of the robot: open a bus, speak a motor-driver protocol, drive three wheels as one group.

``drivers`` knows nothing of controllers or of ``hil``. The public API is re-exported here, lazily (PEP 562):
``import drivers.registry`` (the configuration schema does) does not import python-can.
"""

from __future__ import annotations

import importlib
from typing import Any

#: public name -> module that defines it
_EXPORTS = {
    "BusOpenError": "drivers.bus",
    "open_bus": "drivers.bus",
    "MotorGroup": "drivers.motor_group",
    "PROTOCOLS": "drivers.registry",
    **{n: "drivers.protocol" for n in (
        "REJECT_DLC", "REJECT_FRAME_TYPE", "REJECT_NODE", "REJECT_REASONS", "REJECT_UNKNOWN_ID", "REJECT_VALUE",
        "MotorProtocol", "ProtocolConfigError", "bus_load", "frame_bits", "get_protocol", "protocol_class",
    )},
    "WheelConfig": "drivers.wheel",
    "WheelFeedback": "drivers.wheel",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'drivers' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = [
    "PROTOCOLS",
    "REJECT_DLC",
    "REJECT_FRAME_TYPE",
    "REJECT_NODE",
    "REJECT_REASONS",
    "REJECT_UNKNOWN_ID",
    "REJECT_VALUE",
    "BusOpenError",
    "MotorGroup",
    "MotorProtocol",
    "ProtocolConfigError",
    "WheelConfig",
    "WheelFeedback",
    "bus_load",
    "frame_bits",
    "get_protocol",
    "open_bus",
    "protocol_class",
]
