"""A module-level job for the signal tests of ``tests/test_runs.py``: importable by a spawned worker without
importing the test module (which would load torch and the whole framework into every worker)."""

from __future__ import annotations

import os
import time
from pathlib import Path


def marked_sleep(marker: str) -> str:
    """A long task of a worker process: it marks that it started (its PID in the file ``marker``), then sleeps for
    a minute."""
    Path(marker).write_text(str(os.getpid()))
    time.sleep(60)
    return marker
