"""The motor group's cycle compiled, when it was built (``drivers/_codec.c``).

Like :mod:`firmware_py.kernels`: ``pip install`` compiles it where a C compiler is (optional), and
:class:`~drivers.motor_group.MotorGroup` runs its pure-Python cycle otherwise, which stays the reference
(``tests/test_codec.py`` holds the compiled one to it bit for bit). ``OMR_PURE_PYTHON=1`` runs without it.
A protocol takes part by returning its tables from ``compiled_codec()`` (:class:`~drivers.protocol.MotorProtocol`);
one that returns None (the default: a protocol plugin of its own) runs in Python.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType


def load(name: str) -> ModuleType | None:
    """The compiled extension module ``name``, or None: not built (no C compiler at install), or
    ``OMR_PURE_PYTHON`` set (to anything but ``0``). The one place that rule is read (firmware_py/kernels.py too)."""
    if os.environ.get("OMR_PURE_PYTHON", "") not in ("", "0"):
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


#: the compiled module, or None (not built, or OMR_PURE_PYTHON set)
c: ModuleType | None = load("drivers._codec")
