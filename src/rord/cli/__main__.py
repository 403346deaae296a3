"""``python -m rord.cli``."""

import sys

from rord.cli import main

sys.exit(main())
