"""Shared pytest configuration of the omni-dsc test suite.

Each block below belongs to one area; add new fixtures and hooks in a block of your own (marked like
the ones here) instead of editing another block. Markers are declared in pyproject.toml
(``[tool.pytest.ini_options]``), not here.
"""

from __future__ import annotations

import functools
import os
import socket

import pytest

# =====================================================================================================
# BEGIN vcan: kernel SocketCAN availability for tests marked ``vcan``            (CAN/HIL infrastructure)
# -----------------------------------------------------------------------------------------------------
# Tests marked ``@pytest.mark.vcan`` need a real SocketCAN ``vcan0``. Where it is missing they are
# skipped with VCAN_SKIP_REASON; with OMNI_DSC_REQUIRE_VCAN=1 in the environment (as .ci/run sets it
# for the run inside User-Mode Linux) a missing vcan0 is an error instead, so that a broken vcan set-up
# cannot turn into a silently green run of skipped tests.

VCAN_CHANNEL = "vcan0"
VCAN_REQUIRE_ENV = "OMNI_DSC_REQUIRE_VCAN"
VCAN_SKIP_REASON = (
    "no SocketCAN vcan0 on this kernel: run `sudo modprobe vcan && sudo ip link add dev vcan0 type vcan"
    " && sudo ip link set up vcan0`, or run under ../shared/tools/vcan-uml/vcan-uml-run"
)
_IFF_UP = 0x1


@functools.cache
def vcan_problem(channel: str = VCAN_CHANNEL) -> str | None:
    """Tell why *channel* cannot be used for SocketCAN tests.

    Opens a raw CAN socket and binds it to *channel*, then checks that the link is up.

    Parameters
    ----------
    channel : str, default "vcan0"
        Network interface name.

    Returns
    -------
    str or None
        None if a raw CAN socket bound to *channel* works; otherwise what failed.
    """
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as exc:
        return f"raw CAN socket on {channel}: {exc}"
    try:
        with open(f"/sys/class/net/{channel}/flags") as f:
            flags = int(f.read().strip(), 16)
    except (OSError, ValueError):
        return None  # bound fine; no sysfs to tell more
    if not flags & _IFF_UP:
        return f"{channel} exists but is down (`sudo ip link set up {channel}`)"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip ``vcan`` tests where vcan0 is unusable (or stop the run if it is required)."""
    vcan_items = [item for item in items if item.get_closest_marker("vcan") is not None]
    if not vcan_items:
        return
    problem = vcan_problem()
    if problem is None:
        return
    if os.environ.get(VCAN_REQUIRE_ENV) == "1":
        raise pytest.UsageError(f"{VCAN_REQUIRE_ENV}=1 but {VCAN_SKIP_REASON} ({problem})")
    skip = pytest.mark.skip(reason=f"{VCAN_SKIP_REASON} ({problem})")
    for item in vcan_items:
        item.add_marker(skip)


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the kernel vcan interface for tests marked ``vcan`` (skipped where it is unusable)."""
    return VCAN_CHANNEL


# -----------------------------------------------------------------------------------------------------
# END vcan
# =====================================================================================================
