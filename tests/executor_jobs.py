"""Module-level jobs for the executor tests: importable by a spawned worker without importing the test module
(which would load the whole framework into every worker)."""

from __future__ import annotations

import time

from flatres.errors import UsageError


def slow_square(x):
    """``x²``, the first one last (it sleeps), so that the order of finishing is not the order of the list."""
    time.sleep(0.3 if x == 0 else 0.0)
    return x * x


def fails_on_two(x):
    """``x``, except that 2 is refused."""
    if x == 2:
        raise UsageError(f"task {x} refused")
    return x


def set_threads(n):
    """Set this process's torch thread count to ``n`` and report it (as every per-seed job does)."""
    import torch

    torch.set_num_threads(n)
    return torch.get_num_threads()
