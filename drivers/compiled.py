"""The motor group's cycle compiled, when it was built (``drivers/_codec.c``).

Like :mod:`firmware_py.kernels`: ``pip install`` compiles it where a C compiler is (optional), and
:class:`~drivers.motor_group.MotorGroup` runs its pure-Python cycle otherwise, which stays the reference
(``tests/test_codec.py`` holds the compiled one to it bit for bit). ``OMR_PURE_PYTHON=1`` runs without it.
A protocol takes part by returning its tables from ``compiled_codec()`` (:class:`~drivers.protocol.MotorProtocol`);
one that returns None (the default: a protocol plugin of its own) runs in Python.
"""

from __future__ import annotations

import os
from types import ModuleType

#: the compiled module, or None (not built, or OMR_PURE_PYTHON set)
c: ModuleType | None
if os.environ.get("OMR_PURE_PYTHON", "") not in ("", "0"):
    c = None
else:
    try:
        from drivers import _codec as c
    except ImportError:
        c = None
