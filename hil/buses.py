"""The buses a HIL run can use, and where the plant runs on each (the registry ``omr hil --bus`` reads).

======================  ===========================================================================
``virtual``             python-can's in-process bus; the plant runs in this process (lockstep: in the
                        loop's thread, deterministic; realtime: a plant thread on the wall clock)
``socketcand``          a socketcand hub on 127.0.0.1 (its own process) and the plant as its own process
``socketcan``           the kernel's CAN (``vcan0``); the plant as its own process (``omr plant``)
======================  ===========================================================================
"""

from __future__ import annotations

#: bus kind -> one line on where the plant runs
HIL_BUSES: dict[str, str] = {
    "virtual": "python-can's in-process bus; the plant runs in this process",
    "socketcand": "a socketcand hub on 127.0.0.1 and the plant in its own process",
    "socketcan": "the kernel's CAN (vcan0); the plant in its own process (omr plant)",
}

#: the bus kinds on which the plant shares this process
IN_PROCESS: frozenset[str] = frozenset({"virtual"})
