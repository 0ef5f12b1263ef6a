"""How long each vehicle has gone unseen by the motion capture, not counting the host's own
stalls: one rule for the mocap node (tracking lost, 100 ms) and the group nodes (host
failsafes).  Flight times [s].  And how a set of vehicles is named in a text a person reads
(:func:`vehicle_set`), for the events of both."""
from __future__ import annotations

import collections

import numpy as np


class Sightings:
    """When each of n vehicles was last seen (by mocap), and how long each has gone unseen
    since, less the time this process itself was stalled meanwhile.

    A tick that comes more than two periods after the one before means the host did not
    run this process (a loaded or paused machine): that gap is a stall, and the part of it
    that falls between a vehicle's latest sample and now is not counted as the vehicle's
    loss, so a paused host raises no failsafe of its own.  The stall is taken on the
    sample's own time, not on when the sample was read: a sample taken before a pause and
    read after it is not made 2 s old by the pause.  Call :meth:`tick` once per tick,
    :meth:`saw` for each fresh sample.  Times [s], on the flight clock.
    """

    KEEP = 16                                    # stalls remembered (a vehicle unseen longer is lost anyway)

    def __init__(self, n: int, period: float):
        self.period = period                     # [s] the caller's tick period
        self.last = np.full(n, -np.inf)          # t_sample of each vehicle's latest sample
        self.stalled = 0.0                       # [s] summed length of every stall so far
        self._stalls: collections.deque = collections.deque(maxlen=self.KEEP)   # (from, to) [s]
        self._t_prev: float | None = None
        self._from = self._to = np.zeros(0)      # the stalls as arrays [s]

    def tick(self, t: float) -> None:
        if self._t_prev is not None and t - self._t_prev > 2.0 * self.period:
            self._stalls.append((self._t_prev + self.period, t))
            self.stalled += t - self._t_prev - self.period
            self._from, self._to = (np.array(x) for x in zip(*self._stalls))
        self._t_prev = t

    def saw(self, idx, t_sample) -> None:
        """Vehicles ``idx`` seen in samples taken at ``t_sample`` [s]."""
        self.last[idx] = t_sample

    def unseen(self, t: float) -> np.ndarray:
        """(n,) [s] unseen at time t, less the stalls between each one's latest sample and t
        (never seen: inf)."""
        out = t - self.last
        # a stall that ended before every vehicle's latest sample takes nothing off any (the
        # usual case, once the vehicles are tracked): no per-tick cost for it
        if not self._stalls or self._to.max() <= self.last.min():
            return out
        taken = np.minimum(self._to, t)[:, None] - np.maximum(self._from[:, None], self.last)   # (stalls, n)
        return out - np.clip(taken, 0.0, None).sum(axis=0)


SET_PARTS = 12      # ids or ranges named in a set's text; a set in more pieces is counted, its first ones named


def vehicle_set(sysids, total: int | None = None) -> str:
    """A set of vehicles as a person reads it, by system id, for event texts:
    ``"vehicle 7"``, ``"vehicles 3, 5"``, ``"vehicles 1-37, 40-250"`` (runs of three or more
    consecutive ids as ranges), ``"all 250 vehicles"`` when ``total`` (the flight's vehicle
    count) are all named, and ``"125 vehicles: 1, 3, 5, ... and 113 more"`` for a set in more
    than ``SET_PARTS`` pieces.  ``bridge/mavlink/gcs.py`` ``vehicles_of_event`` reads the
    single, list and range forms back (and takes the other two as every vehicle)."""
    ids = sorted({int(s) for s in sysids})
    if not ids:
        return "no vehicle"
    if len(ids) == 1:
        return f"vehicle {ids[0]}"
    if total is not None and len(ids) == total:
        return f"all {total} vehicles"
    runs, k = [], 0                    # (first, last) of each piece
    while k < len(ids):
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        runs += [(ids[k], ids[j])] if j - k >= 2 else [(s, s) for s in ids[k:j + 1]]
        k = j + 1
    text = [str(a) if a == b else f"{a}-{b}" for a, b in runs]
    if len(runs) > SET_PARTS:
        named = sum(b - a + 1 for a, b in runs[:SET_PARTS - 2])
        return f"{len(ids)} vehicles: {', '.join(text[:SET_PARTS - 2])} and {len(ids) - named} more"
    return f"vehicles {', '.join(text)}"
