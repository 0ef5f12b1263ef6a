"""How long each vehicle has gone unseen by the motion capture, not counting the host's own
stalls: one rule for the mocap node (tracking lost, 100 ms) and the group nodes (host
failsafes).  Flight times [s]."""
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

    def tick(self, t: float) -> None:
        if self._t_prev is not None and t - self._t_prev > 2.0 * self.period:
            self._stalls.append((self._t_prev + self.period, t))
            self.stalled += t - self._t_prev - self.period
        self._t_prev = t

    def saw(self, idx, t_sample) -> None:
        """Vehicles ``idx`` seen in samples taken at ``t_sample`` [s]."""
        self.last[idx] = t_sample

    def unseen(self, t: float) -> np.ndarray:
        """(n,) [s] unseen at time t, less the stalls between each one's latest sample and t
        (never seen: inf)."""
        out = t - self.last
        for a, b in self._stalls:                # usually none: no per-tick cost
            out = out - np.clip(min(b, t) - np.maximum(a, self.last), 0.0, None)
        return out
