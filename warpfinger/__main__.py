"""``python -m warpfinger``: the same entry point as the ``warpfinger`` command."""

import sys

from warpfinger.cli import main

sys.exit(main())
