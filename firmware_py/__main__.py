"""``python -m firmware_py`` runs the installed ``omr`` command, exactly as the console script does.

The command line lives in ``tools/`` (it also draws figures, tunes, drives the HIL), which the robot path must
not import (GUIDE.md, "the robot path stands alone"). So this entry point does not import it: it looks up
the ``omr`` console script this distribution declares (pyproject ``[project.scripts]``) and calls it, as the
``omr`` launcher itself does.
"""

from __future__ import annotations

import sys
from importlib import metadata

DISTRIBUTION = "omni-dsc"


def _omr_entry_point() -> metadata.EntryPoint | None:
    try:
        eps = metadata.distribution(DISTRIBUTION).entry_points
    except metadata.PackageNotFoundError:
        return None
    return next((ep for ep in eps if ep.group == "console_scripts" and ep.name == "omr"), None)


def main() -> int:
    ep = _omr_entry_point()
    if ep is None:
        print(f"python -m firmware_py: the {DISTRIBUTION} distribution is not installed (no `omr` entry point): "
              "run `pip install .` (or `pip install -e .`) in the source tree first", file=sys.stderr)
        return 2
    return int(ep.load()() or 0)


if __name__ == "__main__":
    sys.exit(main())
