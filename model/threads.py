"""How many threads a computation of this process may use: the cores it may run on, or
``$QUADTUNE_THREADS`` (a batch worker's share of the cores, :mod:`quadtune.app.workers`)."""

from __future__ import annotations

import os

__all__ = ["available_cores", "default_threads"]


def available_cores() -> int:
    """Processor cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_threads() -> int:
    """Threads of one computation (IPOPT starts, the rate fit's axes): ``$QUADTUNE_THREADS``
    if set, else :func:`available_cores`."""
    env = os.environ.get("QUADTUNE_THREADS")
    if env:
        return max(1, int(env))
    return available_cores()
