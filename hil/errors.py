"""Errors of the HIL / robot set-up that the CLI reports without a traceback."""


class HILSetupError(Exception):
    """The run could not start (drives absent or not ready, plant process died, hub not started): exit 1."""
