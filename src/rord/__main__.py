"""``python -m rord``."""

import sys

from rord.cli import main

sys.exit(main())
