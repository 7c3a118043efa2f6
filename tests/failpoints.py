"""Run ``omr`` with a failure injected at one stage (for the stage-by-stage stop-sequence tests in a process).

    python tests/failpoints.py STAGE omr-arguments…

STAGE: ``bring-up-raise`` / ``bring-up-sigterm`` (once every drive reports ready), ``first-cycle-raise``,
``mid-run-raise`` / ``mid-run-sighup`` (at the controller's 50th step), ``results-raise`` (writing trace.csv).
A test harness, not part of omr: it wraps functions of the real code and then calls ``tools.cli.main``.
"""

from __future__ import annotations

import os
import signal
import sys


class InjectedError(RuntimeError):
    """The failure injected (the test checks that it is what ended the run)."""


def _raise() -> None:
    raise InjectedError("injected failure")


def _install(stage: str) -> None:
    import drivers.bringup as bringup
    import firmware_py.runtime as runtime
    from firmware_py.controllers.dsc import BLFDSC

    action = {"raise": _raise, "sigterm": lambda: os.kill(os.getpid(), signal.SIGTERM),
              "sighup": lambda: os.kill(os.getpid(), signal.SIGHUP)}[stage.rsplit("-", 1)[1]]
    if stage.startswith("bring-up"):
        wait = bringup.RealtimeWait.wait
        fired = {"done": False}

        def hooked(self: bringup.RealtimeWait) -> None:
            wait(self)
            if not fired["done"] and self.group.ready():  # ODrive: every axis in closed loop; DJI: feedback
                fired["done"] = True
                action()

        bringup.RealtimeWait.wait = hooked  # type: ignore[method-assign]
    elif stage.startswith(("first-cycle", "mid-run")):
        k_fire = 1 if stage.startswith("first-cycle") else 50
        step = BLFDSC.step
        count = {"n": 0}

        def hooked_step(self: BLFDSC, *a: object, **kw: object):  # type: ignore[no-untyped-def]
            count["n"] += 1
            if count["n"] == k_fire:
                action()
            return step(self, *a, **kw)

        BLFDSC.step = hooked_step  # type: ignore[method-assign]
    elif stage == "results-raise":
        runtime.write_trace = lambda *a, **kw: _raise()  # type: ignore[assignment]
    else:
        raise SystemExit(f"unknown stage {stage!r}")


if __name__ == "__main__":
    _install(sys.argv[1])
    from tools.cli import main

    sys.exit(main(sys.argv[2:]))
