"""The pose bus: every vehicle's latest pose and velocity, shared between processes.

The paper's Vicon node publishes poses to shared memory (section 6.1, Fig. 10);
here one writer (the mocap node) and any number of readers (the group nodes) share
a ``multiprocessing.shared_memory`` block with one slot per vehicle.  Each slot is
guarded by a sequence lock: the writer makes the slot's counter odd, writes, and
makes it even again; a reader copies the counter, the slot and the counter again
and keeps the copy only when both counters are equal and even.  A reader never
sees a torn pose and never blocks the writer; the writer never waits.

Layout: ``seq`` is a uint64 array (n,), then ``data`` a float64 array (n, SLOT):

    0      t_sample   flight time of the mocap sample [s]
    1:4    raw        the sample's position, world ENU [m]
    4:8    quat       the sample's attitude [w, x, y, z] body FLU -> world ENU
    8:11   pos        the velocity filter's position at t_sample, world ENU [m]
    11:14  vel        the velocity filter's velocity at t_sample, world ENU [m/s]
    14     flags      bit 0 valid, bit 1 tracking lost
    15     t_pub      time.monotonic() when the writer published the slot [s], for latency figures

Memory ordering: x86-64 keeps stores in program order and loads in program order
(TSO), which is what a sequence lock needs between the counter and the data; each
step is a separate numpy call, so the compiler cannot merge them.  On a weakly
ordered CPU (ARM) explicit fences would be needed.

:class:`PoseBus` is the interface the group nodes use; a pub/sub engine between
hosts can implement the same two calls (``publish``, ``read``).
"""
from __future__ import annotations

import dataclasses
import os
import secrets
import sys
import time
from multiprocessing import shared_memory

import numpy as np

SLOT = 16
VALID, TRACKING_LOST = 1, 2


@dataclasses.dataclass
class Poses:
    """Poses of some vehicles, rows in the order asked for."""

    t_sample: np.ndarray   # (k,) [s]
    raw: np.ndarray        # (k, 3) the mocap sample's position
    quat: np.ndarray       # (k, 4)
    pos: np.ndarray        # (k, 3) filtered, at t_sample
    vel: np.ndarray        # (k, 3) filtered, at t_sample
    valid: np.ndarray      # (k,) bool
    tracking_lost: np.ndarray  # (k,) bool
    t_pub: np.ndarray      # (k,) time.monotonic() of publication [s]


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach to an existing block without registering it with the resource tracker:
    only the creator unlinks.

    Fix (found by tests/test_pose_bus.py): this used to attach, then unregister.  But a
    reader started from the creator (fork or spawn) shares the creator's tracker process,
    so the unregister removed the *creator's* registration: the tracker then printed a
    KeyError traceback at the creator's unlink, and would no longer clean up the block
    after a crashed creator.  Python 3.13 has ``track=False``; before it, registration is
    suppressed for the duration of the attach.
    """
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, create=False, track=False)
    from multiprocessing import resource_tracker
    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None
    try:
        return shared_memory.SharedMemory(name=name, create=False)
    finally:
        resource_tracker.register = register


class PoseBus:
    """Shared-memory pose bus for ``n`` vehicles; create with ``name=None``, attach by name."""

    def __init__(self, n: int, name: str | None = None):
        self.n = int(n)
        size = self.n * 8 + self.n * SLOT * 8
        self._owner = name is None
        if self._owner:
            name = f"microswarm-poses-{secrets.token_hex(4)}"
            self._shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        else:
            self._shm = _attach(name)
            if self._shm.size < size:
                raise ValueError(f"pose bus {name} holds fewer than {n} slots")
        self.name = name
        self._seq = np.ndarray((self.n,), np.uint64, self._shm.buf, 0)
        self._data = np.ndarray((self.n, SLOT), np.float64, self._shm.buf, self.n * 8)
        if self._owner:
            self._seq[:] = 0
            self._data[:] = np.nan
            self._data[:, 14] = 0.0
        self.retries = 0   # torn reads detected and retried by this reader

    # --- writer ---
    def publish(self, idx, t_sample, raw, quat, pos, vel, valid=True, tracking_lost=False) -> None:
        """Write the poses of vehicles ``idx`` (k,) (indices, or a slice: views, no gathers);
        never blocks.  One writer only."""
        if isinstance(idx, slice):
            k = len(range(*idx.indices(self.n)))
        else:
            idx = np.asarray(idx, dtype=np.intp)
            k = len(idx)
        row = np.empty((k, SLOT))
        row[:, 0] = t_sample
        row[:, 1:4] = raw
        row[:, 4:8] = quat
        row[:, 8:11] = pos
        row[:, 11:14] = vel
        if isinstance(valid, bool) and isinstance(tracking_lost, bool):   # one flag for all: no arrays
            row[:, 14] = (VALID if valid else 0) | (TRACKING_LOST if tracking_lost else 0)
        else:
            row[:, 14] = np.where(valid, VALID, 0) | np.where(tracking_lost, TRACKING_LOST, 0)
        row[:, 15] = time.monotonic()
        self._seq[idx] += np.uint64(1)       # odd: being written
        self._data[idx] = row
        self._seq[idx] += np.uint64(1)       # even: consistent

    def publish_rows(self, rows: np.ndarray) -> None:
        """Write every slot from ``rows`` (n, SLOT) as they are (a copy of another host's bus,
        its column 15 already in this host's monotonic time); never blocks.  One writer only."""
        self._seq += np.uint64(1)
        self._data[:] = rows
        self._seq += np.uint64(1)

    def rows(self) -> np.ndarray:
        """A copy of every slot (n, SLOT), for the writer's own thread (it cannot tear what it
        writes itself): what a pose sample to another host carries."""
        return self._data.copy()

    # --- readers ---
    @property
    def shared(self) -> tuple[np.ndarray, np.ndarray]:
        """``(data, seq)``: the block itself, (n, SLOT) float64 and (n,) uint64, for a reader that
        keeps the read protocol above in compiled code (bridge/control/compiled/intake.h)."""
        return self._data, self._seq

    def read(self, idx, max_tries: int = 1000, timeout: float = 0.1) -> Poses:
        """A consistent copy of the slots of vehicles ``idx`` (indices, or a slice); retries torn slots.

        Spins for ``max_tries`` tries, then yields the CPU between tries for up to
        ``timeout`` [s] of wall time before giving up (RuntimeError: the writer stopped
        mid-write).  Never blocks the writer.
        """
        # Fix (found by tests/test_pose_bus.py): the reader used to give up after
        # max_tries back-to-back tries (about 25 ms for 200 slots).  A writer preempted by
        # the scheduler between its two counter increments (3 processes on this 2-core
        # machine) stays mid-write longer than that, so about one whole-bus read in 15000
        # under a full-rate writer raised, which in a group node kills the node.  Now a
        # reader that has spun max_tries times yields to let the writer finish, bounded in time.
        if isinstance(idx, slice):           # a run of slots (a worker's vehicles): one copy, no gather
            s1 = self._seq[idx].copy()
            out = self._data[idx].copy()
            s2 = self._seq[idx]
            bad = (s1 != s2) | (s1 % np.uint64(2) == np.uint64(1))
            todo = np.flatnonzero(bad)
            if len(todo):                    # torn slots: retried one by one, below
                self.retries += len(todo)
                idx = np.arange(self.n, dtype=np.intp)[idx]
        else:
            idx = np.asarray(idx, dtype=np.intp)
            out = np.empty((len(idx), SLOT))
            todo = np.arange(len(idx))
        tries, deadline = 0, None
        while len(todo):
            s1 = self._seq[idx[todo]].copy()
            out[todo] = self._data[idx[todo]]
            s2 = self._seq[idx[todo]]
            bad = (s1 != s2) | (s1 % np.uint64(2) == np.uint64(1))
            if not bad.any():
                break
            self.retries += int(bad.sum())
            todo = todo[bad]
            tries += 1
            if tries >= max_tries:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + timeout
                elif now > deadline:
                    raise RuntimeError("pose bus: a slot stayed inconsistent (writer stopped mid-write?)")
                os.sched_yield()
        flags = out[:, 14].astype(np.int64)
        return Poses(out[:, 0], out[:, 1:4], out[:, 4:8], out[:, 8:11], out[:, 11:14],
                     (flags & VALID) != 0, (flags & TRACKING_LOST) != 0, out[:, 15])

    def close(self) -> None:
        self._seq = self._data = None
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self):   # processes attach by name
        return {"n": self.n, "name": self.name}

    def __setstate__(self, state):
        self.__init__(state["n"], state["name"])
