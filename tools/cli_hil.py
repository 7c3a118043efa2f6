"""``omr hil``, ``omr plant`` and ``omr run`` (filled in with the CAN/HIL stack)."""

from __future__ import annotations

import argparse
from typing import Any

HANDLERS: dict[str, Any] = {}


def add_parsers(sub: Any) -> None:
    """Register the CAN-side subcommands on the ``omr`` parser."""
    del sub


def _unused(a: argparse.Namespace) -> int:
    return 0
