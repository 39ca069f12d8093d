"""``python -m rover_testbed.cli``: the command line."""

import sys

from . import main

sys.exit(main())
