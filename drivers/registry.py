"""The registry of motor-driver protocols: name → (module, class), as python-can's ``BACKENDS``.

A leaf module (no imports), so that the configuration schema can take ``motors.protocol``'s choices from it
without importing python-can. Adding a protocol is one module in ``drivers/`` and one line here.
"""

#: Protocol name -> (module, class) of its :class:`~drivers.protocol.MotorProtocol`.
PROTOCOLS: dict[str, tuple[str, str]] = {
    "odrive": ("drivers.odrive", "ODriveProtocol"),
    "dji": ("drivers.dji", "DJIProtocol"),
}
