"""``python -m flatres.cli``."""

import sys

from . import main

sys.exit(main())
