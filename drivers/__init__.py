"""CAN side of the robot: open a bus, speak a motor-driver protocol, drive three wheels as one group.

``drivers`` knows nothing of controllers or of ``hil``. The public API is re-exported here.
"""

from drivers.bus import BusOpenError, open_bus
from drivers.motor_group import MotorGroup
from drivers.protocol import (
    PROTOCOLS,
    REJECT_DLC,
    REJECT_FRAME_TYPE,
    REJECT_NODE,
    REJECT_REASONS,
    REJECT_UNKNOWN_ID,
    REJECT_VALUE,
    MotorProtocol,
    ProtocolConfigError,
    bus_load,
    frame_bits,
    get_protocol,
    protocol_class,
)
from drivers.wheel import WheelConfig, WheelFeedback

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
