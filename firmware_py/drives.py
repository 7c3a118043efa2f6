"""The wheel drives as the configuration describes them: ``motors:`` → :mod:`drivers` objects.

Kept light (no estimator, no controller imports) so that the plant simulator, which configures its
motor-driver emulators from the same section, can use it and still start fast.
"""

from __future__ import annotations

import can

from drivers.motor_group import MotorGroup
from drivers.protocol import MotorProtocol, get_protocol
from drivers.wheel import WheelConfig
from firmware_py.config import Config, wheel_speed_limit


def wheel_configs(cfg: Config) -> list[WheelConfig]:
    """The three drives of the selected protocol's ``motors.<protocol>`` section, in wheel order (shared by the
    robot side and the plant's emulators)."""
    d = cfg.motors.drives()
    vmax = wheel_speed_limit(cfg)  # feedback plausibility (REJECT_VALUE beyond it)
    return [
        WheelConfig(node_id=nid, gear_ratio=d.gear_ratio[i], direction=d.direction[i],
                    torque_constant=d.torque_constant[i], max_speed=vmax)
        for i, nid in enumerate(d.node_ids)
    ]


def make_protocol(cfg: Config, realtime_stamps: bool | None = None) -> MotorProtocol:
    """The configured protocol (``motors.protocol``), configured with the wheels.

    ``realtime_stamps`` (default: ``loop.clock == "realtime"``): see :class:`~drivers.protocol.MotorProtocol`.
    """
    if realtime_stamps is None:
        realtime_stamps = cfg.loop.clock == "realtime"
    p = get_protocol(cfg.motors.protocol, realtime_stamps=realtime_stamps)
    p.configure(wheel_configs(cfg))
    return p


def make_motor_group(cfg: Config, bus: can.BusABC, realtime_stamps: bool | None = None) -> MotorGroup:
    """A :class:`MotorGroup` of the configured drives on ``bus``."""
    if realtime_stamps is None:
        realtime_stamps = cfg.loop.clock == "realtime"
    protocol = get_protocol(cfg.motors.protocol, realtime_stamps=realtime_stamps)
    return MotorGroup(bus, protocol, wheel_configs(cfg))
