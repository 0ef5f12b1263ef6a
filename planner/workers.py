"""Worker processes for the branch and bound's independent searches (:mod:`.bnb`,
:mod:`.lagrange`): at most two, the machine's cores."""
from __future__ import annotations

import multiprocessing
import os

FORKED = {}         # what a forked worker searches in: set by the parent before the pool forks


def pool(workers: int, **state):
    """A process pool (multiprocessing.Pool) of at most two workers (one core or
    ``workers`` <= 1: None, the caller solves in its own process), forked with ``state``
    in :data:`FORKED`, so that no description is pickled.  The caller ends it with
    terminate() (a search it no longer needs is not waited for)."""
    n = min(workers, 2, os.cpu_count() or 1)
    FORKED.clear()
    FORKED.update(state)
    if n <= 1:
        return None
    return multiprocessing.get_context("fork").Pool(n)
