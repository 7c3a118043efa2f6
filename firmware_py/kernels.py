"""The compiled kernels of the controller's hot path, when they were built (``firmware_py/_kernels.c``).

``pip install`` compiles them where a C compiler is (optional: without one the install still succeeds). The
blocks use them when present and their own pure-Python arithmetic otherwise, which stays the reference: the
tests hold the kernels to it (``tests/test_kernels.py``). Set ``OMR_PURE_PYTHON=1`` to run without them
(to compare, or to rule them out); ``omr hil`` and ``omr run`` report which path ran (metrics.json
``loop.kernels``).
"""

from __future__ import annotations

from types import ModuleType

from drivers.compiled import load

#: the compiled module, or None (not built, or OMR_PURE_PYTHON set)
c: ModuleType | None = load("firmware_py._kernels")


def name() -> str:
    """Which arithmetic the blocks run: ``"c"`` (the compiled kernels) or ``"python"``."""
    return "c" if c is not None else "python"
