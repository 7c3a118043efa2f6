"""Errors the ``omr`` command line reports without a traceback (a leaf module: it imports nothing of ours).

Every command module and the offline tools (figures, tuning…) raise these; :func:`tools.cli.main` maps them
to exit codes (SYSTEM.md): :class:`UsageError` → 2 (bad input).
"""

from __future__ import annotations


class UsageError(Exception):
    """A bad argument or input file (exit 2)."""
