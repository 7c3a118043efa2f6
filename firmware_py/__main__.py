"""``python -m firmware_py`` = the ``omr`` command (the CLI lives in tools/, which may use hil/)."""

import sys

from tools.cli import main

sys.exit(main())
