"""Worker processes for the branch and bound's independent searches (:mod:`.bnb`,
:mod:`.lagrange`): at most two, the machine's cores; each on one BLAS thread.

BLAS on one thread: the node QPs' matrices are small (tens of columns), and OpenBLAS's
threads spin between calls (measured, 8-vehicle benchmark at load ~4: 1 % gap in 11.8 s
in one process with BLAS's default two threads, 9.5 s with one; with two workers 16.1 s
against 10.6 s)."""
from __future__ import annotations

import multiprocessing
import os

from threadpoolctl import threadpool_limits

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
    return multiprocessing.get_context("fork").Pool(n, initializer=one_blas_thread)


def one_blas_thread():
    """BLAS on one thread from now on in this process (module docstring); returns the
    limiter, a context manager that restores the previous count."""
    return threadpool_limits(1, user_api="blas")
