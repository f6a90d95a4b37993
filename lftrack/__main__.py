"""``python -m lftrack``: the same as the ``lftrack`` console script."""

import sys

from lftrack.agents.cli import main

sys.exit(main())
